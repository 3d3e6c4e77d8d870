"""Per-apple ground truth from the ray cast: masks, 3D centre and size, occluders, picking point.

The pickability rule is the segmentation paper's (section 2.2), computed here from the *true*
visible mask, independently of :mod:`pomona.localize` (which applies it to predicted masks).
"""

from __future__ import annotations

import contextlib
from typing import Any, Dict, List, Tuple

import cv2
import numpy as np

from pomona.camera import Intrinsics
from pomona.data.synthetic.render import HEDGE, Geometry, intersect_ellipsoids
from pomona.data.synthetic.scene import BRANCH, DISTRACTOR_KINDS, VARIETIES, Scene

__all__ = ["paper_pickable", "apple_truths", "distractor_truths", "OCCLUDER_TYPES"]

#: Names of what can hide an apple (``distractor``: a round look-alike that is not an apple).
OCCLUDER_TYPES = ("leaf", "branch", "wire", "fruit", "distractor")


def paper_pickable(mask: np.ndarray, iou_threshold: float = 0.5, offset: Tuple[int, int] = (0, 0)) -> Dict[str, Any]:
    """The segmentation paper's rule on one visible mask.

    The minimum enclosing circle of the mask's pixel centres (``cv2.minEnclosingCircle`` on their
    convex hull) must overlap the mask with IoU >= ``iou_threshold``, and the pixel under the
    circle's centre must belong to the mask. The circle's area is counted in whole pixels
    (pixel centres inside the circle) and is not clipped at the image border, so an apple cut by
    the border counts as occluded.

    Args:
        mask: ``bool[H, W]``, or a crop holding all of the mask's pixels.
        iou_threshold: 0.5 in the paper.
        offset: ``(u0, v0)`` of the crop in the image (added to the circle's centre).

    Returns:
        ``{"pickable": bool, "circle": [u, v, r] | None, "iou": float, "centre_on_mask": bool}``.
    """
    mask = np.asarray(mask, bool)
    points = cv2.findNonZero(mask.astype(np.uint8))
    if points is None:
        return {"pickable": False, "circle": None, "iou": 0.0, "centre_on_mask": False}
    (cu, cv), radius = cv2.minEnclosingCircle(cv2.convexHull(points))
    u0, v0 = int(np.floor(cu - radius)), int(np.floor(cv - radius))
    u1, v1 = int(np.ceil(cu + radius)), int(np.ceil(cv + radius))
    uu, vv = np.meshgrid(np.arange(u0, u1 + 1), np.arange(v0, v1 + 1))
    in_circle = (uu - cu) ** 2 + (vv - cv) ** 2 <= radius * radius + 1e-6
    h, w = mask.shape
    inside_image = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
    on_mask = np.zeros_like(in_circle)
    on_mask[inside_image] = mask[vv[inside_image], uu[inside_image]]
    intersection = int((in_circle & on_mask).sum())
    union = int(mask.sum()) + int(in_circle.sum()) - intersection
    iou = intersection / union if union else 0.0
    pu, pv = int(np.floor(cu + 0.5)), int(np.floor(cv + 0.5))  # the pixel holding the centre
    centre_on_mask = bool(0 <= pu < w and 0 <= pv < h and mask[pv, pu])
    return {
        "pickable": bool(iou >= iou_threshold and centre_on_mask),
        "circle": [float(cu) + offset[0], float(cv) + offset[1], float(radius)],
        "iou": float(iou),
        "centre_on_mask": centre_on_mask,
    }


@contextlib.contextmanager
def _sparse_allocation():
    """Allocate without numpy's transparent-hugepage advice while inside.

    The full-size masks are zero except in each apple's rectangle; with huge pages every touched
    2 MiB page is zeroed in full (about 10x slower at 1920x1080). Uses a private numpy switch when
    it exists and does nothing otherwise.
    """
    setter = getattr(getattr(np, "_core", np).multiarray, "_set_madvise_hugepage", None)
    if setter is None:
        yield
        return
    previous = setter(False)
    try:
        yield
    finally:
        setter(previous)


def _occluder_name(scene: Scene, geometry: Geometry, object_id: np.ndarray) -> np.ndarray:
    """Object ids -> index into :data:`OCCLUDER_TYPES` (-1 for none of them)."""
    out = np.full(object_id.shape, -1, np.int64)
    out[object_id <= HEDGE] = 0  # the next row's foliage wall is leaves too
    out[(object_id >= 0) & (object_id < geometry.leaf_base)] = 3
    out[(object_id >= geometry.leaf_base) & (object_id < geometry.capsule_base)] = 0
    caps = (object_id >= geometry.capsule_base) & (object_id < geometry.distractor_base)
    kind = scene.capsules.kind[object_id[caps] - geometry.capsule_base]
    out[caps] = np.where(kind == BRANCH, 1, 2)
    out[object_id >= geometry.distractor_base] = 4
    return out


def _r(x: Any, nd: int = 7):
    """Round floats (and nested lists of them) for compact, stable JSON."""
    if isinstance(x, (list, tuple, np.ndarray)):
        return [_r(v, nd) for v in x]
    return round(float(x), nd)


def _picking_point(scene: Scene, index: int, intrinsics: Intrinsics) -> Tuple[np.ndarray, np.ndarray]:
    """The first surface point on the ray through the fruit centre, and that ray's pixel."""
    ap = scene.apples
    centre = ap.centres[index].astype(np.float64)
    direction = centre / centre[2]
    t = intersect_ellipsoids(np.array([direction[0]], np.float32), np.array([direction[1]], np.float32),
                             ap.centres[index:index + 1], ap.world_to_local[index:index + 1])[0]
    return direction * float(t), intrinsics.project(centre)


def apple_truths(scene: Scene, geometry: Geometry, intrinsics: Intrinsics
                 ) -> Tuple[np.ndarray, np.ndarray, List[Dict[str, Any]]]:
    """Truth of every apple with at least one visible pixel.

    Returns:
        ``bool[N, H, W]`` visible masks, ``float32[N, 4]`` their tight ``x1 y1 x2 y2`` boxes (pixel
        edges, as :func:`pomona.ops.masks.masks_to_boxes`) and one JSON-able attribute dict per apple
        (plus the amodal mask as ``bool[H, W]`` under ``amodal_mask``). Full-size masks are
        allocated zeroed and written only inside each apple's rectangle, so their cost follows the
        fruit, not the image size.
    """
    h, w = geometry.depth.shape
    ap = scene.apples
    shown = []
    for i in range(len(ap)):
        if geometry.apple_amodal[i] is None:
            continue
        u0, v0, u1, v1 = (int(x) for x in geometry.apple_rects[i])
        if (geometry.object_id[v0:v1 + 1, u0:u1 + 1] == i).any():
            shown.append(i)
    with _sparse_allocation():
        visible_masks = np.zeros((len(shown), h, w), bool)
        amodal_masks = np.zeros((len(shown), h, w), bool)
    boxes = np.zeros((len(shown), 4), np.float32)
    records: List[Dict[str, Any]] = []
    for k, i in enumerate(shown):
        amodal = geometry.apple_amodal[i]
        u0, v0, u1, v1 = (int(x) for x in geometry.apple_rects[i])
        ids = geometry.object_id[v0:v1 + 1, u0:u1 + 1]
        visible = ids == i
        visible_masks[k, v0:v1 + 1, u0:u1 + 1] = visible
        amodal_masks[k, v0:v1 + 1, u0:u1 + 1] = amodal
        rows, cols = np.flatnonzero(visible.any(1)), np.flatnonzero(visible.any(0))
        boxes[k] = (u0 + cols[0], v0 + rows[0], u0 + cols[-1] + 1, v0 + rows[-1] + 1)
        records.append(_record(scene, geometry, intrinsics, i, visible, amodal, (u0, v0, u1, v1), amodal_masks[k]))
    return visible_masks, boxes, records


def _record(scene: Scene, geometry: Geometry, intrinsics: Intrinsics, i: int, visible: np.ndarray,
            amodal: np.ndarray, rect: Tuple[int, int, int, int], full_amodal: np.ndarray) -> Dict[str, Any]:
    """The attribute dict of apple ``i`` from its visible and amodal crops."""
    h, w = geometry.depth.shape
    ap = scene.apples
    u0, v0, u1, v1 = rect
    ids = geometry.object_id[v0:v1 + 1, u0:u1 + 1]
    visible_area, amodal_area = int(visible.sum()), int(amodal.sum())
    kinds = _occluder_name(scene, geometry, ids[amodal & ~visible])
    counts = np.bincount(kinds[kinds >= 0], minlength=len(OCCLUDER_TYPES))
    point, pixel = _picking_point(scene, i, intrinsics)
    pu, pv = int(np.floor(pixel[0] + 0.5)), int(np.floor(pixel[1] + 0.5))
    point_visible = bool(0 <= pu < w and 0 <= pv < h and geometry.object_id[pv, pu] == i)
    rule = paper_pickable(visible, offset=(u0, v0))
    truncated = bool((u0 == 0 and amodal[:, 0].any()) or (v0 == 0 and amodal[0].any())
                     or (u1 == w - 1 and amodal[:, -1].any()) or (v1 == h - 1 and amodal[-1].any()))
    semi = ap.semi_axes[i]
    return {
        "apple_index": i,
        "background_row": bool(ap.background_row[i]),
        "variety": VARIETIES[int(ap.variety[i])],
        "centre_m": _r(ap.centres[i]),
        "radius_m": _r(float(np.mean(semi))),
        "semi_axes_m": _r(semi),
        "axes": _r(ap.rotations[i]),
        "diameter_mm": _r(2000.0 * float(np.mean(semi)), 2),
        "visible_area": visible_area,
        "amodal_area": amodal_area,
        "visible_fraction": _r(visible_area / amodal_area),
        "truncated": truncated,
        "occluder_types": [OCCLUDER_TYPES[k] for k in range(len(OCCLUDER_TYPES)) if counts[k]],
        "occluder_pixels": {OCCLUDER_TYPES[k]: int(counts[k]) for k in range(len(OCCLUDER_TYPES)) if counts[k]},
        "picking_point_m": _r(point),
        "picking_point_px": [float(pixel[0]), float(pixel[1])],
        "picking_point_visible": point_visible,
        "pickable": rule["pickable"],
        "enclosing_circle": None if rule["circle"] is None else _r(rule["circle"], 3),
        "circle_iou": _r(rule["iou"], 4),
        "amodal_mask": full_amodal,
    }


def distractor_truths(scene: Scene, geometry: Geometry) -> Tuple[np.ndarray, List[Dict[str, Any]]]:
    """Where the look-alikes (hard negatives, never instances) are seen.

    Returns:
        ``bool[H, W]`` pixels showing a look-alike, and one JSON-able record per look-alike:
        ``kind`` (:data:`~pomona.data.synthetic.scene.DISTRACTOR_KINDS`), ``centre_m``,
        ``semi_axes_m``, ``axes`` (as for apples) and ``visible_area`` (pixels).
    """
    ds = scene.distractors
    ids = geometry.object_id
    shown = ids >= geometry.distractor_base
    counts = np.bincount(ids[shown] - geometry.distractor_base, minlength=len(ds))
    records = [{"kind": DISTRACTOR_KINDS[int(ds.kind[i])], "centre_m": _r(ds.centres[i]),
                "semi_axes_m": _r(ds.semi_axes[i]), "axes": _r(ds.rotations[i]), "visible_area": int(counts[i])}
               for i in range(len(ds))]
    return shown, records
