"""Mask conversions on numpy arrays (boxes, COCO RLE, polygons), built on pycocotools."""

from __future__ import annotations

from typing import Any, Dict, List, Sequence

import numpy as np
from pycocotools import mask as mask_utils

__all__ = [
    "mask_to_rle",
    "rle_to_mask",
    "masks_to_boxes",
    "polygons_to_mask",
    "mask_area",
    "ellipse_masks_from_boxes",
    "rle_counts_total",
]


def mask_to_rle(mask: np.ndarray) -> Dict[str, Any]:
    """``bool[H, W]`` -> COCO compressed RLE with ``counts`` as a str (JSON-ready)."""
    rle = mask_utils.encode(np.asfortranarray(np.asarray(mask, dtype=np.uint8)))
    rle["counts"] = rle["counts"].decode("ascii")
    return rle


def rle_to_mask(rle: Dict[str, Any], height: int | None = None, width: int | None = None) -> np.ndarray:
    """COCO RLE (compressed or uncompressed) -> ``bool[H, W]``."""
    if isinstance(rle.get("counts"), list):
        h, w = rle.get("size", (height, width))
        rle = mask_utils.frPyObjects(rle, h, w)
    elif isinstance(rle.get("counts"), str):
        rle = {"size": rle["size"], "counts": rle["counts"].encode("ascii")}
    return mask_utils.decode(rle).astype(bool)


def polygons_to_mask(polygons: Sequence[Sequence[float]], height: int, width: int) -> np.ndarray:
    """COCO polygons (lists of ``x0 y0 x1 y1 ...``) -> ``bool[H, W]``."""
    polygons = [list(map(float, p)) for p in polygons if len(p) >= 6]
    if not polygons:
        return np.zeros((height, width), bool)
    rles = mask_utils.frPyObjects(polygons, height, width)
    return mask_utils.decode(mask_utils.merge(rles)).astype(bool)


def masks_to_boxes(masks: np.ndarray) -> np.ndarray:
    """``bool[N, H, W]`` -> ``float32[N, 4]`` tight ``x1 y1 x2 y2`` boxes (pixel edges, so a
    one-pixel mask at (u, v) gives ``u, v, u+1, v+1``); empty masks give all zeros."""
    masks = np.asarray(masks, bool)
    n = masks.shape[0]
    boxes = np.zeros((n, 4), np.float32)
    if n == 0:
        return boxes
    rows = masks.any(axis=2)
    cols = masks.any(axis=1)
    for i in range(n):
        ys = np.flatnonzero(rows[i])
        xs = np.flatnonzero(cols[i])
        if len(xs):
            boxes[i] = (xs[0], ys[0], xs[-1] + 1, ys[-1] + 1)
    return boxes


def mask_area(masks: np.ndarray) -> np.ndarray:
    """``bool[N, H, W]`` -> ``int64[N]`` pixel counts."""
    return np.asarray(masks, bool).sum(axis=(1, 2)).astype(np.int64)


def ellipse_masks_from_boxes(boxes: np.ndarray, height: int, width: int) -> np.ndarray:
    """The ellipse inscribed in each box, as masks.

    A pixel belongs to the mask when its centre ``(u + 0.5, v + 0.5)`` lies inside the ellipse
    with the box's centre and half-axes ``w / 2``, ``h / 2``; so every mask lies inside its box
    and its area tends to ``pi / 4 * w * h`` (apples are round, so this is a fair mask for box labels).

    Args:
        boxes: ``float[N, 4]`` ``x1 y1 x2 y2`` in pixels.
        height, width: size of the image.
    Returns:
        ``bool[N, height, width]``.
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    masks = np.zeros((len(boxes), height, width), bool)
    for i, (x1, y1, x2, y2) in enumerate(boxes):
        a, b = (x2 - x1) / 2.0, (y2 - y1) / 2.0
        if a <= 0 or b <= 0:
            continue
        # Only the pixels whose centres can be inside the box are evaluated.
        u0, u1 = max(int(np.floor(x1)), 0), min(int(np.ceil(x2)), width)
        v0, v1 = max(int(np.floor(y1)), 0), min(int(np.ceil(y2)), height)
        if u1 <= u0 or v1 <= v0:
            continue
        u = (np.arange(u0, u1) + 0.5 - (x1 + a)) / a
        v = (np.arange(v0, v1) + 0.5 - (y1 + b)) / b
        masks[i, v0:v1, u0:u1] = (v[:, None] ** 2 + u[None, :] ** 2) <= 1.0
    return masks


def rle_counts_total(counts: Any) -> int:
    """Sum of the run lengths of a COCO RLE ``counts`` (list of ints, or the compressed str/bytes).

    ``pycocotools`` decodes without bounds checks, so a corrupt RLE whose runs do not add up to
    ``height * width`` must be rejected before decoding; this gives the number to compare.
    Raises ``ValueError`` on a malformed compressed string.
    """
    if isinstance(counts, (list, tuple)):
        total = 0
        for c in counts:
            if isinstance(c, bool) or not isinstance(c, (int, np.integer)) or c < 0:
                raise ValueError(f"run length {c!r} is not a non-negative integer")
            total += int(c)
        return total
    data = counts.encode("ascii") if isinstance(counts, str) else bytes(counts)
    # The LEB128-like code of pycocotools' rleFrString: 5 bits per char, offset 48, runs after the
    # second are stored as differences to the run two places back.
    runs: List[int] = []
    p = 0
    while p < len(data):
        x, k, more = 0, 0, True
        while more:
            if p >= len(data):
                raise ValueError("compressed RLE ends inside a number")
            c = data[p] - 48
            if c < 0 or c > 63:
                raise ValueError(f"byte {data[p]!r} is outside the compressed RLE alphabet")
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(runs) > 2:
            x += runs[-2]
        if x < 0:
            raise ValueError("negative run length")
        runs.append(x)
    return int(sum(runs))
