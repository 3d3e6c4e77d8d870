"""Training augmentations on :class:`~pomona.data.sample.Sample`: flip, scale jitter, colour jitter.

Every random choice is drawn from a ``numpy.random.Generator`` passed in by the caller, so an
augmented sample is a pure function of (sample, generator state). The engine derives one
generator per (seed, epoch, image index), which makes augmentation independent of the number
of data-loader workers and of processes, and lets an interrupted run resume exactly.
"""

from __future__ import annotations

import dataclasses
from typing import Tuple

import cv2
import numpy as np

from pomona.data.sample import Instances, Sample

__all__ = ["hflip", "rescale", "color_jitter", "TrainAugmentation"]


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
        from pomona.ops.masks import masks_to_boxes

        keep = np.flatnonzero(masks.any(axis=(1, 2)))  # (not reshape(n, -1): it fails for n == 0)
        boxes = masks_to_boxes(masks)
    intrinsics = None if sample.intrinsics is None else sample.intrinsics.scaled(new_w, new_h)
    instances = Instances(boxes, inst.labels, masks, list(inst.attributes)).select(keep)
    return dataclasses.replace(sample, image=image, depth=depth, instances=instances, intrinsics=intrinsics)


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
    factors = rng.uniform(-1.0, 1.0, size=4) * np.array([brightness, contrast, saturation, hue])
    if not factors.any():
        return image
    out = image.astype(np.float32)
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
        hsv = cv2.cvtColor(out, cv2.COLOR_RGB2HSV)  # OpenCV's 8-bit hue runs over 0..179
        hsv[..., 0] = ((hsv[..., 0].astype(np.int32) + int(round(factors[3] * 180))) % 180).astype(np.uint8)
        out = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    return out


@dataclasses.dataclass(frozen=True)
class TrainAugmentation:
    """Flip, scale jitter and colour jitter with fixed parameters; ``aug(sample, rng) -> Sample``.

    Attributes:
        hflip_prob: probability of a left-right flip.
        scale_range: ``(low, high)`` range of the uniform image scale factor.
        brightness, contrast, saturation, hue: colour jitter strengths (see :func:`color_jitter`).
    """

    hflip_prob: float = 0.5
    scale_range: Tuple[float, float] = (1.0, 1.0)
    brightness: float = 0.0
    contrast: float = 0.0
    saturation: float = 0.0
    hue: float = 0.0

    @classmethod
    def from_config(cls, augment: dict) -> "TrainAugmentation":
        return cls(
            hflip_prob=float(augment["hflip_prob"]),
            scale_range=tuple(float(v) for v in augment["scale_range"]),  # type: ignore[arg-type]
            brightness=float(augment["brightness"]),
            contrast=float(augment["contrast"]),
            saturation=float(augment["saturation"]),
            hue=float(augment["hue"]),
        )

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        # Draw every random number up front, always the same count, so streams stay aligned.
        flip, scale_u = rng.random(2)
        low, high = self.scale_range
        scale = low + (high - low) * scale_u
        if flip < self.hflip_prob:
            sample = hflip(sample)
        if abs(scale - 1.0) > 1e-6:
            sample = rescale(sample, float(scale))
        image = color_jitter(sample.image, rng, self.brightness, self.contrast, self.saturation, self.hue)
        return dataclasses.replace(sample, image=image)
