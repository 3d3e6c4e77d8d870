"""BoxInst-style box-supervised mask loss for SOLOv2 (``mask_loss="boxinst"``).

Every number is checked against an independent computation: per-pixel numpy loops for the LAB
conversion, the box masks, the projection and the pairwise terms, and a per-cell reference of the
Dice + focal loss for ``mask_loss="dice"``.
"""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import torch

from pomona.data.box_to_mask import derive_masks
from pomona.data.sample import Instances, Sample
from pomona.engine.data import sample_to_tensors
from pomona.errors import ModelError
from pomona.models import build_model
from pomona.models.solov2.losses import (
    box_masks,

    color_similarity,
    dynamic_masks,
    pairwise_loss,
    projection_loss,
    rgb_to_lab,
    solov2_losses,
)
from pomona.models.solov2.targets import LevelTargets, build_targets, mask_targets

torch.set_num_threads(1)

THETA, TAU, DILATION = 2.0, 0.3, 2


# ----------------------------------------------------------------------------- numpy references


def _lab_reference(rgb: np.ndarray) -> np.ndarray:
    """CIE L*a*b* (D65) of one sRGB colour in 0..1, written out from the CIE/sRGB definitions."""
    def linear(c):
        return ((c + 0.055) / 1.055) ** 2.4 if c > 0.04045 else c / 12.92

    r, g, b = (linear(float(c)) for c in rgb)
    x = (0.412453 * r + 0.357580 * g + 0.180423 * b) / 0.95047
    y = 0.212671 * r + 0.715160 * g + 0.072169 * b
    z = (0.019334 * r + 0.119193 * g + 0.950227 * b) / 1.08883

    def f(t):
        return t ** (1 / 3) if t > 0.008856 else 7.787 * t + 16 / 116

    return np.array([116 * f(y) - 16, 500 * (f(x) - f(y)), 200 * (f(y) - f(z))])


def _box_mask_reference(box, input_size, out_size) -> np.ndarray:
    """Pixels whose centre lies in the box, one by one."""
    (height, width), (in_h, in_w) = out_size, input_size
    sy, sx = in_h / height, in_w / width
    out = np.zeros(out_size, np.float32)
    for y in range(height):
        for x in range(width):
            out[y, x] = box[0] <= (x + 0.5) * sx < box[2] and box[1] <= (y + 0.5) * sy < box[3]
    return out


def _dice(p: np.ndarray, t: np.ndarray, eps: float = 1e-5) -> float:
    return 1 - 2 * (p * t).sum() / ((p * p).sum() + (t * t).sum() + eps)


def _projection_reference(logits: np.ndarray, box: np.ndarray) -> float:
    probs = 1 / (1 + np.exp(-logits.astype(np.float64)))
    return _dice(probs.max(0), box.max(0)) + _dice(probs.max(1), box.max(1))


def _pairwise_reference(logits, box, lab, valid, theta=THETA, tau=TAU, dilation=DILATION):
    """Double loop over pixels i inside the box and their 8 dilated neighbours j -> (loss, pairs, dropped)."""
    probs = 1 / (1 + np.exp(-logits.astype(np.float64)))
    height, width = logits.shape
    total, pairs, dropped = 0.0, 0, 0
    for y in range(height):
        for x in range(width):
            if not box[y, x]:
                continue
            for dy in (-dilation, 0, dilation):
                for dx in (-dilation, 0, dilation):
                    ny, nx = y + dy, x + dx
                    if (dy, dx) == (0, 0) or not (0 <= ny < height and 0 <= nx < width):
                        continue
                    if not (valid[y, x] and valid[ny, nx]):
                        continue
                    sim = math.exp(-np.linalg.norm(lab[:, y, x] - lab[:, ny, nx]) / theta)
                    if sim < tau:
                        dropped += 1
                        continue
                    pi, pj = probs[y, x], probs[ny, nx]
                    total += -math.log(pi * pj + (1 - pi) * (1 - pj))
                    pairs += 1
    return (total / pairs if pairs else 0.0), pairs, dropped


def _two_colour_lab(height=8, width=8, seed=0) -> np.ndarray:
    """LAB of an image whose left part is one colour and right part another, with noise."""
    rng = np.random.default_rng(seed)
    lab = np.zeros((3, height, width))
    lab[:, :, : width // 2] = np.array([60.0, 20.0, 30.0])[:, None, None]
    lab[:, :, width // 2:] = np.array([40.0, -10.0, 5.0])[:, None, None]
    return lab + rng.normal(0, 0.3, lab.shape)  # alike within a part: LAB distance << theta ln(1/tau) = 2.4


# ----------------------------------------------------------------------------- pieces


def test_rgb_to_lab_matches_opencv_and_the_cie_formula():
    rng = np.random.default_rng(0)
    rgb = rng.random((12, 12, 3)).astype(np.float32)
    rgb[0, :4] = [[0, 0, 0], [1, 1, 1], [0.01, 0.02, 0.03], [1, 0, 0]]  # black, white, the linear segment, red
    ours = rgb_to_lab(torch.from_numpy(rgb).permute(2, 0, 1)).permute(1, 2, 0).numpy()
    reference = np.array([[_lab_reference(c) for c in row] for row in rgb])
    np.testing.assert_allclose(ours, reference, atol=2e-3)
    # OpenCV's float path approximates the sRGB gamma with a spline: agree within 0.5 L*a*b* units.
    np.testing.assert_allclose(ours, cv2.cvtColor(rgb, cv2.COLOR_RGB2LAB), atol=0.5)
    assert ours[0, 1, 0] == pytest.approx(100.0, abs=1e-3)
    assert ours[0, 3] == pytest.approx([53.24, 80.09, 67.20], abs=0.02)  # sRGB red, the textbook value


def test_box_masks_are_the_pixels_whose_centre_is_in_the_box():
    boxes = torch.tensor([[3.0, 5.0, 29.0, 22.0], [0.0, 0.0, 64.0, 48.0], [10.2, 30.7, 17.9, 41.0]])
    ours = box_masks(boxes, (48, 64), (12, 16)).numpy()
    for box, mask in zip(boxes.numpy(), ours):
        np.testing.assert_array_equal(mask, _box_mask_reference(box, (48, 64), (12, 16)))
    # A box between two pixel centres still covers one pixel, so no positive is left without a box.
    tiny = box_masks(torch.tensor([[5.0, 5.0, 5.5, 5.5]]), (48, 64), (12, 16))
    assert tiny.sum() == 1 and tiny[0, 1, 1] == 1


def test_projection_loss_is_zero_for_the_box_and_matches_numpy_otherwise():
    boxes = box_masks(torch.tensor([[4.0, 8.0, 20.0, 28.0]]), (32, 32), (8, 8))
    exact = torch.where(boxes > 0, 30.0, -30.0)
    assert projection_loss(exact, boxes).item() == pytest.approx(0.0, abs=1e-5)
    # The projections cannot tell a box from what it inscribes: an ellipse-like cross scores 0 too.
    cross = exact.clone()
    cross[0, 2, 1] = cross[0, 2, 4] = cross[0, 6, 1] = cross[0, 6, 4] = -30.0
    assert projection_loss(cross, boxes).item() == pytest.approx(0.0, abs=1e-5)
    shifted = torch.roll(exact, 2, dims=2)
    assert projection_loss(shifted, boxes).item() > 0.2
    logits = torch.randn(3, 8, 8, generator=torch.Generator().manual_seed(0)) * 3
    many = boxes.expand(3, -1, -1)
    expected = [_projection_reference(lg, bx) for lg, bx in zip(logits.numpy(), many.numpy())]
    np.testing.assert_allclose(projection_loss(logits, many).numpy(), expected, rtol=1e-5)


def test_color_similarity_matches_the_definition():
    lab = _two_colour_lab()
    valid = np.ones((8, 8), bool)
    valid[:, 7] = False  # a padded column
    sim = color_similarity(torch.from_numpy(lab).float()[None], torch.from_numpy(valid)[None],
                           dilation=DILATION, theta=THETA)[0].numpy()
    offsets = [(dy, dx) for dy in (-2, 0, 2) for dx in (-2, 0, 2) if (dy, dx) != (0, 0)]
    for k, (dy, dx) in enumerate(offsets):
        for y in range(8):
            for x in range(8):
                ny, nx = y + dy, x + dx
                inside = 0 <= ny < 8 and 0 <= nx < 8 and valid[y, x] and valid[ny, nx]
                want = math.exp(-np.linalg.norm(lab[:, y, x] - lab[:, ny, nx]) / THETA) if inside else 0.0
                assert sim[k, y, x] == pytest.approx(want, abs=1e-5)


def test_pairwise_loss_matches_a_double_loop_with_tau_and_the_box():
    lab = _two_colour_lab()
    valid = np.ones((8, 8), bool)
    valid[:, 7] = False
    lab_t, valid_t = torch.from_numpy(lab).float()[None], torch.from_numpy(valid)[None]
    similarity = color_similarity(lab_t, valid_t, dilation=DILATION, theta=THETA)
    similarity = torch.cat([similarity, torch.ones_like(similarity)])  # image 1: every pair alike
    logits = torch.randn(4, 8, 8, generator=torch.Generator().manual_seed(1)) * 2
    boxes = torch.zeros(4, 8, 8)
    boxes[0, 1:6, 2:7] = 1  # straddles the colour edge (x = 4) and the padded column
    boxes[1, 0:3, 0:2] = 1  # one colour only, neighbours included
    boxes[3, 2:5, 3:6] = 1  # on image 1
    image_index = torch.tensor([0, 0, 0, 1])
    ours = pairwise_loss(logits, boxes, similarity, image_index, dilation=DILATION, tau=TAU).numpy()

    want0, pairs0, dropped0 = _pairwise_reference(logits[0].numpy(), boxes[0].numpy(), lab, valid)
    want1, _, dropped1 = _pairwise_reference(logits[1].numpy(), boxes[1].numpy(), lab, valid)
    assert pairs0 > 0 and dropped0 > 0 and dropped1 == 0  # the example exercises the threshold
    want3, _, _ = _pairwise_reference(logits[3].numpy(), boxes[3].numpy(), np.zeros((3, 8, 8)), np.ones((8, 8)))
    np.testing.assert_allclose(ours, [want0, want1, 0.0, want3], rtol=1e-5, atol=1e-6)
    # Without the threshold (tau tiny; padding still out) the dropped pairs count, which changes the value.
    loose = pairwise_loss(logits[:1], boxes[:1], similarity[:1], dilation=DILATION, tau=1e-20).item()
    want_loose, pairs_loose, _ = _pairwise_reference(logits[0].numpy(), boxes[0].numpy(), lab, valid, tau=1e-20)
    assert pairs_loose == pairs0 + dropped0
    assert loose == pytest.approx(want_loose, rel=1e-5) and abs(loose - want0) > 1e-2


def test_pairwise_loss_is_small_for_a_mask_that_follows_the_colours():
    lab = torch.from_numpy(_two_colour_lab()).float()[None]
    similarity = color_similarity(lab, torch.ones(1, 8, 8, dtype=torch.bool), dilation=DILATION, theta=THETA)
    boxes = torch.ones(2, 8, 8)
    follows = torch.full((8, 8), -8.0)
    follows[:, :4] = 8.0
    across = torch.full((8, 8), -8.0)
    across[:4] = 8.0
    loss = pairwise_loss(torch.stack([follows, across]), boxes, similarity, dilation=DILATION, tau=TAU)
    assert loss[0] < 1e-2 < 1.0 < loss[1]


# ----------------------------------------------------------------------------- solov2_losses


def _hand_batch(derived):
    """One 64 x 64 image, mask features 16 x 16, one 4 x 4 grid; instance 0 has cells 5 and 6,
    instance 1 cell 10. ``derived``: mask_derived of the two instances."""
    gen = torch.Generator().manual_seed(3)
    mask_feats = torch.randn(1, 4, 16, 16, generator=gen)
    kernels = [torch.randn(1, 4, 4, 4, generator=gen)]
    cate_logits = [torch.randn(1, 1, 4, 4, generator=gen)]
    ys, xs = torch.meshgrid(torch.arange(64.0), torch.arange(64.0), indexing="ij")
    ellipse = ((xs + 0.5 - 24) / 16) ** 2 + ((ys + 0.5 - 20) / 12) ** 2 <= 1  # inscribed in box 0
    square = (ys >= 36) & (ys < 60) & (xs >= 30) & (xs < 50)  # a real mask smaller than box 1
    target = {"boxes": torch.tensor([[8.0, 8.0, 40.0, 32.0], [28.0, 34.0, 56.0, 62.0]]),
              "labels": torch.tensor([1, 1]), "masks": torch.stack([ellipse, square]).to(torch.uint8),
              "mask_derived": torch.tensor(derived)}
    index = torch.full((1, 16), -1)
    index[0, 5] = index[0, 6] = 0
    index[0, 10] = 1
    labels = torch.where(index >= 0, 0, 1)
    lab = torch.from_numpy(_two_colour_lab(16, 16, seed=4)).float()[None]
    similarity = color_similarity(lab, torch.ones(1, 16, 16, dtype=torch.bool), dilation=DILATION, theta=THETA)
    return cate_logits, kernels, mask_feats, [LevelTargets(labels, index)], [target], lab[0].numpy(), similarity


def test_mixed_batch_uses_dice_for_real_masks_and_boxinst_for_derived_ones():
    cate, kernels, feats, level_targets, targets, lab, similarity = _hand_batch([True, False])
    common = dict(num_classes=1, color_similarity=similarity)
    boxinst = solov2_losses(cate, kernels, feats, level_targets, targets, (64, 64), mask_loss="boxinst",
                            pairwise_factor=0.5, **common)
    dice = solov2_losses(cate, kernels, feats, level_targets, targets, (64, 64), mask_loss="dice", **common)
    assert list(boxinst) == ["loss_ins", "loss_box_proj", "loss_box_pair", "loss_cate"]
    assert list(dice) == ["loss_ins", "loss_cate"]

    cells = torch.tensor([5, 6, 10])
    flat = kernels[0].flatten(2)[0].T
    logits = dynamic_masks(flat[cells], feats[0]).numpy()  # no prior: kernels as long as the features
    truth = mask_targets(targets[0]["masks"], (64, 64), (16, 16)).numpy()
    box0 = _box_mask_reference(targets[0]["boxes"][0].numpy(), (64, 64), (16, 16))
    probs = 1 / (1 + np.exp(-logits.astype(np.float64)))
    dice_of = [1 - 2 * (p * t).sum() / ((p * p).sum() + 1e-3 + (t * t).sum() + 1e-3)
               for p, t in zip(probs, truth[[0, 0, 1]])]
    ones = np.ones((16, 16))
    proj = [_projection_reference(logits[i], box0) for i in (0, 1)]
    pair = [_pairwise_reference(logits[i], box0, lab, ones)[0] for i in (0, 1)]
    assert boxinst["loss_ins"].item() == pytest.approx(3.0 * dice_of[2] / 3, rel=1e-5)
    assert boxinst["loss_box_proj"].item() == pytest.approx(3.0 * sum(proj) / 3, rel=1e-5)
    assert boxinst["loss_box_pair"].item() == pytest.approx(3.0 * sum(pair) / 3 * 0.5, rel=1e-5)
    assert dice["loss_ins"].item() == pytest.approx(3.0 * np.mean(dice_of), rel=1e-5)
    assert boxinst["loss_cate"].item() == dice["loss_cate"].item()
    mask_total = sum(boxinst[k].item() for k in ("loss_ins", "loss_box_proj", "loss_box_pair"))
    assert abs(mask_total - dice["loss_ins"].item()) > 0.05  # the two losses really differ here

    # Swapping which instance is derived swaps the losses per instance.
    swapped = solov2_losses(*_hand_batch([False, True])[:5], (64, 64), mask_loss="boxinst",
                            pairwise_factor=0.5, **common)
    box1 = _box_mask_reference(targets[0]["boxes"][1].numpy(), (64, 64), (16, 16))
    assert swapped["loss_ins"].item() == pytest.approx(3.0 * (dice_of[0] + dice_of[1]) / 3, rel=1e-5)
    assert swapped["loss_box_proj"].item() == pytest.approx(3.0 * _projection_reference(logits[2], box1) / 3,
                                                            rel=1e-5)


def test_boxinst_without_derived_masks_is_the_dice_loss():
    cate, kernels, feats, level_targets, targets, _, _ = _hand_batch([False, False])
    dice = solov2_losses(cate, kernels, feats, level_targets, targets, (64, 64), num_classes=1)
    boxinst = solov2_losses(cate, kernels, feats, level_targets, targets, (64, 64), num_classes=1,
                            mask_loss="boxinst")  # no similarity needed without derived masks
    assert boxinst["loss_ins"].item() == pytest.approx(dice["loss_ins"].item(), rel=1e-6)
    assert boxinst["loss_box_proj"].item() == 0.0 and boxinst["loss_box_pair"].item() == 0.0
    with pytest.raises(ModelError, match="colour similarity"):
        solov2_losses(*_hand_batch([True, False])[:5], (64, 64), num_classes=1, mask_loss="boxinst")


# ----------------------------------------------------------------------------- the model


def _disc_scene(discs, size=128, seed=0):
    """A dark noisy image with bright discs (cy, cx, r) -> a box-only Sample with ellipse masks."""
    rng = np.random.default_rng(seed)
    image = (rng.random((size, size, 3)) * 25 + 50).astype(np.uint8)
    ys, xs = np.mgrid[:size, :size]
    boxes = []
    for cy, cx, r in discs:
        image[(ys - cy) ** 2 + (xs - cx) ** 2 <= r * r] = (230, 40, 30)
        boxes.append([cx - r, cy - r, cx + r + 1, cy + r + 1])
    instances = derive_masks(Instances(np.array(boxes, np.float32), np.zeros(len(discs), np.int64)), size, size)
    return Sample(image=image, instances=instances, image_id=seed)


def _reference_dice_focal(model, images, targets):
    """The SOLOv2 loss written cell by cell: Dice x 3 (mean over positives) + focal / (positives + 1)."""
    image_list, targets = model.transform(images, targets)
    input_size = tuple(image_list.tensors.shape[-2:])
    cate, kernels, feats = model.network(image_list.tensors)
    level_targets = build_targets(targets, num_grids=model.network.head.num_grids, scale_ranges=model.scale_ranges,
                                  input_size=input_size, pos_scale=model.pos_scale, num_classes=model.num_classes)
    dice, num_pos = [], 0
    feat_size = tuple(feats.shape[-2:])
    for lvl_kernels, lvl, stride in zip(kernels, level_targets, model.strides):
        grid = lvl_kernels.shape[-1]
        unit = stride * feat_size[0] / input_size[0]
        for img in range(len(images)):
            truth = mask_targets(targets[img]["masks"], input_size, tuple(feats.shape[-2:]))
            for cell in range(grid * grid):
                inst = int(lvl.instance_index[img, cell])
                if inst < 0:
                    continue
                kernel = lvl_kernels[img, :, cell // grid, cell % grid]
                cx = (cell % grid + 0.5) / grid * feat_size[1] / unit - feat_size[1] / unit / 2
                cy = (cell // grid + 0.5) / grid * feat_size[0] / unit - feat_size[0] / unit / 2
                centre = torch.tensor([[cx, cy, feat_size[1] / unit, feat_size[0] / unit]])
                p = dynamic_masks(kernel[None], feats[img], centre)[0].sigmoid()
                t = truth[inst]
                dice.append(1 - 2 * (p * t).sum() / ((p * p).sum() + (t * t).sum() + 2e-3))
                num_pos += 1
    focal = 0.0
    for lvl_cate, lvl in zip(cate, level_targets):
        p = lvl_cate.permute(0, 2, 3, 1).reshape(-1, model.num_classes).sigmoid()
        t = torch.nn.functional.one_hot(lvl.labels.reshape(-1), model.num_classes + 1)[:, :-1].float()
        p_t = p * t + (1 - p) * (1 - t)
        alpha_t = 0.25 * t + 0.75 * (1 - t)
        focal = focal + (-alpha_t * (1 - p_t) ** 2 * torch.log(p_t)).sum()
    return {"loss_ins": 3.0 * torch.stack(dice).mean(), "loss_cate": focal / (num_pos + 1)}


@pytest.mark.parametrize("position_prior", [False, True])
def test_dice_mask_loss_is_the_previous_solov2_loss(position_prior):
    samples = [_disc_scene([(45, 50, 20), (95, 90, 14)], seed=1), _disc_scene([(70, 64, 26)], seed=2)]
    images, targets = zip(*(sample_to_tensors(s) for s in samples))
    models = []
    for options in ({}, {"mask_loss": "dice"}):
        torch.manual_seed(0)
        models.append(build_model("solov2_tiny", position_prior=position_prior, **options).train())
    default, dice = (m(list(images), list(targets)) for m in models)
    assert list(default) == list(dice) == ["loss_ins", "loss_cate"]
    assert all(torch.equal(default[k], dice[k]) for k in default)
    assert set(models[0].state_dict()) == set(models[1].state_dict())
    assert not any("boxinst" in k for k in models[0].state_dict())  # Dice checkpoints stay loadable
    with torch.no_grad():
        reference = _reference_dice_focal(models[0], list(images), list(targets))
    for key in reference:
        assert default[key].item() == pytest.approx(reference[key].item(), rel=1e-5), key


def test_sample_to_tensors_carries_mask_derived_through_the_transform():
    instances = Instances(np.array([[2, 2, 30, 30], [40, 40, 40.5, 60], [50, 10, 90, 40]], np.float32),
                          np.zeros(3, np.int64), attributes=[{}, {}, {}])
    instances = derive_masks(instances, 100, 120)
    instances.attributes[0] = {}  # instance 0: a "real" mask; instance 1: degenerate, dropped
    image, target = sample_to_tensors(Sample(np.zeros((100, 120, 3), np.uint8), instances))
    assert target["mask_derived"].dtype == torch.bool
    assert target["mask_derived"].tolist() == [False, True] and len(target["boxes"]) == 2
    model = build_model("solov2_tiny").train()
    _, resized = model.transform([image], [target])
    assert torch.equal(resized[0]["mask_derived"], target["mask_derived"])  # passed through untouched
    assert not torch.equal(resized[0]["boxes"], target["boxes"])  # while boxes were resized
    box_only = Sample(np.zeros((10, 10, 3), np.uint8), Instances(np.array([[1, 1, 8, 8]], np.float32), [0]))
    assert sample_to_tensors(box_only)[1]["mask_derived"].tolist() == [False]


def test_boxinst_model_counts_iterations_warms_up_and_passes_gradients():
    samples = [_disc_scene([(45, 50, 20), (95, 90, 14)], seed=1), _disc_scene([(70, 64, 26)], seed=2)]
    images, targets = zip(*(sample_to_tensors(s) for s in samples))
    targets[0]["mask_derived"][1] = False  # a mixed batch
    torch.manual_seed(0)
    model = build_model("solov2_tiny", mask_loss="boxinst", boxinst_warmup_iters=4).train()
    first = model(list(images), list(targets))
    assert list(first) == ["loss_ins", "loss_box_proj", "loss_box_pair", "loss_cate"]
    assert all(v.item() > 0 for v in first.values())
    second = model(list(images), list(targets))  # same weights: only the warm-up factor changed
    assert int(model.boxinst_iter) == 2
    assert second["loss_box_pair"].item() == pytest.approx(2 * first["loss_box_pair"].item(), rel=1e-5)
    assert second["loss_box_proj"].item() == pytest.approx(first["loss_box_proj"].item(), rel=1e-6)
    model.boxinst_iter.fill_(99)
    ramped = model(list(images), list(targets))
    assert ramped["loss_box_pair"].item() == pytest.approx(4 * first["loss_box_pair"].item(), rel=1e-5)

    for key in ("loss_box_proj", "loss_box_pair"):
        model.zero_grad()
        model(list(images), list(targets))[key].backward()
        for part in (model.network.head.kernel_out, model.network.mask_branch):
            grads = [p.grad for p in part.parameters() if p.grad is not None]
            assert grads and sum(float(g.abs().sum()) for g in grads) > 0, (key, type(part).__name__)

    state = model.state_dict()
    assert int(state["boxinst_iter"]) == 102
    restored = build_model("solov2_tiny", mask_loss="boxinst", boxinst_warmup_iters=4)
    restored.load_state_dict(state)
    assert int(restored.boxinst_iter) == 102  # a resumed run continues the ramp
    model.eval()
    with torch.no_grad():
        model(list(images))
    assert int(model.boxinst_iter) == 102  # inference does not count


def test_overfit_boxinst_on_box_only_discs_learns_round_masks_from_boxes():
    torch.manual_seed(0)
    samples = [_disc_scene([(45, 50, 20)], seed=1), _disc_scene([(80, 75, 26)], seed=2)]
    images, targets = zip(*(sample_to_tensors(s) for s in samples))
    assert all(t["mask_derived"].all() for t in targets)
    model = build_model("solov2_tiny", mask_loss="boxinst", boxinst_warmup_iters=10).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=5e-3)
    history = []
    for _ in range(120):  # 60 steps were enough on an Intel CPU, not on an AMD EPYC (other rounding)
        losses = model(list(images), list(targets))
        total = sum(losses.values())
        assert torch.isfinite(total)
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        history.append({k: v.item() for k, v in losses.items()})
    assert all(h["loss_ins"] == 0.0 for h in history)  # no real masks: no Dice at all
    assert history[-1]["loss_box_proj"] < 0.2 * history[0]["loss_box_proj"], history[::10]

    # Only boxes supervised the masks, yet the best mask fits the disc better than its box does
    # (IoU(disc, box) = pi r^2 / (2r + 1)^2 < 0.79): the colour term shaped it.
    model.eval()
    with torch.no_grad():
        outputs = model(list(images))
    for out, sample in zip(outputs, samples):
        disc = torch.from_numpy(sample.image[..., 0] > 200)
        box = torch.zeros_like(disc)
        x1, y1, x2, y2 = sample.instances.boxes[0].astype(int)
        box[y1:y2, x1:x2] = True
        assert len(out["masks"]) > 0
        pred = out["masks"][:, 0] > 0.5
        iou = ((pred & disc).flatten(1).sum(1) / (pred | disc).flatten(1).sum(1).clamp(min=1)).max()
        box_iou = (box & disc).sum() / (box | disc).sum()
        assert iou > box_iou + 0.03, (float(iou), float(box_iou))


def box_only_discs(num_images: int = 4, seed: int = 0):
    """Factory for the engine: box-only disc scenes whose masks are derived ellipses."""
    rng = np.random.default_rng(seed)
    return [_disc_scene([(int(rng.integers(30, 98)), int(rng.integers(30, 98)), int(rng.integers(12, 22)))],
                        seed=seed + i) for i in range(num_images)]


def test_boxinst_from_a_config_resumes_exactly(tmp_path):
    from pomona.engine.config import load_config
    from pomona.engine.train import train

    def config(out, *extra):
        return load_config(None, [
            "model.name=solov2_tiny", "model.kwargs={mask_loss: boxinst, boxinst_warmup_iters: 3}",
            "imports=[test_box_loss]", f"output_dir={out}", "data.train.source=factory",
            "data.train.factory=test_box_loss:box_only_discs", "data.train.kwargs={num_images: 4}",
            "solver.batch_size=2", "solver.epochs=2", "solver.base_lr=0.01", "train.progress=false",
            "train.log_every=1", "train.evaluate=false", *extra,
        ])

    train(config(tmp_path / "full"))
    train(config(tmp_path / "cut", "train.stop_after_iters=1"))
    train(config(tmp_path / "cut"), resume=True)
    full = torch.load(tmp_path / "full" / "checkpoint_last.pt", weights_only=True)
    cut = torch.load(tmp_path / "cut" / "checkpoint_last.pt", weights_only=True)
    assert full["model_kwargs"]["mask_loss"] == "boxinst"
    assert int(full["model"]["boxinst_iter"]) == 4
    for key in full["model"]:
        assert torch.equal(full["model"][key], cut["model"][key]), key
    logs = [json.loads(line) for line in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
    first = logs[0]
    assert {"loss_ins", "loss_box_proj", "loss_box_pair", "loss_cate"} <= set(first)
    assert first["loss"] == pytest.approx(sum(first[k] for k in ("loss_ins", "loss_box_proj", "loss_box_pair",
                                                                  "loss_cate")), rel=1e-5)


@pytest.mark.parametrize("options, match", [
    ({"mask_loss": "boxes"}, "mask_loss must be one of dice, boxinst"),
    ({"mask_loss": "boxinst", "boxinst_tau": 0.0}, "boxinst_tau"),
    ({"mask_loss": "boxinst", "boxinst_dilation": 0}, "boxinst_dilation"),
    ({"mask_loss": "boxinst", "boxinst_warmup_iters": 2.5}, "boxinst_warmup_iters"),
    ({"mask_loss": "boxinst", "boxinst_pairwise_weight": "1"}, "boxinst_pairwise_weight must be a number"),
])
def test_bad_boxinst_options_are_reported(options, match):
    with pytest.raises(ModelError, match=match):
        build_model("solov2_tiny", **options)


def test_mask_derived_of_the_wrong_length_is_reported():
    image, target = sample_to_tensors(_disc_scene([(45, 50, 20)], seed=1))
    target["mask_derived"] = torch.tensor([True, False])
    with pytest.raises(ModelError, match="one entry per box"):
        build_model("solov2_tiny", mask_loss="boxinst").train()([image], [target])


def test_derived_dice_weight_adds_that_fraction_of_the_ellipse_dice():
    cate, kernels, feats, level_targets, targets, lab, similarity = _hand_batch([True, False])
    common = dict(num_classes=1, color_similarity=similarity, mask_loss="boxinst")
    plain = solov2_losses(cate, kernels, feats, level_targets, targets, (64, 64), **common)
    hybrid = solov2_losses(cate, kernels, feats, level_targets, targets, (64, 64), boxinst_derived_dice_weight=0.5,
                           **common)
    dice = solov2_losses(cate, kernels, feats, level_targets, targets, (64, 64), num_classes=1)
    # 3 positives: cells 5 and 6 of derived instance 0, cell 10 of real instance 1 (see _hand_batch)
    logits = dynamic_masks(kernels[0].flatten(2)[0].T[torch.tensor([5, 6, 10])], feats[0])
    truth = mask_targets(targets[0]["masks"], (64, 64), (16, 16))
    from pomona.models.solov2.losses import dice_loss

    per = dice_loss(logits, truth[[0, 0, 1]])
    assert hybrid["loss_ins"].item() == pytest.approx(plain["loss_ins"].item() + 3.0 * 0.5 * per[:2].sum().item() / 3,
                                                      rel=1e-5)
    assert dice["loss_ins"].item() == pytest.approx(3.0 * per.mean().item(), rel=1e-5)
    for key in ("loss_box_proj", "loss_box_pair", "loss_cate"):
        assert hybrid[key].item() == plain[key].item()
