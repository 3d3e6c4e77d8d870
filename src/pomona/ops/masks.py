"""Mask conversions on numpy arrays (boxes, COCO RLE, polygons), built on pycocotools."""

from __future__ import annotations

from typing import Any, Dict, List, Sequence

import numpy as np
from pycocotools import mask as mask_utils

__all__ = ["mask_to_rle", "rle_to_mask", "masks_to_boxes", "polygons_to_mask", "mask_area"]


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
    return np.asarray(masks, bool).reshape(len(masks), -1).sum(axis=1).astype(np.int64)
