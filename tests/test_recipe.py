"""The training recipe's pieces: optimisers and parameter groups, cosine schedule, weight EMA (and its
exact resume), data-derived scale ranges, the SOLOv2 position prior."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn as nn

from pomona.engine.config import load_config
from pomona.engine.solver import ModelEMA, build_optimizer, lr_factor, parameter_groups
from pomona.engine.train import build_model_from_config, train
from pomona.errors import ConfigError
from pomona.models.solov2.losses import cell_centres, dynamic_masks
from pomona.ops.levels import derive_scale_ranges, level_counts, resize_scale

from test_engine_tiny_model import tiny_circles  # noqa: F401  (registers the test models)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


class _Net(nn.Module):
    def __init__(self):
        super().__init__()
        self.backbone = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4))
        self.head = nn.Sequential(nn.Conv2d(4, 2, 1), nn.GroupNorm(1, 2))


def _solver(**kw):
    base = load_config(None)["solver"]
    base.update(kw)
    return base


# ----------------------------------------------------------------------------- optimiser

def test_sgd_keeps_one_group_with_every_parameter_decayed():
    net = _Net()
    groups = parameter_groups(net, _solver(optimizer="sgd", weight_decay=1e-4))
    assert len(groups) == 1 and groups[0]["weight_decay"] == 1e-4
    assert [id(p) for p in groups[0]["params"]] == [id(p) for p in net.parameters()]  # the model's order


def test_adamw_decays_only_weights_and_scales_the_backbone_lr():
    net = _Net()
    opt = build_optimizer(net, _solver(optimizer="adamw", base_lr=1e-3, weight_decay=0.05, backbone_lr_factor=0.1))
    assert isinstance(opt, torch.optim.AdamW)
    by_param = {id(p): (g["lr"], g["weight_decay"]) for g in opt.param_groups for p in g["params"]}
    assert by_param[id(net.backbone[0].weight)] == (pytest.approx(1e-4), 0.05)
    assert by_param[id(net.backbone[0].bias)] == (pytest.approx(1e-4), 0.0)
    assert by_param[id(net.backbone[1].weight)] == (pytest.approx(1e-4), 0.0)  # BatchNorm: never decayed
    assert by_param[id(net.head[0].weight)] == (pytest.approx(1e-3), 0.05)
    assert by_param[id(net.head[1].weight)] == (pytest.approx(1e-3), 0.0)  # GroupNorm
    assert len(by_param) == sum(1 for _ in net.parameters())


def test_cosine_schedule_after_warmup():
    solver = _solver(schedule="cosine", min_lr_factor=0.1, warmup_iters=0, epochs=2)
    assert lr_factor(0, 50, solver) == pytest.approx(1.0)
    assert lr_factor(50, 50, solver) == pytest.approx(0.1 + 0.9 * 0.5)  # half way
    assert lr_factor(100, 50, solver) == pytest.approx(0.1)
    assert lr_factor(25, 50, solver) == pytest.approx(0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi / 4)))
    warm = dict(solver, warmup_iters=10, warmup_factor=0.01)
    assert lr_factor(5, 50, warm) == pytest.approx(lr_factor(5, 50, solver) * (0.01 * 0.5 + 0.5))


def test_bad_solver_values_are_reported():
    for override, fragment in [("solver.optimizer=adam", "solver.optimizer"), ("solver.schedule=poly", "solver.schedule"),
                               ("solver.ema_decay=1.0", "solver.ema_decay")]:
        with pytest.raises(ConfigError, match=fragment):
            load_config(None, [override])


# ----------------------------------------------------------------------------- EMA

def test_ema_follows_the_warmup_formula_and_copies_integer_buffers():
    net = nn.BatchNorm1d(3)
    ema = ModelEMA(net, decay=0.9, tau=2.0)
    start = net.weight.detach().clone()
    expected = start.clone()
    for step in range(1, 6):
        with torch.no_grad():
            net.weight.add_(1.0)
            net.num_batches_tracked += 1
        ema.update(net)
        d = 0.9 * (1 - math.exp(-step / 2.0))
        expected = d * expected + (1 - d) * net.weight.detach()
    state = ema.state_dict()
    assert torch.allclose(state["weight"], expected, atol=1e-6)
    assert int(state["num_batches_tracked"]) == 5  # copied, not averaged
    fresh = nn.BatchNorm1d(3)
    fresh.load_state_dict(state)  # the EMA has the model's keys


def _tiny(tmp_path, *extra):
    return load_config(None, [
        "model.name=test_tiny_segmenter", "imports=[test_engine_tiny_model]", f"output_dir={tmp_path}",
        "data.train.source=factory", "data.train.factory=test_engine_tiny_model:tiny_circles",
        "data.train.kwargs={num_images: 8}", "solver.batch_size=2", "solver.epochs=2", "solver.warmup_iters=2",
        "solver.base_lr=0.01", "solver.optimizer=adamw", "solver.schedule=cosine", "solver.ema_decay=0.9",
        "solver.ema_tau=3", "train.progress=false", "train.evaluate=false", *extra,
    ])


def test_ema_training_resumes_exactly_and_prediction_uses_the_average(tmp_path):
    from pomona.engine.checkpoint import load_checkpoint, load_model

    train(_tiny(tmp_path / "full"))
    train(_tiny(tmp_path / "cut", "train.stop_after_iters=3"))
    train(_tiny(tmp_path / "cut"), resume=True)
    full, cut = load_checkpoint(tmp_path / "full" / "checkpoint_last.pt"), load_checkpoint(tmp_path / "cut" / "checkpoint_last.pt")
    assert full["ema_updates"] == cut["ema_updates"] == 8
    for key in full["model"]:
        assert torch.equal(full["model"][key], cut["model"][key]), key
        assert torch.equal(full["ema"][key], cut["ema"][key]), key
    differs = [k for k in full["ema"] if full["ema"][k].is_floating_point()
               and not torch.equal(full["ema"][k], full["model"][k])]
    assert differs  # the average is not the last weights
    model = load_model(tmp_path / "full" / "checkpoint_last.pt")
    for key, value in model.state_dict().items():
        assert torch.equal(value, full["ema"][key]), key


def test_resuming_an_ema_run_from_a_checkpoint_without_ema_fails_clearly(tmp_path):
    from pomona.errors import CheckpointError

    train(_tiny(tmp_path, "solver.ema_decay=0", "train.stop_after_iters=2"))
    with pytest.raises(CheckpointError, match="EMA"):
        train(_tiny(tmp_path), resume=True)


# ----------------------------------------------------------------------------- scale ranges

def test_resize_scale_matches_torchvisions_rule():
    from torchvision.models.detection.transform import GeneralizedRCNNTransform

    for (h, w), (lo, hi) in [((640, 640), (320, 320)), ((480, 640), (240, 320)), ((1080, 1920), (480, 640))]:
        t = GeneralizedRCNNTransform(lo, hi, [0.0] * 3, [1.0] * 3)
        out, _ = t([torch.zeros(3, h, w)])
        assert out.image_sizes[0] == tuple(int(v * resize_scale(h, w, lo, hi)) for v in (h, w))


def test_derived_ranges_share_the_instances_evenly_and_overlap():
    sizes = np.random.default_rng(0).lognormal(np.log(30), 0.3, 5000)
    ranges = derive_scale_ranges(sizes, 5, overlap=1.0)
    counts = level_counts(sizes, ranges)
    assert [c["count"] for c in counts["levels"]] == pytest.approx([1000] * 5, abs=6)  # ranges are rounded to 0.1 px
    assert counts["outside"] == 0 and ranges[0][0] == 1.0 and ranges[-1][1] == 2048.0
    wide = derive_scale_ranges(sizes, 5, overlap=1.25)
    assert all(w[0] <= r[0] and w[1] >= r[1] for w, r in zip(wide, ranges))
    assert level_counts(sizes, wide)["levels_per_instance"] > 1.0
    with pytest.raises(ValueError, match="no box sizes"):
        derive_scale_ranges([], 3)


def test_auto_scale_ranges_come_from_the_training_boxes_at_the_input_size(tmp_path):
    from pomona.data.formats import load_dataset
    from pomona.data.formats.coco import write_coco
    from pomona.data.sample import Instances, Sample

    rng = np.random.default_rng(1)
    samples = []
    for i in range(6):
        side = rng.uniform(20, 80, 4)
        boxes = np.array([[10, 10, 10 + s, 10 + s] for s in side], np.float32)
        samples.append(Sample(image=np.zeros((200, 400, 3), np.uint8), instances=Instances(boxes, np.zeros(4, np.int64)),
                              image_id=i + 1, file_name=f"im{i}.png"))
    write_coco(samples, tmp_path / "d.json", categories=["apple"])
    ds = load_dataset(tmp_path / "d.json")
    cfg = load_config(None, ["model.name=solov2_tiny", "model.kwargs={min_size: 100, max_size: 200, scale_ranges: auto}"])
    model = build_model_from_config(cfg, ds)
    sizes = np.concatenate([np.sqrt((b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])) for b in
                            (s.instances.boxes for s in samples)]) * 0.5  # 400x200 -> 200x100
    assert model.scale_ranges == derive_scale_ranges(sizes, 5)
    assert model.pomona_kwargs["scale_ranges"] == [list(r) for r in model.scale_ranges]  # stored for rebuilding
    with pytest.raises(ConfigError, match="needs the training data"):
        build_model_from_config(cfg)


# ----------------------------------------------------------------------------- position prior

@pytest.mark.parametrize("height, width, grid, unit", [(20, 30, 12, 2.0), (120, 480, 40, 8.0), (270, 480, 36, 2.0)])
def test_position_prior_equals_a_direct_quadratic_in_stride_units(height, width, grid, unit):
    torch.manual_seed(0)
    channels = 8
    kernels = torch.randn(5, channels + 6)
    kernels[:, channels + 3:channels + 5] = -kernels[:, channels + 3:channels + 5].abs()  # discs, as trained
    feats = torch.randn(channels, height, width)
    cells = torch.tensor([0, 13, 50, grid * grid - 1, 77])
    out = dynamic_masks(kernels, feats, cell_centres(grid, (height, width), unit)[cells])
    # Independent: pixel centres and cell centres in mask-feature pixels, offsets / unit, in float64.
    x = torch.arange(width, dtype=torch.float64) + 0.5
    y = torch.arange(height, dtype=torch.float64) + 0.5
    cx = ((cells % grid).double() + 0.5) / grid * width
    cy = ((cells // grid).double() + 0.5) / grid * height
    dx = (x[None, None, :] - cx[:, None, None]) / unit
    dy = (y[None, :, None] - cy[:, None, None]) / unit
    a = kernels[:, channels:].double()[:, :, None, None]
    direct = torch.einsum("ne,ehw->nhw", kernels[:, :channels].double(), feats.double()) + (
        a[:, 0] + a[:, 1] * dx + a[:, 2] * dy + a[:, 3] * dx ** 2 + a[:, 4] * dy ** 2 + a[:, 5] * dx * dy)
    near = direct > -50  # where a mask can be on; far away the logit is hugely negative either way
    assert torch.allclose(out.double()[near], direct[near], atol=5e-3)  # fp32 expansion; 1920-px inputs included
    assert ((out.double() > 0) == (direct > 0)).float().mean() > 0.9999
    with torch.no_grad():  # inference adds the features' logits into the prior's buffer: same numbers
        torch.testing.assert_close(dynamic_masks(kernels, feats, cell_centres(grid, (height, width), unit)[cells]),
                                   out, atol=1e-4, rtol=1e-5)
    plain = dynamic_masks(kernels[:, :channels], feats)  # without the prior: the features alone
    assert torch.allclose(plain.double(), torch.einsum("ne,ehw->nhw", kernels[:, :channels].double(), feats.double()),
                          atol=1e-4)
    # channels-last features (an exported graph's NHWC output, viewed as [E, h, w]): the same masks
    last = feats.permute(1, 2, 0).contiguous().permute(2, 0, 1)
    assert last.stride(0) == 1
    torch.testing.assert_close(dynamic_masks(kernels[:, :channels], last), plain, atol=1e-5, rtol=1e-5)
    with torch.no_grad():
        torch.testing.assert_close(dynamic_masks(kernels, last, cell_centres(grid, (height, width), unit)[cells]),
                                   out, atol=1e-4, rtol=1e-5)
    with pytest.raises(ValueError, match="cell centres"):
        dynamic_masks(kernels, feats)


def test_position_prior_is_isotropic_in_pixels_on_wide_inputs():
    """The same prior coefficients give the same disc in pixels on a square and a 16:9 input."""
    from pomona.models.solov2.losses import prior_unit

    k = torch.zeros(1, 6)
    k[0, :] = torch.tensor([2.0, 0.0, 0.0, -1.0, -1.0, 0.0])
    feats = torch.zeros(0, 1, 1)
    areas = []
    for input_size in [(320, 320), (640, 1152)]:
        feat = (input_size[0] // 4, input_size[1] // 4)
        centres = cell_centres(40, feat, prior_unit(8, input_size, feat))[[20 * 40 + 20]]
        logits = dynamic_masks(k, feats.expand(0, *feat), centres)[0]
        on = (logits > 0).nonzero().float()
        areas.append((len(on), float(on[:, 0].max() - on[:, 0].min()) + 1, float(on[:, 1].max() - on[:, 1].min()) + 1))
    for count, height, width in areas:  # a disc of radius sqrt(2) x 2 mask pixels, not an ellipse
        assert abs(height - width) <= 1 and abs(count - math.pi * 8) <= 4
    assert abs(areas[0][1] - areas[1][1]) <= 1 and abs(areas[0][2] - areas[1][2]) <= 1


def test_position_prior_starts_as_a_disc_around_the_predicting_cell():
    from pomona.models import build_model

    model = build_model("solov2_tiny", num_classes=1, position_prior=True).eval()
    with torch.no_grad():
        images, _ = model.transform([torch.rand(3, 128, 128)])
        cate, kernels, feats = model.network(images.tensors)
    from pomona.models.solov2.losses import prior_unit

    grid = kernels[0].shape[-1]
    cell = 5 * grid + 7
    k = kernels[0][0].flatten(1).t()[cell:cell + 1]
    h, w = feats.shape[-2:]
    unit = prior_unit(model.strides[0], tuple(images.tensors.shape[-2:]), (h, w))
    logits = dynamic_masks(k, feats[0], cell_centres(grid, (h, w), unit)[cell:cell + 1])[0]
    on = (logits > 0).nonzero().float()
    centre = torch.tensor([(5.5 / grid) * h, (7.5 / grid) * w])
    radius = (on + 0.5 - centre).norm(dim=1).max()
    assert len(on) > 0 and radius <= math.sqrt(2) * unit + 1.0  # a disc of sqrt(2) strides (+ a pixel)
    loss = model.train()([torch.rand(3, 128, 128)], [{
        "boxes": torch.tensor([[30.0, 30.0, 70.0, 70.0]]), "labels": torch.tensor([1]),
        "masks": torch.zeros(1, 128, 128, dtype=torch.uint8).index_fill_(1, torch.arange(30, 70), 1)
        .mul_(torch.zeros(1, 128, 128, dtype=torch.uint8).index_fill_(2, torch.arange(30, 70), 1))}])
    assert torch.isfinite(loss["loss_ins"]) and loss["loss_ins"] > 0


def test_position_prior_model_on_the_fast_path_and_onnx_matches_eager(tmp_path):
    """The prior lives in post-processing, which every inference path and the ONNX runner share."""
    from pomona.inference import InferenceConfig, prepare_inference
    from pomona.models import build_model

    torch.manual_seed(0)
    model = build_model("solov2_tiny", num_classes=1, position_prior=True).eval()
    torch.nn.init.constant_(model.network.head.cate_out.bias, 1.0)  # random weights: make cells score
    image = torch.rand(3, 96, 128, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        ref = model([image])[0]
    assert len(ref["scores"]) > 0
    fast = prepare_inference(model, InferenceConfig(precision="fp32"))([image])[0]
    assert len(fast["scores"]) == len(ref["scores"])
    torch.testing.assert_close(fast["scores"], ref["scores"], atol=1e-4, rtol=1e-4)
    assert torch.equal(fast["masks"][:, 0], ref["masks"][:, 0] > 0.5)
    pytest.importorskip("onnxruntime")
    from pomona.models.export import export_onnx, load_onnx_runner

    export_onnx(model, tmp_path / "m.onnx", input_size=(96, 128))
    (onnx_out,) = load_onnx_runner(tmp_path / "m.onnx")([image])
    torch.testing.assert_close(onnx_out["scores"], ref["scores"], atol=1e-4, rtol=1e-4)


# ----------------------------------------------------------------------------- grids that follow the input size

def test_grid_reference_keeps_the_grids_at_the_reference_size_and_scales_them_elsewhere():
    from pomona.models import build_model

    torch.manual_seed(0)
    plain = build_model("solov2_tiny", num_classes=1).eval()
    torch.manual_seed(0)
    scaled = build_model("solov2_tiny", num_classes=1, grid_reference=128).eval()
    x = torch.rand(1, 3, 128, 128)
    with torch.no_grad():
        a, b = plain.network(x), scaled.network(x)
    for u, v in zip(a[0] + a[1], b[0] + b[1]):  # at the reference size: the standard SOLOv2
        assert torch.equal(u, v)
    grids = plain.network.head.num_grids
    assert scaled.network.head.grid_shapes((128, 256)) == [(s, 2 * s) for s in grids]
    assert scaled.network.head.grid_shapes((64, 96)) == [(max(1, round(s / 2)), max(1, round(s * 0.75))) for s in grids]
    with torch.no_grad():
        cate, kernels, _ = scaled.network(torch.rand(1, 3, 128, 256))
    assert [tuple(c.shape[-2:]) for c in cate] == [(s, 2 * s) for s in grids]
    assert [tuple(k.shape[-2:]) for k in kernels] == [(s, 2 * s) for s in grids]


def test_rectangular_grid_assignment_matches_per_axis_cells():
    from pomona.models.solov2.targets import assign_level

    masks = torch.zeros(1, 64, 256, dtype=torch.uint8)
    masks[0, 20:40, 150:170] = 1  # centre of mass (29.5, 159.5)
    boxes = torch.tensor([[150.0, 20.0, 170.0, 40.0]])
    labels, index = assign_level(boxes, torch.tensor([0]), masks, grid=(8, 32), scale_range=(1, 100),
                                 input_size=(64, 256), pos_scale=0.2)
    cells = {(int(i) // 32, int(i) % 32) for i in (index >= 0).nonzero().flatten()}
    # rows: 8 over 64 px (8 px each), cols: 32 over 256 px (8 px each); centre region +-2 px around the centre
    expected = {(r, c) for r in range(int((29.5 - 2) // 8), int((29.5 + 2) // 8) + 1)
                for c in range(int((159.5 - 2) // 8), int((159.5 + 2) // 8) + 1)}
    assert cells == expected and len(labels) == 8 * 32


def test_grids_that_follow_the_input_train_and_run_on_every_path(tmp_path):
    from pomona.inference import InferenceConfig, prepare_inference
    from pomona.models import build_model

    torch.manual_seed(0)
    model = build_model("solov2_tiny", num_classes=1, grid_reference=128, position_prior=True,
                        min_size=96, max_size=192)
    image = torch.rand(3, 96, 192, generator=torch.Generator().manual_seed(2))
    masks = torch.zeros(1, 96, 192, dtype=torch.uint8)
    masks[0, 30:60, 100:140] = 1
    losses = model.train()([image], [{"boxes": torch.tensor([[100.0, 30.0, 140.0, 60.0]]), "labels": torch.tensor([1]),
                                      "masks": masks}])
    assert all(torch.isfinite(v) for v in losses.values())
    model.eval()
    torch.nn.init.constant_(model.network.head.cate_out.bias, 1.0)
    with torch.no_grad():
        ref = model([image])[0]
    assert len(ref["scores"]) > 0
    fast = prepare_inference(model, InferenceConfig(precision="fp32"))([image])[0]  # the folded head too
    torch.testing.assert_close(fast["scores"], ref["scores"], atol=1e-4, rtol=1e-4)
    pytest.importorskip("onnxruntime")
    from pomona.models.export import export_onnx, load_onnx_runner

    export_onnx(model, tmp_path / "m.onnx", input_size=(96, 192))
    (onnx_out,) = load_onnx_runner(tmp_path / "m.onnx")([image])
    torch.testing.assert_close(onnx_out["scores"], ref["scores"], atol=1e-4, rtol=1e-4)


def test_test_cfg_can_come_from_a_config_mapping():
    from pomona.errors import ModelError
    from pomona.models import build_model

    model = build_model("solov2_tiny", test_cfg={"max_per_img": 200, "score_thr": 0.05})
    assert model.test_cfg.max_per_img == 200 and model.test_cfg.score_thr == 0.05 and model.test_cfg.nms_pre == 500
    with pytest.raises(ModelError, match="unknown test_cfg keys"):
        build_model("solov2_tiny", test_cfg={"max_per": 200})
