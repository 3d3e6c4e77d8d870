"""SOLOv2: output shapes, target assignment, empty images, attention switches, parameter counts."""

from __future__ import annotations

import pytest
import torch

from pomona.errors import ModelError
from pomona.models import build_model, list_models
from pomona.models.attention import AttBlock, StripSpatialAttention
from pomona.models.solov2.postprocess import paste_masks
from pomona.models.solov2.targets import assign_level, build_targets, center_of_mass

torch.set_num_threads(2)


def _square_target(y0, x0, h, w, size=(256, 256)):
    masks = torch.zeros((1,) + size, dtype=torch.uint8)
    masks[0, y0 : y0 + h, x0 : x0 + w] = 1
    boxes = torch.tensor([[x0, y0, x0 + w, y0 + h]], dtype=torch.float32)
    return boxes, masks


def _cells(cell_instance, grid, instance=None):
    """(row, col) of the cells assigned to any instance, or to ``instance``."""
    hit = cell_instance >= 0 if instance is None else cell_instance == instance
    return {(int(i) // grid, int(i) % grid) for i in hit.nonzero().flatten()}


# ----------------------------------------------------------------------------- targets


def test_center_of_mass_of_a_square():
    _, masks = _square_target(100, 60, 40, 40)
    cy, cx = center_of_mass(masks)
    assert (cy.item(), cx.item()) == pytest.approx((119.5, 79.5))


def test_small_instance_trains_only_the_finest_level_with_centre_cells():
    # 40 x 40 square at rows 100..139, cols 60..99 of a 256 x 256 input: sqrt(wh) = 40 -> (1, 96) only.
    boxes, masks = _square_target(100, 60, 40, 40)
    labels = torch.tensor([0])
    ranges = ((1, 96), (48, 192), (96, 384), (192, 768), (384, 2048))
    grids = (40, 36, 24, 16, 12)
    hits = []
    for grid, scale_range in zip(grids, ranges):
        cell_labels, cell_instance = assign_level(
            boxes, labels, masks, grid=grid, scale_range=scale_range, input_size=(256, 256)
        )
        hits.append(bool((cell_instance >= 0).any()))
        assert torch.equal(cell_labels == 0, cell_instance >= 0)  # background label is num_classes=1
    assert hits == [True, False, False, False, False]
    # By hand at S = 40 (cells of 6.4 px): centre (119.5, 79.5) -> cell (18, 12); the centre region
    # is +-0.2 * 20 = +-4 px -> rows 115.5..123.5 -> 18..19, cols 75.5..83.5 -> 11..13.
    _, cell_instance = assign_level(boxes, labels, masks, grid=40, scale_range=ranges[0], input_size=(256, 256))
    assert _cells(cell_instance, 40) == {(r, c) for r in (18, 19) for c in (11, 12, 13)}


def test_large_instance_trains_two_overlapping_levels_and_is_capped_to_centre_plus_minus_one():
    # 200 x 200 square: sqrt(wh) = 200 -> levels (96, 384) and (192, 768).
    boxes, masks = _square_target(20, 30, 200, 200)
    labels = torch.tensor([0])
    ranges = ((1, 96), (48, 192), (96, 384), (192, 768), (384, 2048))
    positive_levels = [
        level
        for level, (grid, scale_range) in enumerate(zip((40, 36, 24, 16, 12), ranges))
        if (assign_level(boxes, labels, masks, grid=grid, scale_range=scale_range, input_size=(256, 256))[1] >= 0).any()
    ]
    assert positive_levels == [2, 3]
    # S = 24 (10.67 px cells): centre (119.5, 129.5) -> cell (11, 12); +-20 px would reach +-2 cells,
    # the cap keeps the 3 x 3 block around the centre cell.
    _, cell_instance = assign_level(boxes, labels, masks, grid=24, scale_range=ranges[2], input_size=(256, 256))
    assert _cells(cell_instance, 24) == {(r, c) for r in (10, 11, 12) for c in (11, 12, 13)}


def test_empty_mask_and_no_instances_give_no_positives():
    boxes, masks = _square_target(10, 10, 30, 30)
    masks[:] = 0
    _, cell_instance = assign_level(boxes, torch.tensor([0]), masks, grid=40, scale_range=(1, 96), input_size=(256, 256))
    assert not (cell_instance >= 0).any()
    labels, cell_instance = assign_level(
        torch.zeros(0, 4), torch.zeros(0, dtype=torch.int64), torch.zeros(0, 256, 256, dtype=torch.uint8),
        grid=12, scale_range=(1, 96), input_size=(256, 256), num_classes=3,
    )
    assert labels.shape == (144,) and (labels == 3).all() and (cell_instance == -1).all()


def test_overlapping_instances_later_one_wins_and_labels_are_zero_based():
    b1, m1 = _square_target(100, 100, 40, 40)
    b2, m2 = _square_target(108, 108, 40, 40)
    target = {"boxes": torch.cat([b1, b2]), "labels": torch.tensor([1, 2]), "masks": torch.cat([m1, m2])}
    (level,) = build_targets([target], num_grids=(40,), scale_ranges=((1, 96),), input_size=(256, 256),
                             pos_scale=0.2, num_classes=2)
    assert level.labels.shape == (1, 1600)
    alone = [
        _cells(assign_level(b, torch.tensor([0]), m, grid=40, scale_range=(1, 96), input_size=(256, 256))[1], 40)
        for b, m in ((b1, m1), (b2, m2))
    ]
    assert alone[0] & alone[1]  # the two instances compete for some cells
    assert _cells(level.instance_index[0], 40, instance=1) == alone[1]  # the later one wins them all
    assert _cells(level.instance_index[0], 40, instance=0) == alone[0] - alone[1]
    assert set(level.labels[0][level.instance_index[0] == 1].tolist()) == {1}  # label 2 -> index 1
    assert set(level.labels[0][level.instance_index[0] == 0].tolist()) == {0}
    assert alone[0] - alone[1]  # and the earlier one keeps the rest


# ----------------------------------------------------------------------------- model


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return build_model("solov2_tiny", num_classes=2)


def test_per_level_output_shapes(tiny):
    tiny.eval()
    with torch.no_grad():
        cate, kernels, mask_feats = tiny.network(torch.zeros(2, 3, 128, 192))
    grids = tiny.network.head.num_grids
    assert [tuple(c.shape) for c in cate] == [(2, 2, s, s) for s in grids]
    e = tiny.network.mask_branch.out_channels
    assert [tuple(k.shape) for k in kernels] == [(2, e, s, s) for s in grids]
    assert tuple(mask_feats.shape) == (2, e, 32, 48)
    assert tiny.strides == [8, 8, 16, 32, 32]


def test_image_without_instances_trains_and_predicts(tiny):
    image = torch.rand(3, 100, 140)
    empty = {"boxes": torch.zeros(0, 4), "labels": torch.zeros(0, dtype=torch.int64),
             "masks": torch.zeros(0, 100, 140, dtype=torch.uint8)}
    tiny.train()
    losses = tiny([image], [empty])
    assert set(losses) == {"loss_ins", "loss_cate"}
    assert all(torch.isfinite(v) for v in losses.values())
    assert losses["loss_ins"].item() == 0.0 and losses["loss_cate"].item() > 0
    sum(losses.values()).backward()
    tiny.eval()
    tiny.test_cfg.score_thr = 1.1  # nothing can pass: the empty path must keep the contract's shapes
    try:
        with torch.no_grad():
            (out,) = tiny([image])
    finally:
        tiny.test_cfg.score_thr = 0.1
    assert out["boxes"].shape == (0, 4) and out["boxes"].dtype == torch.float32
    assert out["labels"].shape == (0,) and out["labels"].dtype == torch.int64
    assert out["scores"].shape == (0,)
    assert out["masks"].shape == (0, 1, 100, 140)


def test_eval_outputs_follow_the_contract(tiny):
    tiny.eval()
    tiny.test_cfg.score_thr = 0.0  # random weights: let everything through to exercise the full path
    try:
        with torch.no_grad():
            outs = tiny([torch.rand(3, 90, 120), torch.rand(3, 64, 64)])
    finally:
        tiny.test_cfg.score_thr = 0.1
    for out, (h, w) in zip(outs, [(90, 120), (64, 64)]):
        n = len(out["scores"])
        assert out["masks"].shape == (n, 1, h, w) and out["boxes"].shape == (n, 4)
        if n:
            assert out["labels"].min() >= 1 and out["labels"].max() <= 2
            assert (out["scores"][:-1] >= out["scores"][1:]).all()
            binary = out["masks"][:, 0] > 0.5
            for box, mask in zip(out["boxes"], binary):  # boxes enclose exactly the final masks
                ys, xs = mask.nonzero(as_tuple=True)
                assert box.tolist() == [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]


def test_training_requires_masks(tiny):
    tiny.train()
    with pytest.raises(ModelError, match="masks"):
        tiny([torch.rand(3, 64, 64)], [{"boxes": torch.zeros(0, 4), "labels": torch.zeros(0, dtype=torch.int64)}])


def test_paste_masks_undoes_padding_and_resize():
    # A mask covering the left half of a 60 x 80 resized image inside a 64 x 96 padded input.
    feat = torch.zeros(1, 16, 24)
    feat[0, :15, :10] = 1.0
    pasted = paste_masks(feat, (64, 96), (60, 80), (120, 160))
    assert pasted.shape == (1, 1, 120, 160)
    assert pasted[0, 0, 60, 10] > 0.9 and pasted[0, 0, 60, 150] < 0.1


# ----------------------------------------------------------------------------- attention


def test_strip_attention_sees_the_whole_column_then_row():
    att = StripSpatialAttention(4, kernel_size=2 * 12 - 1)
    x = torch.zeros(1, 4, 12, 12, requires_grad=True)
    att.attention_map(x)[0, 0, 0, 0].backward()
    reached = x.grad.abs().sum(1)[0] > 0
    assert reached.all()  # one output position depends on every input position
    small = StripSpatialAttention(4, kernel_size=3)
    x = torch.zeros(1, 4, 12, 12, requires_grad=True)
    small.attention_map(x)[0, 0, 0, 0].backward()
    assert (x.grad.abs().sum(1)[0] > 0).sum() == 4  # 2 x 2 reach at the corner


@pytest.mark.parametrize("axis", ["vertical", "horizontal"])
@pytest.mark.parametrize("in_ch,out_ch,k,h,w", [(1, 1, 23, 12, 9), (3, 2, 5, 7, 11), (2, 1, 79, 10, 13)])
def test_strip_conv_equals_a_zero_padded_k_by_1_conv(axis, in_ch, out_ch, k, h, w):
    import torch.nn.functional as F

    from pomona.models.attention import StripConv

    strip = StripConv(in_ch, out_ch, k, axis)
    x = torch.rand(2, in_ch, h, w)
    weight = strip.weight[:, :, :, None] if axis == "vertical" else strip.weight[:, :, None, :]
    padding = (k // 2, 0) if axis == "vertical" else (0, k // 2)
    with torch.no_grad(), torch.backends.mkldnn.flags(enabled=False):  # the reference conv, not oneDNN's
        expected = F.conv2d(x, weight, strip.bias, padding=padding)
        torch.testing.assert_close(strip(x), expected, atol=1e-5, rtol=1e-5)


def test_att_block_gates_by_a_map_in_zero_one():
    block = AttBlock(8, 16, separable=True, kernel_size=5, num_groups=4)
    x = torch.rand(2, 8, 10, 10)
    inner = block.act(block.norm(block.conv(x)))
    gate = block.attention.attention_map(inner)
    assert gate.shape == (2, 1, 10, 10) and (gate > 0).all() and (gate < 1).all()
    assert torch.allclose(block(x), inner * gate)
    with pytest.raises(ModelError):
        StripSpatialAttention(8, kernel_size=4)


@pytest.mark.parametrize("place,mask_att,kernel_att", [
    ("none", 0, 0), ("mask_feature", 7, 0), ("kernel", 0, 2), ("both", 7, 2),
])
def test_attention_switch_places_att_blocks(place, mask_att, kernel_att):
    model = build_model("solov2_tiny", attention=place)
    count = lambda m: sum(isinstance(x, AttBlock) for x in m.modules())  # noqa: E731
    # Mask branch: 1 + 1 + 2 + 3 convs for P2..P5; kernel tower: head_convs = 2.
    assert count(model.network.mask_branch) == mask_att
    assert count(model.network.head.kernel_tower) == kernel_att
    assert count(model.network.head.cate_tower) == 0
    with pytest.raises(ModelError):
        build_model("solov2_tiny", attention="everywhere")


# ----------------------------------------------------------------------------- fidelity


def _params(module):
    return sum(p.numel() for p in module.parameters())


def test_solov2_r50_parameter_count_matches_the_paper_and_its_breakdown():
    model = build_model("solov2_r50", num_classes=1)
    net = model.network
    # Independent arithmetic (FACTS.md): 3x3 convs without bias + GN(2 x channels) per block.
    kernel = 258 * 512 * 9 + 3 * 512 * 512 * 9 + 4 * 1024 + (512 * 256 * 9 + 256)
    cate = 256 * 512 * 9 + 3 * 512 * 512 * 9 + 4 * 1024 + (512 * 1 * 9 + 1)
    mask = (3 * 256 + 258) * 128 * 9 + 3 * 128 * 128 * 9 + 7 * 256 + 128 * 256 + 512
    fpn = (256 + 512 + 1024 + 2048) * 256 + 4 * 256 + 4 * (256 * 256 * 9 + 256)
    assert _params(net.head.kernel_tower) + _params(net.head.kernel_out) == kernel == 9_450_752
    assert _params(net.head.cate_tower) + _params(net.head.cate_out) == cate
    assert _params(net.mask_branch) == mask
    assert _params(net.neck) == fpn
    assert _params(net.backbone) == 23_508_032  # torchvision ResNet-50 without fc
    assert abs(_params(model) - 46.23e6) / 46.23e6 < 0.005


def test_paper_model_is_smaller_than_solov2_r50_and_ablations_order():
    counts = {name: _params(build_model(name)) for name in
              ("solov2_effv2s", "solov2_effv2s_att", "solov2_effv2s_att_mask", "solov2_effv2s_att_kernel")}
    assert counts["solov2_effv2s_att"] < 46.23e6
    # The mask-feature Att-Blocks use depthwise separable convs: fewer params than the plain branch.
    assert counts["solov2_effv2s_att_mask"] < counts["solov2_effv2s"]
    # The kernel-branch Att-Blocks keep regular convs and add only the strip attention (tiny).
    assert 0 < counts["solov2_effv2s_att_kernel"] - counts["solov2_effv2s"] < 10_000
    assert counts["solov2_effv2s_att"] == counts["solov2_effv2s_att_mask"] + (
        counts["solov2_effv2s_att_kernel"] - counts["solov2_effv2s"])


def test_every_solov2_builder_is_registered_and_takes_num_classes():
    names = [n for n in list_models() if n.startswith("solov2_")]
    assert {"solov2_r50", "solov2_effv2s", "solov2_effv2s_att", "solov2_effv2s_att_mask",
            "solov2_effv2s_att_kernel", "solov2_r18_lite", "solov2_mbv3_att"} <= set(names)
    model = build_model("solov2_mbv3_att", num_classes=3)
    assert model.num_classes == 3 and model.network.head.cate_out.out_channels == 3


# ----------------------------------------------------------------------------- cost and CLI


def test_strip_attention_costs_the_papers_h2w_plus_hw2():
    from torch.utils.flop_counter import FlopCounterMode

    channels, height, width = 16, 12, 20
    att = StripSpatialAttention(channels, kernel_size=7, mid_channels=1)
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        att.attention_map(torch.zeros(1, channels, height, width))
    # 1x1 squeeze C -> 1, then one dense [H, H] and one [W, W] band matrix: 2 FLOPs per multiply-add.
    expected = 2 * (channels * height * width + height * height * width + height * width * width)
    assert counter.get_total_flops() == expected
    assert sum(p.numel() for p in att.parameters()) == (channels + 1) + (7 + 1) + (7 + 1)


def test_model_info_cli_reports_params_and_flops(capsys):
    import json

    from pomona.cli import main
    from pomona.model_info import count_flops

    assert main(["model", "info", "solov2_tiny", "--input", "160x128", "--no-latency", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    model = build_model("solov2_tiny")
    assert info["params"]["total"] == _params(model)
    assert info["params"]["head.kernel_branch"] + info["params"]["head.category_branch"] == _params(model.network.head)
    assert info["flops"] == count_flops(model, (128, 160)) > 0
    assert info["network_input"] == {"width": 160, "height": 128}
    assert main(["model", "info", "solov2_tiny", "--input", "160by128"]) == 2
    assert "WIDTHxHEIGHT" in capsys.readouterr().err
    assert main(["model", "list", "--json"]) == 0
    assert "solov2_effv2s_att" in json.loads(capsys.readouterr().out)


def test_maskness_sums_a_few_masks_at_a_time_as_one_product_does():
    from pomona.models.solov2.postprocess import _sum_where

    gen = torch.Generator().manual_seed(0)
    probs = torch.rand(40, 23, 31, generator=gen)
    binary = probs > 0.5
    expected = (probs * binary).flatten(1).sum(1)
    for chunk in (1, 16, 64):  # several chunks with a short last one, and one chunk
        torch.testing.assert_close(_sum_where(probs, binary, chunk), expected)
    assert _sum_where(probs[:0], binary[:0]).shape == (0,)


@pytest.mark.parametrize("dtype", [torch.bool, torch.float32])
def test_count_on_counts_in_slices_as_one_sum_does(monkeypatch, dtype):
    import pomona.ops.bool_reductions as reductions

    gen = torch.Generator().manual_seed(0)
    masks = (torch.rand(37, 19, 23, generator=gen) > 0.6).to(dtype)
    expected = (masks != 0).flatten(1).sum(1).float()
    for chunk in (19 * 23 * 5, 19 * 23 * 36, 1, 1 << 19):  # short last slice, 2 slices, 1 row each, one sum
        monkeypatch.setattr(reductions, "COUNT_CHUNK", chunk)
        got = reductions.count_on(masks)
        assert got.dtype == torch.float32 and torch.equal(got, expected), chunk
    assert reductions.count_on(masks[:0]).shape == (0,)


@pytest.mark.parametrize("prior", [False, True])
def test_candidate_masks_made_a_chunk_at_a_time_equal_the_whole_batch(prior):
    from pomona.models.solov2.losses import PRIOR_TERMS
    from pomona.models.solov2.postprocess import _candidate_masks

    gen = torch.Generator().manual_seed(1)
    feats = torch.randn(8, 24, 40, generator=gen)
    kernels = torch.randn(37, 8 + (PRIOR_TERMS if prior else 0), generator=gen) * 0.5
    centres = torch.rand(37, 4, generator=gen) * 20 + 1 if prior else None
    probs, binary, area, sums = _candidate_masks(kernels, feats, centres, 0.5)
    assert probs is not None and binary.dtype == torch.bool and 0 < int(binary.sum()) < binary.numel()
    torch.testing.assert_close(area, binary.flatten(1).sum(1).float(), rtol=0, atol=0)
    torch.testing.assert_close(sums, (probs * binary).flatten(1).sum(1))
    for chunk in (5, 16, 64):
        none, binary2, area2, sums2 = _candidate_masks(kernels, feats, centres, 0.5, chunk=chunk, max_bytes=0)
        assert none is None  # not kept: the caller remakes the few it keeps
        assert torch.equal(binary2, binary) and torch.equal(area2, area)
        torch.testing.assert_close(sums2, sums)
