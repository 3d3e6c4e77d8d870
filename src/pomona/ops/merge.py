"""Masks that cover several fruit: evidence from shape and depth, and the split into one part per fruit.

A segmenter often returns one mask for a cluster of touching apples. Two kinds of evidence:

- **shape** (:func:`split_by_shape`): the distance transform of a single round fruit has one
  maximum; touching fruit give one maximum per fruit with a *neck* between them (the distance
  transform along the segment joining two maxima dips well below both). The mask is split by the
  power diagram of the discs found (pixel -> the disc ``k`` minimising ``|p - c_k|^2 - r_k^2``, the
  circle-packing partition).
- **depth** (:func:`split_by_depth`): one fruit's visible surface spans less than its radius in
  depth; a mask whose valid depth falls in two well-separated layers (Otsu split, separation
  ``eta >= 0.85``, median gap at least ``min_gap_m``) covers two objects one behind the other.
  Each layer must form one coherent region, and every mask pixel goes to the nearest layer.

Either split is accepted only when every part is itself fruit-shaped: its IoU with its own minimum
enclosing circle reaches ``min_part_iou`` and it holds at least ``min_fraction`` of the mask. That
rejects the crescent of background depth that a colour/depth registration offset leaves along one
side of a real time-of-flight mask, and the notches a leaf cuts into one fruit.

Both functions take a mask window (``bool[h, w]``) and return ``None`` (no evidence of several
fruit) or a list of part masks of the same shape, largest first.
"""

from __future__ import annotations

from typing import List, Optional

import cv2
import numpy as np

from pomona.ops.geometry import disc_pixel_count, min_enclosing_circle, squared_distance_grid

__all__ = ["split_by_shape", "split_by_depth", "part_circle_iou"]


def _u8(mask: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(mask).astype(np.uint8)


def part_circle_iou(part: np.ndarray) -> float:
    """IoU of ``part`` with its own minimum enclosing circle (1 for a disc, 0.5 for two touching ones)."""
    circle = min_enclosing_circle(part)
    if circle is None:
        return 0.0
    h, w = part.shape
    disc = squared_distance_grid(h, w, circle.u, circle.v) <= circle.radius**2 + 1e-4 * max(circle.radius, 1.0)
    inter = int(np.count_nonzero(part & disc))
    union = disc_pixel_count(circle) + int(np.count_nonzero(part)) - inter
    return inter / union if union > 0 else 0.0


def _accept(parts: List[np.ndarray], area: int, min_fraction: float, min_part_iou: float) -> Optional[List[np.ndarray]]:
    parts = [p for p in parts if p.any()]
    if len(parts) < 2:
        return None
    for part in parts:
        if np.count_nonzero(part) < min_fraction * area or part_circle_iou(part) < min_part_iou:
            return None
    return sorted(parts, key=lambda p: -int(np.count_nonzero(p)))


def split_by_shape(
    mask: np.ndarray,
    min_peak_ratio: float = 0.45,
    neck_ratio: float = 0.8,
    min_part_iou: float = 0.6,
    min_fraction: float = 0.12,
    min_radius_px: float = 3.0,
) -> Optional[List[np.ndarray]]:
    """Split ``mask`` at the necks between touching round parts (see the module docstring).

    Args:
        min_peak_ratio: distance-transform maxima below this fraction of the largest are ignored.
        neck_ratio: two maxima are separate fruit when the distance transform on the segment
            between them drops below this fraction of the smaller one.
        min_part_iou, min_fraction: every part must pass these (see the module docstring).
        min_radius_px: masks thinner than this are not examined.
    """
    mask = np.asarray(mask, bool)
    area = int(np.count_nonzero(mask))
    if area == 0:
        return None
    padded = np.pad(_u8(mask), 1)  # the window border is background for the distance transform
    dist = cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]
    top = float(dist.max())
    if top < min_radius_px:
        return None
    size = 2 * max(1, int(0.35 * top)) + 1
    dilated = cv2.dilate(dist, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size)))
    candidates = (dist >= dilated - 1e-4) & (dist >= min_peak_ratio * top)
    count, labels = cv2.connectedComponents(_u8(candidates), connectivity=8)
    peaks = []
    for k in range(1, count):
        vs, us = np.nonzero(labels == k)
        best = int(np.argmax(dist[vs, us]))
        peaks.append((float(dist[vs[best], us[best]]), float(us[best]), float(vs[best])))
    peaks.sort(reverse=True)
    kept: List[tuple] = []
    for r, u, v in peaks:  # one peak per fruit: drop maxima inside a stronger one's disc or joined without a neck
        if all(np.hypot(u - u2, v - v2) > max(r, r2) and _has_neck(dist, (u, v), (u2, v2), neck_ratio * min(r, r2))
               for r2, u2, v2 in kept):
            kept.append((r, u, v))
    if len(kept) < 2:
        return None
    h, w = mask.shape
    power = np.stack([squared_distance_grid(h, w, u, v) - np.float32(r * r) for r, u, v in kept])
    owner = np.argmin(power, axis=0)
    return _accept([mask & (owner == k) for k in range(len(kept))], area, min_fraction, min_part_iou)


def _has_neck(dist: np.ndarray, a, b, below: float) -> bool:
    steps = max(2, int(np.ceil(np.hypot(b[0] - a[0], b[1] - a[1]))) + 1)
    us = np.linspace(a[0], b[0], steps)
    vs = np.linspace(a[1], b[1], steps)
    values = dist[np.round(vs).astype(np.int64), np.round(us).astype(np.int64)]
    return bool(values.min() < below)


def split_by_depth(
    mask: np.ndarray,
    depth: np.ndarray,
    min_gap_m: float = 0.04,
    min_separation: float = 0.85,
    min_part_iou: float = 0.55,
    min_fraction: float = 0.2,
    min_readings: int = 30,
) -> Optional[List[np.ndarray]]:
    """Split ``mask`` into the two depth layers it covers, if there are two (see the module docstring).

    Args:
        depth: ``float[h, w]`` metres of the same window, 0 = no reading.
        min_gap_m: least difference of the two layers' median depths.
        min_separation: least Otsu separation ``eta`` (between-class / total variance) of the split:
            0.75 for a uniform spread (one sloped surface), near 1 for two layers.
        min_readings: fewer valid readings in the mask give no evidence.
    """
    mask = np.asarray(mask, bool)
    valid = mask & (depth > 0) & np.isfinite(depth)
    values = depth[valid].astype(np.float64)
    if values.size < min_readings:
        return None
    order = np.sort(values)
    n = order.size
    k = np.arange(1, n)  # split after k values
    csum = np.cumsum(order)
    mean_lo = csum[:-1] / k
    mean_hi = (csum[-1] - csum[:-1]) / (n - k)
    between = (k / n) * (1 - k / n) * (mean_hi - mean_lo) ** 2
    total = float(order.var())
    if total <= 0:
        return None
    best = int(np.argmax(between))
    if between[best] / total < min_separation:
        return None
    threshold = 0.5 * (order[best] + order[best + 1])
    near_values, far_values = order[: best + 1], order[best + 1 :]
    if np.median(far_values) - np.median(near_values) < min_gap_m:
        return None
    layers = [valid & (depth <= threshold), valid & (depth > threshold)]
    area = int(np.count_nonzero(mask))
    for layer in layers:  # each layer one coherent region (not scattered flying pixels)
        closed = cv2.morphologyEx(_u8(layer), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
        count, labels, stats, _ = cv2.connectedComponentsWithStats(closed, connectivity=8)
        if count < 2 or stats[1:, cv2.CC_STAT_AREA].max() < 0.6 * np.count_nonzero(closed):
            return None
    # every mask pixel (with or without depth) joins the nearest layer
    distances = [cv2.distanceTransform(_u8(~layer), cv2.DIST_L2, 3) for layer in layers]
    nearer = distances[0] <= distances[1]
    return _accept([mask & nearer, mask & ~nearer], area, min_fraction, min_part_iou)
