"""Training augmentations on :class:`~pomona.data.sample.Sample`.

Per sample (:class:`TrainAugmentation`): flip, scale jitter, random crop, and photometric changes
for other orchards and cameras: colour jitter, a hue rotation inside the fruit masks (red fruit
seen as green or yellow varieties), random gamma, grayscale, Gaussian blur, sensor noise and JPEG
artefacts. Across samples (:class:`MosaicCopyPaste`): a YOLO-style 2x2 mosaic and simple
copy-paste (Ghiasi et al., 2021), which need other images of the training set.

Every random choice is drawn from a ``numpy.random.Generator`` passed in by the caller, so an
augmented sample is a pure function of (sample, generator state). The engine derives one
generator per (seed, epoch, image index), which makes augmentation independent of the number
of data-loader workers and of processes, and lets an interrupted run resume exactly. Each call
draws a fixed number of values whatever the image, its size or its instances (randomness whose
size follows the image, such as a noise field or a subset of instances, comes from a child
generator seeded by one of those draws), so the streams stay aligned; the draws of the options
added after flip / scale / colour jitter come after theirs, so a config that leaves the new
options off augments exactly as before.

Per-instance ``attributes`` (3D truth of synthetic apples, ``amodal_mask``, ...) are carried
unchanged: they describe the instance in its source image. Training reads boxes, labels and masks.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, List, Optional, Sequence, Tuple

import cv2
import numpy as np

from pomona.data.sample import Instances, Sample
from pomona.errors import AnnotationError, ConfigError

__all__ = [
    "hflip",
    "rescale",
    "crop",
    "color_jitter",
    "rotate_fruit_hue",
    "adjust_gamma",
    "to_grayscale",
    "gaussian_blur",
    "add_gaussian_noise",
    "jpeg_compress",
    "mosaic",
    "copy_paste",
    "TrainAugmentation",
    "MosaicCopyPaste",
]

#: Grey of the mosaic canvas where no image covers it (YOLO's value).
MOSAIC_FILL = 114


def _masks_to_boxes(masks: np.ndarray) -> np.ndarray:
    from pomona.ops.masks import masks_to_boxes

    return masks_to_boxes(masks)


# ------------------------------------------------------------------------------------------- geometry
def hflip(sample: Sample) -> Sample:
    """Mirror a sample left-right: image, depth, masks, boxes (and the principal point)."""
    width = sample.width
    inst = sample.instances
    boxes = inst.boxes.copy()
    boxes[:, [0, 2]] = width - inst.boxes[:, [2, 0]]
    masks = None if inst.masks is None else np.ascontiguousarray(inst.masks[:, :, ::-1])
    intrinsics = sample.intrinsics
    if intrinsics is not None:
        intrinsics = dataclasses.replace(intrinsics, cx=float(intrinsics.width - 1 - intrinsics.cx))
    return dataclasses.replace(
        sample,
        image=np.ascontiguousarray(sample.image[:, ::-1]),
        depth=None if sample.depth is None else np.ascontiguousarray(sample.depth[:, ::-1]),
        instances=Instances(boxes, inst.labels.copy(), masks, list(inst.attributes)),
        intrinsics=intrinsics,
    )


def rescale(sample: Sample, scale: float) -> Sample:
    """Resize a sample by ``scale`` (image bilinear, depth and masks nearest).

    Instances whose mask vanishes at the new size are dropped; boxes of instances with masks
    are recomputed from the resized masks so that boxes and masks stay consistent.
    """
    if scale == 1.0:
        return sample
    height, width = sample.height, sample.width
    new_w, new_h = max(1, int(round(width * scale))), max(1, int(round(height * scale)))
    image = cv2.resize(sample.image, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    depth = None
    if sample.depth is not None:
        depth = cv2.resize(sample.depth, (new_w, new_h), interpolation=cv2.INTER_NEAREST)
    inst = sample.instances
    sx, sy = new_w / width, new_h / height
    boxes = inst.boxes * np.array([sx, sy, sx, sy], np.float32)
    masks = None
    keep = np.arange(len(inst))
    if inst.masks is not None:
        masks = np.zeros((len(inst), new_h, new_w), bool)
        for i, mask in enumerate(inst.masks):
            masks[i] = cv2.resize(mask.astype(np.uint8), (new_w, new_h), interpolation=cv2.INTER_NEAREST) > 0
        keep = np.flatnonzero(masks.any(axis=(1, 2)))  # (not reshape(n, -1): it fails for n == 0)
        boxes = _masks_to_boxes(masks)
    intrinsics = None if sample.intrinsics is None else sample.intrinsics.scaled(new_w, new_h)
    instances = Instances(boxes, inst.labels, masks, list(inst.attributes)).select(keep)
    return dataclasses.replace(sample, image=image, depth=depth, instances=instances, intrinsics=intrinsics)


def _window_instances(inst: Instances, src: Tuple[int, int, int, int], dst: Tuple[int, int], size: Tuple[int, int]
                      ) -> Tuple[Instances, np.ndarray, np.ndarray]:
    """The instances seen through the source window ``src = (x0, y0, x1, y1)`` placed at ``dst = (u0, v0)``
    of a ``size = (width, height)`` canvas.

    Returns:
        the instances in canvas coordinates (all of them, empty ones included: callers choose what
        to drop; boxes from the masks where there are masks, else clipped boxes), their visible
        area in the window and their full area in the source (mask pixels, else box area).
    """
    x0, y0, x1, y1 = src
    u0, v0 = dst
    width, height = size
    if inst.masks is not None:
        masks = np.zeros((len(inst), height, width), bool)
        masks[:, v0:v0 + y1 - y0, u0:u0 + x1 - x0] = inst.masks[:, y0:y1, x0:x1]
        full = inst.masks.sum(axis=(1, 2)).astype(np.float64)
        visible = masks.sum(axis=(1, 2)).astype(np.float64)
        boxes = _masks_to_boxes(masks)
    else:
        masks = None
        clipped = np.stack([np.clip(inst.boxes[:, 0], x0, x1), np.clip(inst.boxes[:, 1], y0, y1),
                            np.clip(inst.boxes[:, 2], x0, x1), np.clip(inst.boxes[:, 3], y0, y1)], 1)
        full = _box_area(inst.boxes)
        visible = _box_area(clipped)
        boxes = clipped + np.array([u0 - x0, v0 - y0, u0 - x0, v0 - y0], np.float32)
    return Instances(boxes, inst.labels.copy(), masks, list(inst.attributes)), visible, full


def _box_area(boxes: np.ndarray) -> np.ndarray:
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    return np.clip(boxes[:, 2] - boxes[:, 0], 0, None) * np.clip(boxes[:, 3] - boxes[:, 1], 0, None)


def crop(sample: Sample, x0: int, y0: int, width: int, height: int) -> Sample:
    """The window ``[x0, x0 + width) x [y0, y0 + height)`` of a sample (clipped to the image).

    Instances cut by the window keep their clipped masks (boxes recomputed from them) or clipped
    boxes; instances left with no pixel (or no box area) are dropped. The principal point moves
    with the window, so the intrinsics still deproject every pixel of the crop correctly.
    """
    x0, y0 = max(0, int(x0)), max(0, int(y0))
    x1, y1 = min(sample.width, x0 + int(width)), min(sample.height, y0 + int(height))
    if x1 <= x0 or y1 <= y0:
        raise ConfigError(f"crop window {x0},{y0} {width}x{height} lies outside the {sample.width}x{sample.height} "
                          f"image")
    if (x0, y0, x1, y1) == (0, 0, sample.width, sample.height):
        return sample
    inst, visible, _ = _window_instances(sample.instances, (x0, y0, x1, y1), (0, 0), (x1 - x0, y1 - y0))
    intrinsics = sample.intrinsics
    if intrinsics is not None:
        intrinsics = dataclasses.replace(intrinsics, width=x1 - x0, height=y1 - y0, cx=intrinsics.cx - x0,
                                         cy=intrinsics.cy - y0)
    return dataclasses.replace(
        sample,
        image=np.ascontiguousarray(sample.image[y0:y1, x0:x1]),
        depth=None if sample.depth is None else np.ascontiguousarray(sample.depth[y0:y1, x0:x1]),
        instances=inst.select(visible > 0),
        intrinsics=intrinsics,
    )


# ------------------------------------------------------------------------------------------- photometric
def _color_factors(rng: np.random.Generator, brightness: float, contrast: float, saturation: float,
                   hue: float) -> np.ndarray:
    return rng.uniform(-1.0, 1.0, size=4) * np.array([brightness, contrast, saturation, hue])


def _apply_color_jitter(image: np.ndarray, factors: np.ndarray) -> np.ndarray:
    if not factors.any():
        return image
    out = image.astype(np.float32)
    if factors[0]:
        out *= 1.0 + factors[0]
    if factors[1]:
        gray_mean = cv2.cvtColor(np.clip(out, 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY).mean()
        out = (1.0 + factors[1]) * out - factors[1] * gray_mean
    if factors[2]:
        gray = cv2.cvtColor(np.clip(out, 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY).astype(np.float32)
        out = (1.0 + factors[2]) * out - factors[2] * gray[..., None]
    out = np.clip(out, 0, 255).astype(np.uint8)
    if factors[3]:
        out = _rotate_hue(out, factors[3])
    return out


def _rotate_hue(image: np.ndarray, turns: float) -> np.ndarray:
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV)  # OpenCV's 8-bit hue runs over 0..179
    hsv[..., 0] = ((hsv[..., 0].astype(np.int32) + int(round(turns * 180))) % 180).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def color_jitter(
    image: np.ndarray,
    rng: np.random.Generator,
    brightness: float = 0.0,
    contrast: float = 0.0,
    saturation: float = 0.0,
    hue: float = 0.0,
) -> np.ndarray:
    """Random brightness / contrast / saturation / hue change of a ``uint8[H, W, 3]`` RGB image.

    Factors are drawn uniformly from ``[1 - x, 1 + x]`` (hue: a shift in ``[-hue, hue]`` of a
    full turn), as in torchvision's ``ColorJitter``; the order is fixed so that the number of
    draws from ``rng`` does not depend on the image.
    """
    return _apply_color_jitter(image, _color_factors(rng, brightness, contrast, saturation, hue))


def rotate_fruit_hue(image: np.ndarray, masks: Optional[np.ndarray], turns: float) -> np.ndarray:
    """Rotate the hue by ``turns`` of a full turn inside the union of ``masks`` (``bool[N, H, W]``) only.

    A rotation of 1/6 to 1/3 turn shows red fruit as yellow to green: a model trained on red
    apples then sees other varieties. Pixels outside the masks are returned unchanged (a copy is
    made only when something changes); the hue step is OpenCV's 8-bit one (1/180 turn).
    """
    if masks is None or len(masks) == 0 or int(round(turns * 180)) % 180 == 0:
        return image
    region = np.asarray(masks, bool).any(axis=0)
    rows, cols = np.flatnonzero(region.any(axis=1)), np.flatnonzero(region.any(axis=0))
    if len(rows) == 0:
        return image
    y0, y1, x0, x1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    rotated = _rotate_hue(np.ascontiguousarray(image[y0:y1, x0:x1]), turns)
    out = image.copy()
    window, inside = out[y0:y1, x0:x1], region[y0:y1, x0:x1]
    window[inside] = rotated[inside]
    return out


def adjust_gamma(image: np.ndarray, gamma: float) -> np.ndarray:
    """``255 * (image / 255) ** gamma`` rounded, on ``uint8`` (gamma < 1 brightens, > 1 darkens)."""
    if gamma <= 0:
        raise ConfigError(f"gamma must be > 0, got {gamma}")
    table = np.round(255.0 * (np.arange(256) / 255.0) ** float(gamma)).astype(np.uint8)
    return cv2.LUT(image, table)


def to_grayscale(image: np.ndarray) -> np.ndarray:
    """RGB -> its luma (ITU-R BT.601, OpenCV's) in all three channels."""
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    return np.repeat(gray[..., None], 3, axis=2)


def gaussian_blur(image: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur with standard deviation ``sigma`` pixels (kernel size chosen by OpenCV from sigma)."""
    if sigma <= 0:
        return image
    return cv2.GaussianBlur(image, (0, 0), sigmaX=float(sigma), sigmaY=float(sigma))


def add_gaussian_noise(image: np.ndarray, std: float, rng: np.random.Generator) -> np.ndarray:
    """Add independent ``N(0, std)`` noise (0..255 units) to every pixel and channel; round and clip."""
    if std <= 0:
        return image
    noise = rng.standard_normal(image.shape, dtype=np.float32) * np.float32(std)
    return np.clip(np.rint(image.astype(np.float32) + noise), 0, 255).astype(np.uint8)


def jpeg_compress(image: np.ndarray, quality: int) -> np.ndarray:
    """Encode an RGB image as JPEG at ``quality`` (1..100) and decode it again (blocking, ringing)."""
    ok, buffer = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:  # pragma: no cover - OpenCV always encodes uint8 images
        raise ConfigError(f"JPEG encoding at quality {quality} failed")
    return cv2.cvtColor(cv2.imdecode(buffer, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


# ------------------------------------------------------------------------------------------- across samples
def mosaic(samples: Sequence[Sample], centre: Tuple[int, int], size: Tuple[int, int], min_visible: float = 0.25,
           fill: int = MOSAIC_FILL) -> Sample:
    """A YOLO-style 2x2 mosaic of four samples around ``centre`` on a ``size = (width, height)`` canvas.

    Sample 0's bottom-right corner, sample 1's bottom-left, sample 2's top-right and sample 3's
    top-left meet at ``centre = (u, v)``; each shows the part of it that falls into its quadrant,
    at its own scale, and the canvas is ``fill`` where no image reaches. Instances keep their
    masks clipped to the quadrant (boxes recomputed from them; box-only instances keep clipped
    boxes) and are dropped when less than ``min_visible`` of their area (mask pixels, else box
    area) stays visible. Masks are kept when all four samples have them, else only boxes; depth
    is mosaicked when all four have it (0 = no depth elsewhere), else None; the intrinsics are
    dropped (the mosaic is no one camera's image). Ids, file name and meta are sample 0's, with
    ``meta["mosaic"] = {"image_ids": [4 ids], "centre": [u, v]}``.
    """
    if len(samples) != 4:
        raise ConfigError(f"a mosaic takes 4 samples, got {len(samples)}")
    width, height = (int(v) for v in size)
    cu, cv = (int(v) for v in centre)
    if not (0 <= cu <= width and 0 <= cv <= height):
        raise ConfigError(f"mosaic centre {centre} lies outside the {width}x{height} canvas")
    with_masks = all(s.instances.masks is not None for s in samples)
    with_depth = all(s.depth is not None for s in samples)
    image = np.full((height, width, 3), fill, np.uint8)
    depth = np.zeros((height, width), np.float32) if with_depth else None
    parts: List[Instances] = []
    for k, sample in enumerate(samples):
        h, w = sample.height, sample.width
        left, top = k in (0, 2), k in (0, 1)  # the quadrant lies left of / above the centre
        used_w = min(w, cu) if left else min(w, width - cu)
        used_h = min(h, cv) if top else min(h, height - cv)
        x0, u0 = (w - used_w, cu - used_w) if left else (0, cu)
        y0, v0 = (h - used_h, cv - used_h) if top else (0, cv)
        src = (x0, y0, x0 + used_w, y0 + used_h)
        image[v0:v0 + used_h, u0:u0 + used_w] = sample.image[y0:y0 + used_h, x0:x0 + used_w]
        if depth is not None:
            depth[v0:v0 + used_h, u0:u0 + used_w] = sample.depth[y0:y0 + used_h, x0:x0 + used_w]
        inst = sample.instances if with_masks else dataclasses.replace(sample.instances, masks=None)
        placed, visible, full = _window_instances(inst, src, (u0, v0), (width, height))
        keep = (visible > 0) & (visible >= min_visible * full)
        parts.append(placed.select(keep))
    instances = Instances(
        np.concatenate([p.boxes for p in parts]),
        np.concatenate([p.labels for p in parts]),
        np.concatenate([p.masks for p in parts]) if with_masks else None,
        [a for p in parts for a in p.attributes],
    )
    first = samples[0]
    meta = dict(first.meta, mosaic={"image_ids": [int(s.image_id) for s in samples], "centre": [cu, cv]})
    return dataclasses.replace(first, image=image, depth=depth, instances=instances, intrinsics=None, meta=meta)


def copy_paste(recipient: Sample, donor: Sample, select: np.ndarray) -> Sample:
    """Paste the donor's instances ``select`` (``bool[N_donor]`` or indices), pixels and masks, onto the recipient.

    Simple copy-paste (Ghiasi et al., 2021): the donor lies at the same pixel positions (its top-left
    corner on the recipient's; what falls outside is cut off), pasted objects lie in front, the
    recipient's masks lose the pasted pixels, and recipient instances that vanish are dropped. Boxes
    follow the masks. Depth at pasted pixels is the donor's (0 = no depth when the donor has none);
    the recipient's intrinsics, ids and meta are kept, with
    ``meta["copy_paste"] = {"image_id": donor id, "pasted": number of pasted instances}``.

    Raises:
        AnnotationError: when either sample has no masks (box-only objects cannot be cut out).
    """
    for role, sample in (("recipient", recipient), ("donor", donor)):
        if sample.instances.masks is None:
            raise AnnotationError(f"copy-paste needs instance masks, but the {role} image has only boxes",
                                  sample.file_name or None)
    pasted_inst = donor.instances.select(select)
    h, w = min(recipient.height, donor.height), min(recipient.width, donor.width)
    size = (recipient.width, recipient.height)
    pasted, visible, _ = _window_instances(pasted_inst, (0, 0, w, h), (0, 0), size)
    pasted = pasted.select(visible > 0)
    region = pasted.masks.any(axis=0)
    if not region.any():
        return recipient
    image = recipient.image.copy()
    image[region] = _pad_to(donor.image[:h, :w], recipient.height, recipient.width)[region]
    depth = recipient.depth
    if depth is not None:
        depth = depth.copy()
        donor_depth = np.zeros((h, w), depth.dtype) if donor.depth is None else donor.depth[:h, :w]
        depth[region] = _pad_to(donor_depth, recipient.height, recipient.width)[region]
    kept = recipient.instances
    masks = kept.masks & ~region
    kept = Instances(_masks_to_boxes(masks), kept.labels, masks, list(kept.attributes)).select(masks.any(axis=(1, 2)))
    instances = Instances(
        np.concatenate([kept.boxes, pasted.boxes]),
        np.concatenate([kept.labels, pasted.labels]),
        np.concatenate([kept.masks, pasted.masks]),
        kept.attributes + pasted.attributes,
    )
    meta = dict(recipient.meta, copy_paste={"image_id": int(donor.image_id), "pasted": len(pasted)})
    return dataclasses.replace(recipient, image=image, depth=depth, instances=instances, meta=meta)


def _pad_to(array: np.ndarray, height: int, width: int) -> np.ndarray:
    """``array`` in the top-left corner of a zero array of ``height x width`` (leading dims)."""
    if array.shape[:2] == (height, width):
        return array
    out = np.zeros((height, width) + array.shape[2:], array.dtype)
    out[:array.shape[0], :array.shape[1]] = array
    return out


# ------------------------------------------------------------------------------------------- composed
def _lerp(bounds: Tuple[float, float], u: float) -> float:
    low, high = bounds
    return float(low + (high - low) * u)


@dataclasses.dataclass(frozen=True)
class TrainAugmentation:
    """Per-sample augmentation with fixed parameters; ``aug(sample, rng) -> Sample``.

    Applied in this order: flip, scale, crop (geometry), then fruit hue, colour jitter, gamma,
    grayscale, blur, noise, JPEG (object colour, light, optics, sensor, compression). Every option
    is off by default except the flip. ``(low, high)`` ranges are sampled uniformly.

    Attributes:
        hflip_prob: probability of a left-right flip.
        scale_range: range of the image scale factor.
        brightness, contrast, saturation, hue: colour jitter strengths (see :func:`color_jitter`).
        crop_prob: probability of a random crop; ``crop_scale``: range of its side as a fraction of
            the image's sides (same aspect ratio, uniform position; see :func:`crop`).
        fruit_hue_prob: probability of a hue rotation inside the instance masks;
            ``fruit_hue_range``: its range in turns (see :func:`rotate_fruit_hue`).
        gamma: range of the gamma exponent (see :func:`adjust_gamma`); ``(1, 1)`` = off.
        grayscale_prob: probability of turning the image grey.
        blur_prob: probability of a Gaussian blur; ``blur_sigma``: range of its sigma in pixels.
        noise_std: Gaussian sensor noise; each image's standard deviation (0..255 units) is drawn
            uniformly from ``[0, noise_std]``.
        jpeg_prob: probability of JPEG artefacts; ``jpeg_quality``: range of the quality (1..100).
    """

    hflip_prob: float = 0.5
    scale_range: Tuple[float, float] = (1.0, 1.0)
    brightness: float = 0.0
    contrast: float = 0.0
    saturation: float = 0.0
    hue: float = 0.0
    crop_prob: float = 0.0
    crop_scale: Tuple[float, float] = (0.6, 1.0)
    fruit_hue_prob: float = 0.0
    fruit_hue_range: Tuple[float, float] = (0.08, 0.33)
    gamma: Tuple[float, float] = (1.0, 1.0)
    grayscale_prob: float = 0.0
    blur_prob: float = 0.0
    blur_sigma: Tuple[float, float] = (0.5, 1.5)
    noise_std: float = 0.0
    jpeg_prob: float = 0.0
    jpeg_quality: Tuple[int, int] = (40, 95)

    #: Values drawn per call after the flip / scale (2) and colour jitter (4) draws.
    EXTRA_DRAWS = 14

    @classmethod
    def from_config(cls, augment: dict) -> "TrainAugmentation":
        """From an ``augment`` config section (missing keys take the defaults above)."""
        defaults = cls()
        values = {}
        for field in dataclasses.fields(cls):
            value = augment.get(field.name, getattr(defaults, field.name))
            if isinstance(field.default, tuple):
                cast = int if field.name == "jpeg_quality" else float
                value = tuple(cast(v) for v in value)
            else:
                value = float(value)
            values[field.name] = value
        return cls(**values)

    @classmethod
    def for_dataset(cls, augment: dict, dataset: Sequence[Sample]) -> Callable[[Sample, np.random.Generator], Sample]:
        """The training augmentation an ``augment`` config section describes for ``dataset``.

        :class:`TrainAugmentation` alone, or wrapped in :class:`MosaicCopyPaste` (which draws the
        other images from ``dataset``) when ``mosaic_prob`` or ``copy_paste_prob`` is above 0.
        """
        per_sample = cls.from_config(augment)
        mosaic_prob = float(augment.get("mosaic_prob", 0.0))
        copy_paste_prob = float(augment.get("copy_paste_prob", 0.0))
        if mosaic_prob <= 0 and copy_paste_prob <= 0:
            return per_sample
        size = augment.get("mosaic_size")
        return MosaicCopyPaste(dataset, per_sample, mosaic_prob=mosaic_prob,
                               mosaic_min_visible=float(augment.get("mosaic_min_visible", 0.25)),
                               mosaic_size=None if size is None else (int(size[0]), int(size[1])),
                               copy_paste_prob=copy_paste_prob)

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        # Draw every random number up front, always the same count, so streams stay aligned.
        flip, scale_u = rng.random(2)
        colour = _color_factors(rng, self.brightness, self.contrast, self.saturation, self.hue)
        (crop_u, crop_side, crop_x, crop_y, hue_u, hue_turns, gamma_u, gray_u, blur_u, blur_s, noise_s, noise_seed,
         jpeg_u, jpeg_q) = rng.random(self.EXTRA_DRAWS)
        scale = _lerp(self.scale_range, scale_u)
        if flip < self.hflip_prob:
            sample = hflip(sample)
        if abs(scale - 1.0) > 1e-6:
            sample = rescale(sample, scale)
        if crop_u < self.crop_prob:
            side = _lerp(self.crop_scale, crop_side)
            width, height = max(1, int(round(sample.width * side))), max(1, int(round(sample.height * side)))
            x0 = min(int(crop_x * (sample.width - width + 1)), sample.width - width)
            y0 = min(int(crop_y * (sample.height - height + 1)), sample.height - height)
            sample = crop(sample, x0, y0, width, height)
        image = sample.image
        if hue_u < self.fruit_hue_prob:
            image = rotate_fruit_hue(image, sample.instances.masks, _lerp(self.fruit_hue_range, hue_turns))
        image = _apply_color_jitter(image, colour)
        gamma = _lerp(self.gamma, gamma_u)
        if abs(gamma - 1.0) > 1e-6:
            image = adjust_gamma(image, gamma)
        if gray_u < self.grayscale_prob:
            image = to_grayscale(image)
        if blur_u < self.blur_prob:
            image = gaussian_blur(image, _lerp(self.blur_sigma, blur_s))
        if self.noise_std > 0:
            noise_rng = np.random.default_rng(int(noise_seed * 2 ** 53))
            image = add_gaussian_noise(image, self.noise_std * noise_s, noise_rng)
        if jpeg_u < self.jpeg_prob:
            image = jpeg_compress(image, int(round(_lerp(self.jpeg_quality, jpeg_q))))
        return dataclasses.replace(sample, image=image)


class MosaicCopyPaste:
    """Mosaic and copy-paste with other images of the training set, then the per-sample augmentation.

    ``aug(sample, rng) -> Sample`` like :class:`TrainAugmentation`, so the engine's generator per
    (seed, epoch, index) picks the partners too: they change every epoch and do not depend on
    workers or processes. Each call draws 9 values, then the per-sample augmentation draws its own.

    Args:
        dataset: the training set the other images come from (the one being augmented).
        per_sample: applied to the result (e.g. a :class:`TrainAugmentation`), or None.
        mosaic_prob: probability of a 2x2 mosaic of this image and 3 drawn ones (:func:`mosaic`),
            around a centre drawn in the middle half of each side.
        mosaic_min_visible: instances with less of their area visible in the mosaic are dropped.
        mosaic_size: ``(width, height)`` of the mosaic; None = this image's size.
        copy_paste_prob: probability of pasting a random subset (each instance with probability
            1/2, at least one) of a drawn image's instances (:func:`copy_paste`); skipped when
            either image has no masks.
    """

    DRAWS = 9

    def __init__(self, dataset: Sequence[Sample], per_sample: Optional[Callable[[Sample, np.random.Generator], Sample]]
                 = None, mosaic_prob: float = 0.0, mosaic_min_visible: float = 0.25,
                 mosaic_size: Optional[Tuple[int, int]] = None, copy_paste_prob: float = 0.0):
        if len(dataset) == 0:
            raise ConfigError("mosaic / copy-paste needs a training set with images", "augment")
        self.dataset = dataset
        self.per_sample = per_sample
        self.mosaic_prob = float(mosaic_prob)
        self.mosaic_min_visible = float(mosaic_min_visible)
        self.mosaic_size = None if mosaic_size is None else (int(mosaic_size[0]), int(mosaic_size[1]))
        self.copy_paste_prob = float(copy_paste_prob)

    def __repr__(self) -> str:
        return (f"MosaicCopyPaste(mosaic_prob={self.mosaic_prob}, mosaic_min_visible={self.mosaic_min_visible}, "
                f"mosaic_size={self.mosaic_size}, copy_paste_prob={self.copy_paste_prob}, "
                f"per_sample={self.per_sample!r})")

    def _pick(self, u: float) -> Sample:
        n = len(self.dataset)
        return self.dataset[min(int(u * n), n - 1)]

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        mosaic_u, centre_x, centre_y, p1, p2, p3, paste_u, donor_u, subset_seed = rng.random(self.DRAWS)
        if mosaic_u < self.mosaic_prob:
            width, height = self.mosaic_size or (sample.width, sample.height)
            centre = (int(round(width * (0.25 + 0.5 * centre_x))), int(round(height * (0.25 + 0.5 * centre_y))))
            sample = mosaic([sample] + [self._pick(u) for u in (p1, p2, p3)], centre, (width, height),
                            self.mosaic_min_visible)
        if paste_u < self.copy_paste_prob and sample.instances.masks is not None:
            donor = self._pick(donor_u)
            if donor.instances.masks is not None and len(donor.instances):
                child = np.random.default_rng(int(subset_seed * 2 ** 53))
                select = child.random(len(donor.instances)) < 0.5
                if not select.any():
                    select[min(int(child.random() * len(select)), len(select) - 1)] = True
                sample = copy_paste(sample, donor, select)
        return sample if self.per_sample is None else self.per_sample(sample, rng)
