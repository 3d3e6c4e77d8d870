"""ONNX export at a fixed size: onnxruntime matches PyTorch on raw outputs and after post-processing."""

from __future__ import annotations

import pytest
import torch

from pomona.errors import CheckpointError, ModelError
from pomona.models import build_model

onnx = pytest.importorskip("onnx", reason="onnx is not installed (pip install pomona[deploy])")
ort = pytest.importorskip("onnxruntime", reason="onnxruntime is not installed (pip install pomona[deploy])")

from pomona.models.export import SOLOv2Runner, export_onnx, load_onnx_runner  # noqa: E402


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    torch.manual_seed(0)
    torch.set_num_threads(2)
    model = build_model("solov2_tiny", num_classes=2, attention="both").eval()
    # Random weights give near-constant masks; sharpen kernels and raise scores so that the
    # post-processing keeps detections to compare.
    torch.nn.init.normal_(model.network.head.kernel_out.weight, std=0.2)
    torch.nn.init.constant_(model.network.head.cate_out.bias, 1.0)
    path = tmp_path_factory.mktemp("onnx") / "solov2_tiny.onnx"
    meta = export_onnx(model, path, input_size=(128, 160))
    return model, path, meta


def test_metadata_travels_in_the_file(exported):
    model, path, meta = exported
    assert meta["input_size"] == [128, 160] and meta["num_grids"] == list(model.network.head.num_grids)
    assert load_onnx_runner(path).meta == meta


def test_onnxruntime_matches_pytorch_raw_outputs_and_detections(exported):
    model, path, _ = exported
    onnx_runner = load_onnx_runner(path)
    torch_runner = SOLOv2Runner.from_model(model, (128, 160))
    image = torch.rand(3, 90, 130, generator=torch.Generator().manual_seed(1))
    (from_onnx,) = onnx_runner([image])
    (from_torch,) = torch_runner([image])
    assert len(onnx_runner.last_network_outputs) == 11  # 5 levels x (scores, kernels) + mask features
    for a, b in zip(onnx_runner.last_network_outputs, torch_runner.last_network_outputs):
        assert a.shape == b.shape
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
    assert len(from_torch["scores"]) > 0  # the comparison below is about something
    assert len(from_onnx["scores"]) == len(from_torch["scores"])
    torch.testing.assert_close(from_onnx["scores"], from_torch["scores"], atol=1e-4, rtol=1e-4)
    assert torch.equal(from_onnx["labels"], from_torch["labels"])
    torch.testing.assert_close(from_onnx["masks"], from_torch["masks"], atol=1e-3, rtol=1e-3)
    assert from_onnx["masks"].shape[-2:] == (90, 130)


def test_mask_features_leave_the_graph_channels_last_and_files_without_the_layout_still_read(exported):
    from pomona.models.export import mask_feats_nchw

    model, path, meta = exported
    assert meta["mask_feats_layout"] == "nhwc"
    graph = onnx.load(str(path)).graph
    feats = next(o for o in graph.output if o.name == "mask_feats")
    e = model.network.head.kernel_out.out_channels
    assert [d.dim_value for d in feats.type.tensor_type.shape.dim] == [1, 128 // 4, 160 // 4, e]
    onnx_runner = load_onnx_runner(path)
    image = torch.rand(3, 90, 130, generator=torch.Generator().manual_seed(1))
    (new,) = onnx_runner([image])
    assert len(new["scores"]) > 0
    # a file written before the layout was stored: NCHW mask features and no key in its metadata
    n = len(meta["num_grids"])
    nchw = lambda x: [o if i < 2 * n else o.transpose(0, 3, 1, 2).copy() for i, o in enumerate(onnx_runner.network_fn(x))]
    old_meta = {k: v for k, v in meta.items() if k != "mask_feats_layout"}
    (old,) = SOLOv2Runner(nchw, old_meta)([image])
    assert torch.equal(old["labels"], new["labels"])
    torch.testing.assert_close(old["scores"], new["scores"], atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(old["masks"], new["masks"], atol=1e-5, rtol=1e-5)
    view = mask_feats_nchw(torch.zeros(1, 4, 5, e))
    assert view.shape == (1, e, 4, 5) and view.is_contiguous(memory_format=torch.channels_last)
    with pytest.raises(ModelError, match="mask_feats_layout"):
        mask_feats_nchw(view, "nwhc")


# Frames whose padded eager input is the export size 128 x 160 (min_size 128, max_size 160):
# unscaled, upscaled (90 x 130 -> 110 x 160), downscaled (200 x 250, 240 x 320 -> 120 x 160).
_SAME_INPUT_FRAMES = [(128, 160), (90, 130), (200, 250), (240, 320)]


@pytest.fixture(scope="module")
def exported_at_transform_size(tmp_path_factory):
    torch.manual_seed(3)
    model = build_model("solov2_tiny", num_classes=2, min_size=128, max_size=160).eval()
    torch.nn.init.normal_(model.network.head.kernel_out.weight, std=0.2)
    torch.nn.init.constant_(model.network.head.cate_out.bias, 1.0)
    path = tmp_path_factory.mktemp("onnx") / "solov2_tiny_128x160.onnx"
    export_onnx(model, path, input_size=(128, 160))
    return model, path


@pytest.mark.parametrize("frame", _SAME_INPUT_FRAMES)
def test_exported_preprocessing_is_the_eager_transform(exported_at_transform_size, frame):
    from pomona.ops.letterbox import letterbox

    model, path = exported_at_transform_size
    image = torch.rand(3, *frame, generator=torch.Generator().manual_seed(frame[0]))
    with torch.no_grad():
        image_list, _ = model.transform([image])
    assert tuple(image_list.tensors.shape[-2:]) == (128, 160)
    runner = load_onnx_runner(path)
    x, resized = runner.preprocess(image)
    assert resized == tuple(image_list.image_sizes[0])
    assert torch.equal(torch.from_numpy(x), image_list.tensors)  # bit for bit the eager model's input
    # Without the stored rule (files written before it was stored) the frame is scaled to fit.
    _, fitted = letterbox(image, (128, 160), runner.meta["image_mean"], runner.meta["image_std"])
    assert fitted[0] == 128 or fitted[1] == 160


@pytest.mark.parametrize("frame", _SAME_INPUT_FRAMES[1:])
def test_exported_onnx_gives_the_eager_models_masks(exported_at_transform_size, frame):
    # Tolerance: scores and soft masks within 1e-4 / 1e-3 (onnxruntime's float arithmetic differs
    # from PyTorch's in the last bits); binary masks at 0.5 disagree on at most 0.1 % of pixels.
    model, path = exported_at_transform_size
    image = torch.rand(3, *frame, generator=torch.Generator().manual_seed(frame[1]))
    with torch.no_grad():
        (eager,) = model([image])
    (exported,) = load_onnx_runner(path)([image])
    assert len(eager["scores"]) > 0  # the comparison is about something
    assert len(exported["scores"]) == len(eager["scores"])
    torch.testing.assert_close(exported["scores"], eager["scores"], atol=1e-4, rtol=1e-4)
    assert torch.equal(exported["labels"], eager["labels"])
    assert exported["masks"].shape == eager["masks"].shape and eager["masks"].shape[-2:] == frame
    torch.testing.assert_close(exported["masks"].float(), eager["masks"].float(), atol=1e-3, rtol=1e-3)
    disagree = ((exported["masks"].float() > 0.5) != (eager["masks"].float() > 0.5)).float().mean().item()
    assert disagree <= 1e-3


def test_a_frame_larger_than_the_export_is_scaled_to_fit(exported_at_transform_size):
    model, path = exported_at_transform_size
    image = torch.rand(3, 160, 128, generator=torch.Generator().manual_seed(4))  # portrait: transform -> 160 x 128
    runner = load_onnx_runner(path)
    x, resized = runner.preprocess(image)
    assert x.shape == (1, 3, 128, 160) and resized == (128, 102)
    (out,) = runner([image])
    assert out["masks"].shape[-2:] == (160, 128)
    with pytest.raises(ModelError, match="aspect ratio"):  # too thin to resize: named, not an interpolate error
        runner([torch.rand(3, 10, 2000)])


def test_export_rejects_sizes_off_the_stride_grid(exported, tmp_path):
    model, _, _ = exported
    with pytest.raises(ModelError, match="multiple of 32"):
        export_onnx(model, tmp_path / "bad.onnx", input_size=(100, 160))
    assert not (tmp_path / "bad.onnx").exists()


def test_loading_a_missing_or_foreign_file_names_it(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_onnx_runner(tmp_path / "missing.onnx")
    foreign = tmp_path / "foreign.onnx"
    graph = onnx.helper.make_graph([], "g", [], [])
    onnx.save(onnx.helper.make_model(graph), foreign)
    with pytest.raises(CheckpointError, match="no pomona metadata"):
        load_onnx_runner(foreign)
