"""The edge SOLOv2 builders: shapes at several input sizes, documented parameter counts, data-derived
scale ranges, a short overfit to mask IoU > 0.8, ONNX Runtime / OpenVINO parity with eager.

Tolerances of the exported paths (fp32, BatchNorm folded into the convs by the runtimes and by
pomona's fast path): raw outputs within 1e-3 absolute + 1e-3 relative of eager fp32.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn as nn

from pomona.errors import ModelError
from pomona.models import build_model, get_builder

EDGE = ("solov2_edge_p34", "solov2_edge_p34_att", "solov2_edge_p345", "solov2_edge_p34_slim")
APPLEBBCH81_TRAIN = Path(__file__).resolve().parents[2] / "shared" / "data" / "applebbch81" / "train.json"


def _edge(name: str, **kwargs):
    torch.manual_seed(0)
    return build_model(name, pretrained=False, **kwargs)


@pytest.mark.parametrize("name", EDGE)
def test_network_shapes_follow_the_input_size(name):
    model = _edge(name).eval()
    strides = model.strides
    assert strides == [8, 16] if "p345" not in name else strides == [8, 16, 32]
    for height, width in ((64, 96), (128, 128), (96, 160)):
        with torch.no_grad():
            cate, kernels, feats = model.network(torch.rand(1, 3, height, width))
        assert [tuple(c.shape) for c in cate] == [(1, 1, height // s, width // s) for s in strides]
        assert [tuple(k.shape) for k in kernels] == [(1, 64, height // s, width // s) for s in strides]
        assert tuple(feats.shape) == (1, 64, height // 4, width // 4)
        # what the targets are built on: the same grids, from the head
        assert model.network.head.grid_shapes((height, width)) == [(height // s, width // s) for s in strides]


def test_full_model_takes_images_of_any_size():
    model = _edge("solov2_edge_p34", min_size=96, max_size=128).eval()
    with torch.no_grad():
        outputs = model([torch.rand(3, 70, 100), torch.rand(3, 96, 96)])
    assert [tuple(o["masks"].shape[-2:]) for o in outputs] == [(70, 100), (96, 96)]
    assert all(o["masks"].shape[0] == o["scores"].shape[0] == o["boxes"].shape[0] for o in outputs)


def _conv_params(cin, cout, k, bias=False):
    return cin * cout * k * k + (cout if bias else 0)


def _expected_params(levels: int, attention: bool, head: int = 96, mask_out_kernel: int = 3) -> int:
    """The parameter count computed from the design (independently of the modules): ``head`` is the
    tower width, ``mask_out_kernel`` the kernel of the mask branch's last conv (64 -> E = 64)."""
    from pomona.models.efficientnet_lite import efficientnet_lite_backbone

    backbone = sum(p.numel() for p in efficientnet_lite_backbone("efficientnet_lite0", pretrained=False).parameters())
    bn = lambda c: 2 * c  # noqa: E731  (weight + bias; running statistics are buffers)
    fpn = sum(_conv_params(c, 96, 1) + bn(96) + _conv_params(96, 96, 3) + bn(96) for c in (40, 112, 320))
    # one 3x3 conv-BN per skip/level, the shared tower (2 convs, a BatchNorm per level), two output convs
    width = head  # the tower reads the 96-channel FPN maps + 2 coordinates
    head = _conv_params(98, width, 3) + _conv_params(width, width, 3) + levels * 2 * bn(width)
    head += _conv_params(width, 64, 3, bias=True) + _conv_params(width, 1, 3, bias=True)
    mask = (_conv_params(98, 64, 3) + bn(64) + _conv_params(64, 256, 1) + bn(256) + _conv_params(24, 64, 1) + bn(64)
            + _conv_params(64, 64, mask_out_kernel) + bn(64))
    if attention:  # strip attention (squeeze 1x1 to 1 channel, K x 1, 1 x K): C + 1 + K + 1 + K + 1
        head += 2 * (width + 1 + 2 * 159 + 2)  # K = 2 * 80 - 1: the whole axis at the 640 reference
        mask += 64 + 1 + 2 * 31 + 2
    return backbone + fpn + head + mask


@pytest.mark.parametrize("name, levels, attention, head, mask_out_kernel",
                         [("solov2_edge_p34", 2, False, 96, 3), ("solov2_edge_p34_att", 2, True, 96, 3),
                          ("solov2_edge_p345", 3, False, 96, 3), ("solov2_edge_p34_slim", 2, False, 64, 1)])
def test_parameter_count_is_the_documented_one(name, levels, attention, head, mask_out_kernel):
    count = sum(p.numel() for p in _edge(name).parameters())
    assert count == _expected_params(levels, attention, head, mask_out_kernel)
    documented = re.search(r"([\d,]+) parameters", get_builder(name).__doc__ or "")
    assert documented is not None, f"{name}'s docstring states no parameter count"
    assert int(documented.group(1).replace(",", "")) == count


def test_head_convs_are_shared_by_the_levels_with_a_batchnorm_each():
    head = _edge("solov2_edge_p345").network.head
    first = [tower[0][0] for tower in head.towers]
    norms = [tower[0][1] for tower in head.towers]
    assert all(conv is first[0] for conv in first)
    assert len({id(n) for n in norms}) == 3
    assert not any(isinstance(m, nn.GroupNorm) for m in head.modules())


def test_bad_options_are_refused():
    with pytest.raises(ModelError, match="head_levels"):
        _edge("solov2_edge_p34", head_levels=("p2",), scale_ranges=((1, 2048),))
    with pytest.raises(ModelError, match="no default scale ranges for 1"):
        _edge("solov2_edge_p34", head_levels=("p4",))
    with pytest.raises(ModelError, match="attention"):
        _edge("solov2_edge_p34", attention="everywhere")
    with pytest.raises(ModelError, match="scale ranges"):
        _edge("solov2_edge_p34", scale_ranges=((1, 64),))
    with pytest.raises(ModelError, match="out_kernel 3 or 1"):
        _edge("solov2_edge_p34", mask_out_kernel=5)


def test_slim_design_changes_only_the_head_width_and_the_last_mask_conv():
    default, slim = _edge("solov2_edge_p34"), _edge("solov2_edge_p34_slim")
    shapes = {k: tuple(v.shape) for k, v in default.state_dict().items()}
    slim_shapes = {k: tuple(v.shape) for k, v in slim.state_dict().items()}
    assert slim_shapes.keys() == shapes.keys()
    changed = {k for k in shapes if shapes[k] != slim_shapes[k]}
    assert changed and all(k.startswith(("network.head.", "network.mask_branch.out.")) for k in changed)
    assert slim_shapes["network.mask_branch.out.0.weight"] == (64, 64, 1, 1)
    assert shapes["network.mask_branch.out.0.weight"] == (64, 64, 3, 3)
    assert slim.network.head.towers[0][0][0].out_channels == 64
    assert default.network.head.towers[0][0][0].out_channels == 96


@pytest.mark.skipif(not APPLEBBCH81_TRAIN.exists(), reason="AppleBBCH81 is not in ../shared/data (skipped)")
def test_default_scale_ranges_are_derived_from_applebbch81_at_640x480():
    from pomona.models.solov2.builders import EDGE_SCALE_RANGES
    from pomona.ops.levels import derive_scale_ranges

    data = json.loads(APPLEBBCH81_TRAIN.read_text())
    images = {im["id"]: im for im in data["images"]}
    sizes = []
    for ann in data["annotations"]:
        image = images[ann["image_id"]]
        scale = min(480 / min(image["height"], image["width"]), 640 / max(image["height"], image["width"]))
        sizes.append(math.sqrt(max(ann["bbox"][2], 0) * max(ann["bbox"][3], 0)) * scale)
    for levels, ranges in EDGE_SCALE_RANGES.items():
        assert [tuple(r) for r in ranges] == derive_scale_ranges(np.array(sizes), levels)
    assert _edge("solov2_edge_p34").scale_ranges == EDGE_SCALE_RANGES[2]


# ------------------------------------------------------------------------------------------ overfit
def _scene(discs, height=128, width=160, seed=0):
    """A noisy synthetic scene with red discs ``(cy, cx, r)`` (apples) and its targets."""
    gen = torch.Generator().manual_seed(seed)
    ys, xs = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    image = torch.full((3, height, width), 0.25) + 0.1 * torch.rand(3, height, width, generator=gen)
    masks, boxes = [], []
    for cy, cx, r in discs:
        mask = (ys - cy) ** 2 + (xs - cx) ** 2 <= r * r
        image[0][mask], image[1][mask], image[2][mask] = 0.85, 0.2, 0.15
        rows, cols = mask.nonzero(as_tuple=True)
        boxes.append([cols.min(), rows.min(), cols.max() + 1, rows.max() + 1])
        masks.append(mask.to(torch.uint8))
    return image, {"boxes": torch.tensor(boxes, dtype=torch.float32),
                   "labels": torch.ones(len(discs), dtype=torch.int64), "masks": torch.stack(masks)}


def _recalibrate_batchnorm(model, images) -> None:
    """Re-estimate the BatchNorm statistics on ``images`` with the final weights (precise BN).

    After a short run at a high learning rate the running averages (momentum 0.1) still mix in the
    statistics of earlier weights; a real run is long enough for them to settle.
    """
    for module in model.modules():
        if isinstance(module, nn.BatchNorm2d):
            module.reset_running_stats()
            module.momentum = None  # a cumulative average
    model.train()
    with torch.no_grad():
        batch = model.transform(list(images))[0].tensors
        for _ in range(3):
            model.network(batch)


@pytest.mark.parametrize("name", ["solov2_edge_p34", "solov2_edge_p34_slim"])
def test_overfitting_two_scenes_reaches_mask_iou_above_0_8(name):
    from test_solov2_train import best_confident_ious, overfit

    torch.set_num_threads(2)
    # apples of 22-40 px: both head levels get positives under the 128 x 160 scale ranges below; the
    # position prior (as the AppleBBCH81 recipe trains) makes masks local from the first step
    model = _edge(name, min_size=128, max_size=160, scale_ranges=((1, 32), (24, 2048)), position_prior=True)
    images, targets = zip(_scene([(40, 45, 11), (84, 110, 20)], seed=1), _scene([(70, 60, 16), (35, 120, 13)], seed=2))
    history = overfit(model, images, targets, 120, 5e-3)
    assert history[-1]["loss_ins"] < 0.3 * history[0]["loss_ins"]
    _recalibrate_batchnorm(model, images)
    for iou in best_confident_ious(model, images, targets):
        assert (iou > 0.8).all(), iou  # every apple found by a confident mask


# ------------------------------------------------------------------------------------------ parity
def _with_trained_like_norms(model):
    """Random BatchNorm statistics and affine terms, so that folding them is not a no-op."""
    gen = torch.Generator().manual_seed(3)
    for module in model.modules():
        if isinstance(module, nn.BatchNorm2d):
            n = module.num_features
            module.running_mean.copy_(0.1 * torch.randn(n, generator=gen))
            module.running_var.copy_(0.5 + torch.rand(n, generator=gen))
            module.weight.data.copy_(0.5 + torch.rand(n, generator=gen))
            module.bias.data.copy_(0.1 * torch.randn(n, generator=gen))
    return model.eval()


@pytest.mark.parametrize("name", EDGE)
def test_onnx_export_matches_eager(name, tmp_path):
    pytest.importorskip("onnxruntime", reason="onnxruntime is not installed (pip install pomona[deploy])")
    from pomona.models.export import SOLOv2Runner, export_onnx, load_onnx_runner

    model = _with_trained_like_norms(_edge(name, min_size=128, max_size=160))
    path = tmp_path / f"{name}.onnx"
    meta = export_onnx(model, path, input_size=(128, 160))
    assert meta["strides"] == model.strides and meta["num_grids"] == list(model.network.head.num_grids)
    image = torch.rand(3, 100, 150, generator=torch.Generator().manual_seed(1))
    onnx_runner, torch_runner = load_onnx_runner(path), SOLOv2Runner.from_model(model, (128, 160))
    onnx_runner([image]), torch_runner([image])
    assert len(onnx_runner.last_network_outputs) == 2 * len(model.strides) + 1
    for a, b in zip(onnx_runner.last_network_outputs, torch_runner.last_network_outputs):
        assert a.shape == b.shape
        torch.testing.assert_close(a, b, atol=1e-3, rtol=1e-3)


@pytest.mark.parametrize("name", ["solov2_edge_p34_att", "solov2_edge_p34_slim"])
@pytest.mark.parametrize("backend", ["eager", "openvino"])
def test_fast_paths_fold_the_batchnorms_and_match_eager(backend, name):
    if backend == "openvino":
        pytest.importorskip("openvino", reason="openvino is not installed (pip install pomona[deploy])")
    from pomona.inference import REFERENCE, InferenceConfig, prepare_inference

    model = _with_trained_like_norms(_edge(name, min_size=128, max_size=160))
    reference = prepare_inference(model, REFERENCE)
    fast = prepare_inference(model, InferenceConfig(precision="fp32", backend=backend))
    if backend == "eager":  # every BatchNorm of the network folds into its conv
        assert not any(isinstance(m, nn.BatchNorm2d) for m in fast.network.modules())
    image = torch.rand(3, 128, 160, generator=torch.Generator().manual_seed(2))
    x_ref = reference.preprocess([image])[0]
    x_fast = fast.preprocess([image])[0]
    expected = reference.run_network(x_ref)
    got = fast.run_network(x_fast)
    for a, b in zip([*got[0], *got[1], got[2]], [*expected[0], *expected[1], expected[2]]):
        torch.testing.assert_close(a.float(), b.float(), atol=1e-3, rtol=1e-3)
