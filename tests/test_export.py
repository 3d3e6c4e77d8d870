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


def test_runner_matches_the_model_when_no_resize_is_needed(exported):
    # 128 x 160 fits the export size exactly, so the runner's and the model's transforms agree.
    model, path, _ = exported
    model.transform.min_size, model.transform.max_size = (128,), 160
    image = torch.rand(3, 128, 160, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        (expected,) = model([image])
    (got,) = load_onnx_runner(path)([image])
    assert len(got["scores"]) == len(expected["scores"])
    torch.testing.assert_close(got["scores"], expected["scores"], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(got["boxes"], expected["boxes"], atol=1.0, rtol=0)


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
