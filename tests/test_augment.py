"""Augmentation: each operation against an independent computation, draw counts, mosaic, copy-paste, config."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from pomona.camera import Intrinsics
from pomona.data.sample import Instances, Sample
from pomona.data.transforms import (
    MOSAIC_FILL,
    MosaicCopyPaste,
    TrainAugmentation,
    add_gaussian_noise,
    adjust_gamma,
    copy_paste,
    crop,
    gaussian_blur,
    hflip,
    jpeg_compress,
    mosaic,
    rescale,
    rotate_fruit_hue,
    to_grayscale,
)
from pomona.engine.config import load_config
from pomona.errors import AnnotationError, ConfigError
from pomona.ops.masks import masks_to_boxes

# Every option on: the draw-count and determinism tests exercise all code paths.
ALL_ON = TrainAugmentation(
    hflip_prob=0.5, scale_range=(0.8, 1.2), brightness=0.2, contrast=0.2, saturation=0.2, hue=0.05,
    crop_prob=0.5, crop_scale=(0.5, 1.0), fruit_hue_prob=0.5, gamma=(0.6, 1.6), grayscale_prob=0.3,
    blur_prob=0.5, noise_std=6.0, jpeg_prob=0.5,
)
PER_CALL_DRAWS = 2 + 4 + TrainAugmentation.EXTRA_DRAWS


def _disk(h, w, centre, radius):
    mask = np.zeros((h, w), np.uint8)
    cv2.circle(mask, centre, radius, 1, -1)
    return mask.astype(bool)


def _sample(seed: int, height: int = 40, width: int = 60, count: int = 3, image_id: int = 0,
            with_depth: bool = True, with_masks: bool = True) -> Sample:
    """Random image and depth with ``count`` disjoint disks (visible masks), each tagged with its area."""
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    masks = np.zeros((count, height, width), bool)
    taken = np.zeros((height, width), bool)
    for k in range(count):
        centre = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        masks[k] = _disk(height, width, centre, int(rng.integers(3, 12))) & ~taken
        taken |= masks[k]
    keep = masks.any(axis=(1, 2))
    masks = masks[keep]
    attributes = [{"uid": (seed, k), "area": int(m.sum())} for k, m in enumerate(masks)]
    depth = rng.uniform(0.3, 3.0, (height, width)).astype(np.float32) if with_depth else None
    intrinsics = Intrinsics(width, height, 50.0, 50.0, (width - 1) / 2, (height - 1) / 2)
    instances = Instances(masks_to_boxes(masks), np.arange(len(masks)) % 2, masks if with_masks else None, attributes)
    return Sample(image, instances, depth, intrinsics, image_id=image_id, file_name=f"{image_id}.png")


def _draws_consumed(augment, sample, seed=7):
    """The generator state after ``augment`` equals a fresh generator advanced by how many doubles?"""
    rng = np.random.default_rng(seed)
    augment(sample, rng)
    for n in range(200):
        ref = np.random.default_rng(seed)
        ref.random(n)
        if ref.bit_generator.state == rng.bit_generator.state:
            return n
    raise AssertionError("the augmentation consumed more than 200 values or drew something other than doubles")


# ----------------------------------------------------------------------------- defaults keep old behaviour
def _old_augmentation(sample, rng, hflip_prob, scale_range, brightness, contrast, saturation, hue):
    """The augmentation before the robustness options, verbatim."""
    flip, scale_u = rng.random(2)
    low, high = scale_range
    scale = low + (high - low) * scale_u
    if flip < hflip_prob:
        sample = hflip(sample)
    if abs(scale - 1.0) > 1e-6:
        sample = rescale(sample, float(scale))
    factors = rng.uniform(-1.0, 1.0, size=4) * np.array([brightness, contrast, saturation, hue])
    if not factors.any():
        return sample
    out = sample.image.astype(np.float32)
    if brightness:
        out *= 1.0 + factors[0]
    if contrast:
        gray_mean = cv2.cvtColor(np.clip(out, 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY).mean()
        out = (1.0 + factors[1]) * out - factors[1] * gray_mean
    if saturation:
        gray = cv2.cvtColor(np.clip(out, 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY).astype(np.float32)
        out = (1.0 + factors[2]) * out - factors[2] * gray[..., None]
    out = np.clip(out, 0, 255).astype(np.uint8)
    if hue:
        hsv = cv2.cvtColor(out, cv2.COLOR_RGB2HSV)
        hsv[..., 0] = ((hsv[..., 0].astype(np.int32) + int(round(factors[3] * 180))) % 180).astype(np.uint8)
        out = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    return dataclasses.replace(sample, image=out)


def test_new_options_off_augment_exactly_as_before():
    params = (0.5, (0.7, 1.3), 0.2, 0.2, 0.2, 0.05)
    aug = TrainAugmentation(*params)
    sample = _sample(0)
    for seed in range(10):
        new = aug(sample, np.random.default_rng([seed, 1, 2]))
        old = _old_augmentation(sample, np.random.default_rng([seed, 1, 2]), *params)
        np.testing.assert_array_equal(new.image, old.image)
        np.testing.assert_array_equal(new.instances.masks, old.instances.masks)
        np.testing.assert_array_equal(new.instances.boxes, old.instances.boxes)
    # The config defaults build exactly this per-sample augmentation, with nothing wrapped around it.
    defaults = load_config(None)["augment"]
    assert TrainAugmentation.for_dataset(defaults, [sample]) == TrainAugmentation()
    assert TrainAugmentation.from_config({"hflip_prob": 0.5, "scale_range": [1, 1], "brightness": 0, "contrast": 0,
                                          "saturation": 0, "hue": 0}) == TrainAugmentation()


def test_every_call_draws_the_same_number_of_values_whatever_the_image():
    samples = [_sample(1), _sample(2, 30, 20, count=0), _sample(3, 64, 48, count=5, with_masks=False),
               _sample(4, with_depth=False)]
    assert {_draws_consumed(ALL_ON, s, seed) for s in samples for seed in range(6)} == {PER_CALL_DRAWS}
    assert _draws_consumed(TrainAugmentation(), samples[0]) == PER_CALL_DRAWS
    dataset = [_sample(10 + i, image_id=i) for i in range(5)] + [_sample(20, 30, 50, count=0, image_id=5)]
    wrapped = MosaicCopyPaste(dataset, ALL_ON, mosaic_prob=0.5, copy_paste_prob=0.5)
    counts = {_draws_consumed(wrapped, s, seed) for s in dataset for seed in range(6)}
    assert counts == {MosaicCopyPaste.DRAWS + PER_CALL_DRAWS}


def test_all_options_are_a_function_of_the_generator():
    sample = _sample(5)
    outs = [ALL_ON(sample, np.random.default_rng([3, 0, k])) for k in range(12)]
    again = [ALL_ON(sample, np.random.default_rng([3, 0, k])) for k in range(12)]
    for a, b in zip(outs, again):
        np.testing.assert_array_equal(a.image, b.image)
        np.testing.assert_array_equal(a.instances.masks, b.instances.masks)
        np.testing.assert_array_equal(a.depth, b.depth)
    assert len({o.image.tobytes() for o in outs}) == 12
    for out in outs:
        assert out.instances.masks.shape == (len(out.instances),) + out.image.shape[:2]
        np.testing.assert_array_equal(out.instances.boxes, masks_to_boxes(out.instances.masks))


# ----------------------------------------------------------------------------- photometric
def test_gamma_follows_the_formula():
    image = np.arange(256, dtype=np.uint8).reshape(16, 16, 1).repeat(3, axis=2)
    for gamma in (0.4, 1.0, 2.2):
        expected = np.floor(255.0 * (image.astype(np.float64) / 255.0) ** gamma + 0.5)
        np.testing.assert_array_equal(adjust_gamma(image, gamma), expected.astype(np.uint8))
    sample = Sample(image.copy(), Instances.empty(16, 16, with_masks=True))
    out = TrainAugmentation(hflip_prob=0.0, gamma=(2.2, 2.2))(sample, np.random.default_rng(0))
    np.testing.assert_array_equal(out.image, adjust_gamma(image, 2.2))
    assert out.image[8, 0, 0] < image[8, 0, 0]  # gamma > 1 darkens mid-tones
    with pytest.raises(ConfigError, match="gamma"):
        adjust_gamma(image, 0.0)


def test_blur_is_opencvs_gaussian_and_spreads_an_edge_by_sigma():
    from math import erf, sqrt

    image = np.random.default_rng(0).integers(0, 256, (30, 40, 3), dtype=np.uint8)
    np.testing.assert_array_equal(gaussian_blur(image, 1.3), cv2.GaussianBlur(image, (0, 0), 1.3))
    sample = Sample(image, Instances.empty(30, 40, with_masks=True))
    out = TrainAugmentation(hflip_prob=0.0, blur_prob=1.0, blur_sigma=(1.3, 1.3))(sample, np.random.default_rng(1))
    np.testing.assert_array_equal(out.image, cv2.GaussianBlur(image, (0, 0), 1.3))
    # A step edge at x = 19.5 becomes the Gaussian CDF of width sigma.
    sigma = 2.0
    edge = np.zeros((5, 40, 3), np.uint8)
    edge[:, 20:] = 255
    profile = gaussian_blur(edge, sigma)[2, :, 0].astype(np.float64)
    expected = np.array([255 * 0.5 * (1 + erf((x - 19.5) / (sigma * sqrt(2)))) for x in range(40)])
    assert np.abs(profile - expected)[8:32].max() < 3.0
    assert gaussian_blur(image, 0.0) is image


def test_noise_has_zero_mean_and_the_drawn_std():
    flat = np.full((256, 256, 3), 128, np.uint8)
    out = add_gaussian_noise(flat, 10.0, np.random.default_rng(0))
    residual = out.astype(np.float64) - 128
    assert abs(residual.mean()) < 0.1 and residual.std() == pytest.approx(10.0, rel=0.02)
    # Channels and pixels independent: no correlation between neighbouring values.
    assert abs(np.corrcoef(residual[..., 0].ravel(), residual[..., 1].ravel())[0, 1]) < 0.02
    sample = Sample(flat, Instances.empty(256, 256, with_masks=True))
    aug = TrainAugmentation(hflip_prob=0.0, noise_std=12.0)
    stds = [(aug(sample, np.random.default_rng(k)).image.astype(np.float64) - 128).std() for k in range(16)]
    assert max(stds) <= 12.0 * 1.02 and min(stds) < 6.0 < max(stds)  # per image std drawn in [0, 12]


def test_jpeg_is_a_real_encode_decode_of_the_rgb_image():
    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), (0, 0), 2.0)
    image[:, :32] = (200, 30, 20)  # saturated red: a swapped channel order would come back wrong
    ok, buffer = cv2.imencode(".jpg", image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 30])
    expected = cv2.imdecode(buffer, cv2.IMREAD_COLOR)[..., ::-1]
    np.testing.assert_array_equal(jpeg_compress(image, 30), expected)
    error = {q: np.abs(jpeg_compress(image, q).astype(int) - image).mean() for q in (10, 95)}
    assert 0 < error[95] < error[10]
    sample = Sample(image, Instances.empty(48, 64, with_masks=True))
    out = TrainAugmentation(hflip_prob=0.0, jpeg_prob=1.0, jpeg_quality=(30, 30))(sample, np.random.default_rng(0))
    np.testing.assert_array_equal(out.image, expected)


def test_grayscale_puts_the_luma_in_every_channel():
    image = np.random.default_rng(0).integers(0, 256, (20, 30, 3), dtype=np.uint8)
    gray = to_grayscale(image)
    luma = np.floor(image.astype(np.float64) @ np.array([0.299, 0.587, 0.114]) + 0.5)
    assert np.abs(gray[..., 0].astype(int) - luma).max() <= 1
    assert (gray[..., 0] == gray[..., 1]).all() and (gray[..., 1] == gray[..., 2]).all()
    sample = Sample(image, Instances.empty(20, 30, with_masks=True))
    out = TrainAugmentation(hflip_prob=0.0, grayscale_prob=1.0)(sample, np.random.default_rng(0))
    np.testing.assert_array_equal(out.image, gray)


def test_fruit_hue_turns_red_fruit_green_and_leaves_the_rest_alone():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (40, 60, 3), dtype=np.uint8)
    masks = np.stack([_disk(40, 60, (15, 20), 8), _disk(40, 60, (45, 18), 6)])
    red = masks.any(axis=0)
    image[red] = (255, 0, 0)
    green = rotate_fruit_hue(image, masks, 1 / 3)
    yellow = rotate_fruit_hue(image, masks, 1 / 6)
    assert (green[red] == (0, 255, 0)).all() and (yellow[red] == (255, 255, 0)).all()
    np.testing.assert_array_equal(green[~red], image[~red])
    np.testing.assert_array_equal(yellow[~red], image[~red])
    # A textured fruit keeps its brightness pattern (V of HSV) while its hue turns.
    textured = image.copy()
    textured[red] = np.stack([rng.integers(60, 256, red.sum()), np.zeros(red.sum()), np.zeros(red.sum())], 1)
    turned = rotate_fruit_hue(textured, masks, 1 / 3)
    np.testing.assert_array_equal(turned[red].max(axis=1), textured[red].max(axis=1))
    assert (turned[red][:, 1] > turned[red][:, 0]).all()
    np.testing.assert_array_equal(turned[~red], textured[~red])
    assert rotate_fruit_hue(image, None, 0.3) is image and rotate_fruit_hue(image, masks[:0], 0.3) is image
    sample = Sample(image, Instances(masks_to_boxes(masks), np.zeros(2), masks))
    out = TrainAugmentation(hflip_prob=0.0, fruit_hue_prob=1.0, fruit_hue_range=(1 / 3, 1 / 3))(
        sample, np.random.default_rng(0))
    np.testing.assert_array_equal(out.image, green)


# ----------------------------------------------------------------------------- crop
def test_crop_clips_masks_boxes_and_moves_the_principal_point():
    sample = _sample(0)
    masks = np.zeros((3, 40, 60), bool)
    masks[0, 2:10, 2:12] = True  # outside the window: dropped
    masks[1, 10:30, 5:20] = True  # cut by the window's left edge
    masks[2, 12:18, 30:36] = True  # inside
    sample = dataclasses.replace(sample, instances=Instances(masks_to_boxes(masks), [0, 1, 0], masks,
                                                             [{"k": 0}, {"k": 1}, {"k": 2}]))
    out = crop(sample, 10, 11, 30, 20)
    np.testing.assert_array_equal(out.image, sample.image[11:31, 10:40])
    np.testing.assert_array_equal(out.depth, sample.depth[11:31, 10:40])
    assert [a["k"] for a in out.instances.attributes] == [1, 2] and out.instances.labels.tolist() == [1, 0]
    np.testing.assert_array_equal(out.instances.masks, masks[1:, 11:31, 10:40])
    assert out.instances.boxes.tolist() == [[0, 0, 10, 19], [20, 1, 26, 7]]
    # Every pixel of the crop deprojects to the same ray as before.
    u, v = np.meshgrid(np.arange(30), np.arange(20))
    np.testing.assert_allclose(out.intrinsics.deproject(u, v, 1.0), sample.intrinsics.deproject(u + 10, v + 11, 1.0))
    assert out.intrinsics.size == (30, 20)
    boxes_only = dataclasses.replace(sample, instances=Instances(masks_to_boxes(masks), [0, 1, 0]))
    assert crop(boxes_only, 10, 11, 30, 20).instances.boxes.tolist() == [[0, 0, 10, 19], [20, 1, 26, 7]]
    with pytest.raises(ConfigError, match="outside"):
        crop(sample, 70, 0, 10, 10)


def test_random_crop_is_a_window_of_the_requested_size():
    sample = _sample(3)
    aug = TrainAugmentation(hflip_prob=0.0, crop_prob=1.0, crop_scale=(0.5, 0.5))
    origins = set()
    for k in range(10):
        out = aug(sample, np.random.default_rng(k))
        assert out.image.shape == (20, 30, 3)
        found = [(x, y) for y in range(21) for x in range(31)
                 if np.array_equal(sample.image[y:y + 20, x:x + 30], out.image)]
        assert len(found) == 1
        x, y = found[0]
        kept = sample.instances.masks[:, y:y + 20, x:x + 30]
        np.testing.assert_array_equal(out.instances.masks, kept[kept.any(axis=(1, 2))])
        origins.add(found[0])
    assert len({x for x, _ in origins}) > 3 and len({y for _, y in origins}) > 3  # uniform position


# ----------------------------------------------------------------------------- mosaic
def _expected_mosaic(samples, centre, size, min_visible):
    """Pixel-wise placement: canvas pixel (x, y) of quadrant k shows sample k at (x - ox, y - oy)."""
    width, height = size
    cu, cv = centre
    ys, xs = np.mgrid[0:height, 0:width]
    quadrants = [(xs < cu) & (ys < cv), (xs >= cu) & (ys < cv), (xs < cu) & (ys >= cv), (xs >= cu) & (ys >= cv)]
    offsets = [(cu - samples[0].width, cv - samples[0].height), (cu, cv - samples[1].height),
               (cu - samples[2].width, cv), (cu, cv)]
    image = np.full((height, width, 3), MOSAIC_FILL, np.uint8)
    depth = np.zeros((height, width), np.float32)
    masks, uids = [], []
    for sample, (ox, oy), quadrant in zip(samples, offsets, quadrants):
        sx, sy = xs - ox, ys - oy
        inside = quadrant & (sx >= 0) & (sx < sample.width) & (sy >= 0) & (sy < sample.height)
        image[inside] = sample.image[sy[inside], sx[inside]]
        depth[inside] = sample.depth[sy[inside], sx[inside]]
        for mask, attrs in zip(sample.instances.masks, sample.instances.attributes):
            placed = np.zeros((height, width), bool)
            placed[inside] = mask[sy[inside], sx[inside]]
            if placed.any() and placed.sum() >= min_visible * mask.sum():
                masks.append(placed)
                uids.append(attrs["uid"])
    return image, depth, np.array(masks, bool).reshape(-1, height, width), uids


@pytest.mark.parametrize("centre, size", [((27, 13), (60, 40)), ((5, 35), (60, 40)), ((40, 30), (80, 60))])
def test_mosaic_matches_an_independent_placement(centre, size):
    samples = [_sample(10 + k, count=6, image_id=k) for k in range(4)]
    out = mosaic(samples, centre, size, min_visible=0.25)
    image, depth, masks, uids = _expected_mosaic(samples, centre, size, 0.25)
    np.testing.assert_array_equal(out.image, image)  # (80x60: the canvas beyond the tiles is grey)
    np.testing.assert_array_equal(out.depth, depth)
    assert [a["uid"] for a in out.instances.attributes] == uids
    np.testing.assert_array_equal(out.instances.masks, masks)
    np.testing.assert_array_equal(out.instances.boxes, masks_to_boxes(masks))
    assert out.intrinsics is None and out.meta["mosaic"] == {"image_ids": [0, 1, 2, 3], "centre": list(centre)}
    # Dropping instances with little left is the only difference to keeping everything visible.
    everything = mosaic(samples, centre, size, min_visible=0.0)
    assert len(everything.instances) == len(_expected_mosaic(samples, centre, size, 0.0)[3]) >= len(out.instances)


def test_mosaic_of_box_only_and_depthless_samples():
    samples = [_sample(20 + k, image_id=k) for k in range(4)]
    samples[1] = _sample(21, image_id=1, with_masks=False, with_depth=False)
    out = mosaic(samples, (30, 20), (60, 40), min_visible=0.5)
    assert out.instances.masks is None and out.depth is None
    # Boxes: sample 0's bottom-right quadrant window is x in [30, 60), y in [20, 40) of the sample, moved to (0, 0).
    expected = []
    for box in samples[0].instances.boxes:
        clipped = np.clip(box, [30, 20, 30, 20], [60, 40, 60, 40])
        full = (box[2] - box[0]) * (box[3] - box[1])
        if (clipped[2] - clipped[0]) * (clipped[3] - clipped[1]) >= 0.5 * full > 0:
            expected.append((clipped - [30, 20, 30, 20]).tolist())
    assert out.instances.boxes[:len(expected)].tolist() == expected
    with pytest.raises(ConfigError, match="4 samples"):
        mosaic(samples[:3], (30, 20), (60, 40))


def test_mosaic_wrapper_picks_partners_from_the_generator_and_keeps_the_invariants():
    dataset = [_sample(30 + k, count=5, image_id=k) for k in range(7)]
    wrapped = MosaicCopyPaste(dataset, None, mosaic_prob=1.0, mosaic_min_visible=0.25)
    partners, centres = set(), set()
    for k in range(12):
        out = wrapped(dataset[k % 7], np.random.default_rng([0, 1, k]))
        again = wrapped(dataset[k % 7], np.random.default_rng([0, 1, k]))
        np.testing.assert_array_equal(out.image, again.image)
        np.testing.assert_array_equal(out.instances.masks, again.instances.masks)
        info = out.meta["mosaic"]
        assert info["image_ids"][0] == k % 7 and out.image.shape == (40, 60, 3)
        assert 15 <= info["centre"][0] <= 45 and 10 <= info["centre"][1] <= 30  # the middle half of each side
        sources = [dataset[i] for i in info["image_ids"]]
        image, _, masks, uids = _expected_mosaic(sources, info["centre"], (60, 40), 0.25)
        np.testing.assert_array_equal(out.image, image)
        np.testing.assert_array_equal(out.instances.masks, masks)
        assert [a["uid"] for a in out.instances.attributes] == uids
        visible = out.instances.masks.sum(axis=(1, 2))
        assert all(v >= 0.25 * a["area"] for v, a in zip(visible, out.instances.attributes))
        np.testing.assert_array_equal(out.instances.boxes, masks_to_boxes(out.instances.masks))
        partners.add(tuple(info["image_ids"][1:]))
        centres.add(tuple(info["centre"]))
    assert len(partners) > 6 and len(centres) > 6
    sized = MosaicCopyPaste(dataset, None, mosaic_prob=1.0, mosaic_size=(90, 50))
    assert sized(dataset[0], np.random.default_rng(0)).image.shape == (50, 90, 3)
    assert MosaicCopyPaste(dataset, None, mosaic_prob=0.0)(dataset[0], np.random.default_rng(0)) is dataset[0]


# ----------------------------------------------------------------------------- copy-paste
def _rect_sample(rects, value, image_id, size=(40, 60)):
    h, w = size
    masks = np.zeros((len(rects), h, w), bool)
    for k, (x0, y0, x1, y1) in enumerate(rects):
        masks[k, y0:y1, x0:x1] = True
    image = np.random.default_rng(image_id).integers(0, 256, (h, w, 3), dtype=np.uint8)
    depth = np.full((h, w), value, np.float32)
    return Sample(image, Instances(masks_to_boxes(masks), np.zeros(len(rects)), masks,
                                   [{"name": f"{image_id}-{k}"} for k in range(len(rects))]),
                  depth, image_id=image_id)


def test_copy_paste_pastes_donor_pixels_and_shrinks_what_they_cover():
    recipient = _rect_sample([(5, 5, 20, 20), (30, 5, 40, 15), (45, 25, 50, 30)], 1.0, image_id=1)
    donor = _rect_sample([(12, 10, 25, 30), (44, 24, 52, 32), (0, 0, 3, 3)], 2.0, image_id=2)
    out = copy_paste(recipient, donor, np.array([True, True, False]))
    pasted = donor.instances.masks[0] | donor.instances.masks[1]
    np.testing.assert_array_equal(out.image[pasted], donor.image[pasted])
    np.testing.assert_array_equal(out.image[~pasted], recipient.image[~pasted])
    np.testing.assert_array_equal(out.depth, np.where(pasted, 2.0, 1.0).astype(np.float32))
    names = [a["name"] for a in out.instances.attributes]
    assert names == ["1-0", "1-1", "2-0", "2-1"]  # 1-2 lies under donor instance 1 and vanishes
    overlap = int((recipient.instances.masks[0] & pasted).sum())
    assert overlap == (20 - 12) * (20 - 10)
    assert out.instances.masks[0].sum() == recipient.instances.masks[0].sum() - overlap
    np.testing.assert_array_equal(out.instances.masks[0], recipient.instances.masks[0] & ~pasted)
    np.testing.assert_array_equal(out.instances.masks[1], recipient.instances.masks[1])
    np.testing.assert_array_equal(out.instances.masks[2:], donor.instances.masks[:2])
    np.testing.assert_array_equal(out.instances.boxes, masks_to_boxes(out.instances.masks))
    assert out.meta["copy_paste"] == {"image_id": 2, "pasted": 2}
    # A smaller donor is cut off where it ends; a depthless one pastes "no depth".
    small = dataclasses.replace(_rect_sample([(50, 30, 58, 38)], 3.0, image_id=3, size=(35, 55)), depth=None)
    cut = copy_paste(recipient, small, [0])
    np.testing.assert_array_equal(cut.instances.masks[-1], np.pad(small.instances.masks[0, :, :55], ((0, 5), (0, 5))))
    assert (cut.depth[30:35, 50:55] == 0).all() and (cut.depth[35:, 50:] == 1).all()
    assert copy_paste(recipient, donor, np.zeros(3, bool)) is recipient
    with pytest.raises(AnnotationError, match="only boxes"):
        copy_paste(dataclasses.replace(recipient, instances=Instances(recipient.instances.boxes, [0, 0, 0])), donor,
                   [0])


def test_copy_paste_wrapper_pastes_a_subset_of_a_drawn_image():
    dataset = [_sample(40 + k, count=5, image_id=k) for k in range(5)]
    wrapped = MosaicCopyPaste(dataset, None, copy_paste_prob=1.0)
    donors = set()
    for k in range(10):
        recipient = dataset[k % 5]
        out = wrapped(recipient, np.random.default_rng(k))
        info = out.meta["copy_paste"]
        donor = dataset[info["image_id"]]
        donors.add(info["image_id"])
        pasted_attrs = out.instances.attributes[len(out.instances) - info["pasted"]:]
        pasted_uids = {a["uid"] for a in pasted_attrs}
        assert 1 <= info["pasted"] <= len(donor.instances)
        assert pasted_uids <= {a["uid"] for a in donor.instances.attributes}
        region = np.zeros(recipient.image.shape[:2], bool)
        for mask, attrs in zip(donor.instances.masks, donor.instances.attributes):
            if attrs["uid"] in pasted_uids:
                region |= mask
        np.testing.assert_array_equal(out.image[region], donor.image[region])
        np.testing.assert_array_equal(out.image[~region], recipient.image[~region])
    assert len(donors) > 2
    # Box-only images are left alone (nothing can be cut out of a box).
    boxes_only = [_sample(50 + k, with_masks=False, image_id=k) for k in range(3)]
    plain = MosaicCopyPaste(boxes_only, None, copy_paste_prob=1.0)
    assert plain(boxes_only[0], np.random.default_rng(0)) is boxes_only[0]


# ----------------------------------------------------------------------------- config and engine
@pytest.mark.parametrize("override, fragment", [
    ("augment.gamma=[1.5,0.5]", "augment.gamma must be [low, high]"),
    ("augment.gamma=[0,1]", "augment.gamma must be [low, high]"),
    ("augment.blur_prob=1.5", "augment.blur_prob must be in [0, 1]"),
    ("augment.jpeg_quality=[40.5,90]", "augment.jpeg_quality must be [low, high] with integers"),
    ("augment.jpeg_quality=[0,90]", "augment.jpeg_quality"),
    ("augment.noise_std=-1", "augment.noise_std must be in [0, 255]"),
    ("augment.crop_scale=[0.5]", "augment.crop_scale must be [low, high]"),
    ("augment.fruit_hue_range=[0.2,1.5]", "augment.fruit_hue_range"),
    ("augment.mosaic_prob=2", "augment.mosaic_prob must be in [0, 1]"),
    ("augment.mosaic_min_visible=1.5", "augment.mosaic_min_visible must be in [0, 1]"),
    ("augment.mosaic_size=[640]", "augment.mosaic_size must be null or [width, height]"),
    ("augment.copy_paste_prob=-0.1", "augment.copy_paste_prob must be in [0, 1]"),
    ("augment.mosaik_prob=0.5", "did you mean 'mosaic_prob'"),
])
def test_bad_augment_values_name_the_key(override, fragment):
    with pytest.raises(ConfigError) as info:
        load_config(None, [override])
    assert fragment in str(info.value)


def test_config_builds_the_wrapped_augmentation_the_engine_uses():
    from pomona.engine.data import AugmentedDataset

    cfg = load_config(None, ["augment.mosaic_prob=1.0", "augment.copy_paste_prob=0.5", "augment.mosaic_size=[64,48]",
                             "augment.gamma=[0.7,1.4]", "augment.jpeg_quality=[50,60]", "augment.crop_prob=0.5"])
    dataset = [_sample(60 + k, image_id=k) for k in range(6)]
    augment = TrainAugmentation.for_dataset(cfg["augment"], dataset)
    assert isinstance(augment, MosaicCopyPaste) and augment.mosaic_size == (64, 48)
    assert augment.per_sample.gamma == (0.7, 1.4) and augment.per_sample.jpeg_quality == (50, 60)
    import pickle

    copied = pickle.loads(pickle.dumps(augment))  # data-loader workers receive a pickled copy
    np.testing.assert_array_equal(copied(dataset[1], np.random.default_rng(5)).image,
                                  augment(dataset[1], np.random.default_rng(5)).image)
    train_set = AugmentedDataset(dataset, augment, seed=3)
    first = train_set[2]
    assert train_set[2][0].equal(first[0])  # same epoch, same index: same mosaic
    train_set.set_epoch(1)
    assert not train_set[2][0].equal(first[0])  # a new epoch draws new partners
    image, target = train_set[4]
    assert target["masks"].shape[1:] == image.shape[1:] and target["boxes"].shape[0] == target["masks"].shape[0]


def test_synthetic_scenes_through_mosaic_copy_paste_and_every_option():
    from pomona.data.synthetic import SyntheticDataset
    from pomona.engine.data import sample_to_tensors

    dataset = SyntheticDataset(4, seed=0, size=(96, 72))
    augment = MosaicCopyPaste(dataset, ALL_ON, mosaic_prob=1.0, copy_paste_prob=1.0)
    out = augment(dataset[0], np.random.default_rng(0))
    assert out.depth is not None and out.depth.shape == out.image.shape[:2] and out.intrinsics is None
    np.testing.assert_array_equal(out.instances.boxes, masks_to_boxes(out.instances.masks))
    image, target = sample_to_tensors(out)
    assert image.shape[0] == 3 and target["masks"].shape[1:] == image.shape[1:]
