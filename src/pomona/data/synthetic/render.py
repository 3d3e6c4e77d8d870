"""Vectorised ray casting of a :class:`~pomona.data.synthetic.scene.Scene`.

Every pixel's ray leaves the camera centre with direction ``(x_n, y_n, 1)`` (the normalised image
coordinates from :meth:`Intrinsics.deproject` at ``z = 1``), so the ray parameter of a hit *is*
its depth along the optical axis. Objects are culled to the pixel rectangle their bounding box
projects to; all objects of one kind are intersected at once over a flat list of (object, pixel)
fragments, and the nearest fragment per pixel wins (``np.minimum.at`` as the z-buffer).
"""

from __future__ import annotations

import dataclasses
from typing import List, Tuple

import numpy as np

from pomona.camera import Intrinsics
from pomona.data.synthetic.scene import Scene

__all__ = [
    "SKY",
    "GROUND",
    "HEDGE",
    "RayTable",
    "pixel_rays",
    "bounding_rects",
    "rect_fragments",
    "quad_fragments",
    "intersect_ellipsoids",
    "intersect_leaves",
    "leaf_planes",
    "leaf_outline",
    "intersect_capsules",
    "Geometry",
    "cast_scene",
]

#: Background ids in :attr:`Geometry.object_id` (objects have ids >= 0).
SKY, GROUND, HEDGE = -1, -2, -3  # hedge k has id HEDGE - k

_NEAR = 0.05  # nothing is rendered nearer than this (m)
_FAR_ROW_MIN_Z = 1.5  # next-row objects lie beyond this (m); see sample_scene


@dataclasses.dataclass(frozen=True)
class RayTable:
    """``float32[H*W]`` normalised image coordinates of every pixel (row-major)."""

    x: np.ndarray
    y: np.ndarray
    width: int
    height: int


def pixel_rays(intrinsics: Intrinsics) -> RayTable:
    """Per-pixel ray directions ``(x, y, 1)`` for pixel centres (distortion handled by ``deproject``)."""
    w, h = intrinsics.width, intrinsics.height
    if intrinsics.model == "none":
        xs = ((np.arange(w) - intrinsics.cx) / intrinsics.fx).astype(np.float32)
        ys = ((np.arange(h) - intrinsics.cy) / intrinsics.fy).astype(np.float32)
        x = np.broadcast_to(xs[None, :], (h, w)).ravel()
        y = np.broadcast_to(ys[:, None], (h, w)).ravel()
    else:
        u, v = np.meshgrid(np.arange(w), np.arange(h))
        xyz = intrinsics.deproject(u, v, 1.0)
        x, y = xyz[..., 0].astype(np.float32).ravel(), xyz[..., 1].astype(np.float32).ravel()
    return RayTable(np.ascontiguousarray(x), np.ascontiguousarray(y), w, h)


def bounding_rects(lo: np.ndarray, hi: np.ndarray, intrinsics: Intrinsics, pad: int = 1,
                   corners: np.ndarray | None = None) -> Tuple[np.ndarray, np.ndarray]:
    """Pixel rectangles covering the projection of axis-aligned boxes.

    Args:
        lo, hi: ``float[N, 3]`` box corners in the camera frame.
        intrinsics: the camera.
        pad: pixels added on each side (rounding; distortion bends box edges slightly).
        corners: optional ``float[N, K, 3]`` points whose convex hull holds each object (tighter
            than the box's 8 corners, e.g. a planar rectangle's 4); ``lo``/``hi`` must bound them.

    Returns:
        ``int64[N, 4]`` inclusive ``u0, v0, u1, v1`` clipped to the image, and ``bool[N]`` for
        boxes that are in front of the camera and overlap the image.
    """
    n = len(lo)
    if n == 0:
        return np.zeros((0, 4), np.int64), np.zeros(0, bool)
    if corners is None:
        pick = np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"), -1).reshape(8, 3).astype(bool)
        pts = np.where(pick[None], hi[:, None, :], lo[:, None, :])  # [N, 8, 3]
    else:
        pts = np.array(corners, np.float64)
    in_front = lo[:, 2] > _NEAR
    pts[..., 2] = np.maximum(pts[..., 2], _NEAR)
    uv = intrinsics.project(pts)
    umin, vmin, umax, vmax = uv[..., 0].min(1), uv[..., 1].min(1), uv[..., 0].max(1), uv[..., 1].max(1)
    if intrinsics.model != "none":
        # Lens distortion bends the box's edges: grow the rectangle by 5 % and 3 px (mild distortion).
        grow_u, grow_v = 0.05 * (umax - umin) + 3, 0.05 * (vmax - vmin) + 3
        umin, umax, vmin, vmax = umin - grow_u, umax + grow_u, vmin - grow_v, vmax + grow_v
    umin, vmin = np.floor(umin) - pad, np.floor(vmin) - pad
    umax, vmax = np.ceil(umax) + pad, np.ceil(vmax) + pad
    w, h = intrinsics.width, intrinsics.height
    valid = in_front & (umax >= 0) & (vmax >= 0) & (umin <= w - 1) & (vmin <= h - 1)
    rects = np.stack([np.clip(umin, 0, w - 1), np.clip(vmin, 0, h - 1), np.clip(umax, 0, w - 1),
                      np.clip(vmax, 0, h - 1)], 1)
    rects = np.where(valid[:, None], rects, 0).astype(np.int64)
    return rects, valid


def rect_fragments(rects: np.ndarray, valid: np.ndarray, width: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All (object, pixel) pairs inside the rectangles, in row-major order per rectangle.

    Returns:
        ``obj int32[F]``, ``pix int32[F]`` (flat pixel index) and ``start int64[N + 1]`` so that
        fragments ``start[i]:start[i+1]`` are rectangle i (reshape to ``(v1-v0+1, u1-u0+1)``).
    """
    widths = np.where(valid, rects[:, 2] - rects[:, 0] + 1, 0).astype(np.int32)
    heights = np.where(valid, rects[:, 3] - rects[:, 1] + 1, 0).astype(np.int32)
    counts = widths * heights
    start = np.concatenate([[0], np.cumsum(counts, dtype=np.int64)])
    total = int(start[-1])
    obj = np.repeat(np.arange(len(rects), dtype=np.int32), counts)
    local = np.arange(total, dtype=np.int32) - np.repeat(start[:-1].astype(np.int32), counts)
    row_w = np.repeat(widths, counts)
    ly = local // row_w
    lx = local - ly * row_w
    base = (rects[:, 1] * width + rects[:, 0]).astype(np.int32)
    pix = np.repeat(base, counts) + ly * np.int32(width) + lx
    return obj, pix, start


def intersect_ellipsoids(dx: np.ndarray, dy: np.ndarray, centres: np.ndarray, world_to_local: np.ndarray) -> np.ndarray:
    """First hit of rays ``(dx, dy, 1)`` from the origin with ellipsoids.

    Args:
        dx, dy: ``float32[F]`` ray directions.
        centres: ``float32[F, 3]`` ellipsoid centre per ray.
        world_to_local: ``float32[F, 3, 3]`` M with ``|M (p - c)| = 1`` on the surface.

    Returns:
        ``float32[F]`` depth z of the first hit, ``inf`` where the ray misses.
    """
    m = np.asarray(world_to_local, np.float64)
    origin = -np.einsum("nij,nj->ni", m, np.asarray(centres, np.float64))  # the camera in the unit-sphere frame
    return _ellipsoid_hits(np.asarray(dx, np.float64), np.asarray(dy, np.float64), origin, m)


def _ellipsoid_hits(dx, dy, origin, m) -> np.ndarray:
    """Ray ``o' + t M d`` against the unit sphere; ``origin`` = ``-M c`` per ray."""
    ox, oy, oz = origin[:, 0], origin[:, 1], origin[:, 2]
    ddx = m[:, 0, 0] * dx + m[:, 0, 1] * dy + m[:, 0, 2]
    ddy = m[:, 1, 0] * dx + m[:, 1, 1] * dy + m[:, 1, 2]
    ddz = m[:, 2, 0] * dx + m[:, 2, 1] * dy + m[:, 2, 2]
    a = ddx * ddx + ddy * ddy + ddz * ddz
    b = ox * ddx + oy * ddy + oz * ddz
    c = ox * ox + oy * oy + oz * oz - 1.0
    disc = b * b - a * c
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / a
    return np.where((disc >= 0) & (t > _NEAR), t, np.inf).astype(np.float32)


def leaf_outline(s: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Inside test of the leaf outline in local coordinates (``s`` base -1 -> tip +1, ``w`` across).

    A lens whose widest part sits towards the base, pointed at the tip.
    """
    profile = (1.0 - s * s) * (1.0 - 0.3 * s) * 1.12
    return (np.abs(s) <= 1.0) & (np.abs(w) <= profile)


def leaf_planes(centres: np.ndarray, axis_length: np.ndarray, axis_width: np.ndarray, half_length: np.ndarray,
                half_width: np.ndarray) -> np.ndarray:
    """Per-leaf constants ``float32[11, N]`` for :func:`intersect_leaves`: normal (3), n.c, scaled
    length axis (3), its offset, scaled width axis (3)... (rows, so each gathers contiguously)."""
    normal = np.cross(axis_length, axis_width)
    length = axis_length / half_length[:, None]
    width = axis_width / half_width[:, None]
    rows = [normal[:, 0], normal[:, 1], normal[:, 2], (normal * centres).sum(1),
            length[:, 0], length[:, 1], length[:, 2], (length * centres).sum(1),
            width[:, 0], width[:, 1], width[:, 2], (width * centres).sum(1)]
    return np.ascontiguousarray(np.stack(rows), dtype=np.float32)


def intersect_leaves(dx: np.ndarray, dy: np.ndarray, planes: np.ndarray, counts: np.ndarray
                     ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hits of rays ``(dx, dy, 1)`` with planar leaves.

    Args:
        dx, dy: ``float32[F]``.
        planes: :func:`leaf_planes` of all leaves.
        counts: ``int[N]`` consecutive rays per leaf (``F = counts.sum()``), as from :func:`rect_fragments`.

    Returns:
        ``float32[F]`` depth (``inf`` = miss) and the local coordinates ``s``, ``w`` of the hit
        (normalised by the half length / width).
    """
    p = [np.repeat(row, counts) for row in planes]  # rays come in runs per leaf: repeat beats gather
    denom = p[0] * dx + p[1] * dy + p[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = p[3] / denom
        s = t * (p[4] * dx + p[5] * dy + p[6]) - p[7]
        w = t * (p[8] * dx + p[9] * dy + p[10]) - p[11]
        hit = leaf_outline(s, w) & (t > _NEAR) & (t < 1e4)
    return np.where(hit, t, np.inf).astype(np.float32), s, w


def intersect_capsules(
    dx: np.ndarray, dy: np.ndarray, start: np.ndarray, end: np.ndarray, radius: np.ndarray
) -> np.ndarray:
    """First hit of rays ``(dx, dy, 1)`` with capsules (segment ``start``-``end`` swept by ``radius``).

    Args are per ray (``[F, 3]`` and ``[F]``). Returns ``float32[F]`` depth, ``inf`` where the ray misses.
    """
    ba = end - start
    consts = np.stack([ba[:, 0], ba[:, 1], ba[:, 2], start[:, 0], start[:, 1], start[:, 2], end[:, 0], end[:, 1],
                       end[:, 2], (ba * ba).sum(1), -(ba * start).sum(1), (start * start).sum(1), radius * radius])
    return _capsule_hits(dx, dy, consts)


def capsule_constants(start: np.ndarray, end: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Per-capsule constants ``float32[13, N]`` for the batched intersection."""
    ba = end - start
    return np.ascontiguousarray(np.stack([ba[:, 0], ba[:, 1], ba[:, 2], start[:, 0], start[:, 1], start[:, 2],
                                          end[:, 0], end[:, 1], end[:, 2], (ba * ba).sum(1), -(ba * start).sum(1),
                                          (start * start).sum(1), radius * radius]), dtype=np.float32)


def _capsule_hits(dx: np.ndarray, dy: np.ndarray, k) -> np.ndarray:
    bax, bay, baz, sx, sy, sz, ex, ey, ez, baba, baoa, oaoa, r2 = k
    bard = bax * dx + bay * dy + baz
    rdoa = -(sx * dx + sy * dy + sz)  # oa = -start: the camera is the origin
    rdrd = dx * dx + dy * dy + 1.0
    # Infinite cylinder: |oa + t d|^2 - (ba.(oa + t d))^2 / |ba|^2 = r^2, multiplied by |ba|^2.
    a = baba * rdrd - bard * bard
    b = baba * rdoa - baoa * bard
    c = baba * oaoa - baoa * baoa - r2 * baba
    h = b * b - a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t_body = (-b - np.sqrt(h)) / a
        along = baoa + t_body * bard
        body = (h >= 0) & (along > 0) & (along < baba)
        # Otherwise the nearer end cap (a sphere) decides.
        at_start = along <= 0
        ocx, ocy, ocz = np.where(at_start, -sx, -ex), np.where(at_start, -sy, -ey), np.where(at_start, -sz, -ez)
        bc = dx * ocx + dy * ocy + ocz
        cc = ocx * ocx + ocy * ocy + ocz * ocz - r2
        hc = bc * bc - rdrd * cc
        t_cap = (-bc - np.sqrt(hc)) / rdrd
    t = np.where(body, t_body, np.where((h >= 0) & (hc >= 0), t_cap, np.inf))
    return np.where(t > _NEAR, t, np.inf).astype(np.float32)


# ---------------------------------------------------------------------------------------- z-buffer
@dataclasses.dataclass
class Geometry:
    """What the rays hit.

    Attributes:
        depth: ``float32[H, W]`` z of the nearest hit (``inf`` for sky).
        object_id: ``int32[H, W]``: apples ``0..Na-1``, leaves ``leaf_base..``, capsules
            ``capsule_base..``, look-alikes (:class:`~pomona.data.synthetic.scene.Distractors`)
            ``distractor_base..``; :data:`SKY`, :data:`GROUND`, ``HEDGE - k``.
        leaf_base, capsule_base, distractor_base: id offsets.
        apple_rects: ``int64[Na, 4]`` inclusive pixel rectangles (``apple_valid`` false = culled).
        apple_amodal: per apple ``bool[h, w]`` crop of the pixels its surface covers (``None`` if culled).
        leaf_local: ``float32[H, W, 2]`` leaf coordinates ``(s, w)`` where a leaf is visible.
    """

    depth: np.ndarray
    object_id: np.ndarray
    leaf_base: int
    capsule_base: int
    apple_rects: np.ndarray
    apple_valid: np.ndarray
    apple_amodal: List[np.ndarray | None]
    leaf_local: np.ndarray
    distractor_base: int


def _background(scene: Scene, rays: RayTable, hedge_visible, depth: np.ndarray, ids: np.ndarray) -> None:
    """Ground, foliage walls and sky behind the objects (``depth``/``ids`` updated in place).

    Foliage walls are tested only where no nearer object or ground was hit: their texture-driven
    outline is the costly part."""
    up, fwd = scene.up, scene.forward
    d_up = rays.x * up[0] + rays.y * up[1] + up[2]
    with np.errstate(divide="ignore"):
        ground = np.where(d_up < -1e-6, -scene.camera_height / d_up, np.inf).astype(np.float32)
    closer = ground < depth
    depth[closer] = ground[closer]
    ids[closer] = GROUND
    for k, hedge in enumerate(scene.hedges):
        idx = np.flatnonzero(depth > 0.7 * hedge.distance)  # a wall this far cannot win nearer pixels
        d_fwd = rays.x[idx] * fwd[0] + rays.y[idx] * fwd[1] + fwd[2]
        with np.errstate(divide="ignore"):
            t = np.where(d_fwd > 1e-6, hedge.distance / d_fwd, np.inf).astype(np.float32)
        keep = t < depth[idx]
        idx, t = idx[keep], t[keep]
        hit = hedge_visible(hedge, idx, t)
        depth[idx[hit]] = t[hit]
        ids[idx[hit]] = HEDGE - k


def _apple_fragments(apples, sel: np.ndarray, intrinsics: Intrinsics, rays: RayTable):
    """Hits of the apples ``sel`` (or of any ellipsoids with ``centres``, ``semi_axes`` and ``world_to_local``):
    (pix, t, ids, rects, valid, start, t_all) with ``t_all`` per fragment."""
    r = apples.semi_axes[sel].max(1)[:, None]
    centres = apples.centres[sel]
    rects, valid = bounding_rects(centres - r, centres + r, intrinsics)
    obj, pix, start = rect_fragments(rects, valid, intrinsics.width)
    # float64: silhouette pixels of far fruit are a near-cancellation in float32 (few fragments, cheap).
    m = apples.world_to_local[sel].astype(np.float64)
    origin = -np.einsum("nij,nj->ni", m, centres.astype(np.float64))
    counts = np.diff(start)
    t = _ellipsoid_hits(rays.x[pix].astype(np.float64), rays.y[pix].astype(np.float64),
                        np.repeat(origin, counts, axis=0), np.repeat(m, counts, axis=0))
    hit = np.isfinite(t)
    return pix[hit], t[hit], sel[obj[hit]], rects, valid, start, t


def _leaf_fragments(leaves, sel: np.ndarray, intrinsics: Intrinsics, rays: RayTable, spans: bool = True):
    """Hits of the leaves ``sel``: (pix, t, ids, s, w)."""
    # The outline lies strictly inside the leaf's planar rectangle (2 % longer, 5 % wider than the
    # outline's extent): its projected corners bound it tightly.
    centres = leaves.centres[sel]
    along = leaves.axis_length[sel] * leaves.half_length[sel, None] * 1.02
    across = leaves.axis_width[sel] * leaves.half_width[sel, None] * 1.18
    corners = np.stack([centres + sa * along + sw * across for sa, sw in ((-1, -1), (-1, 1), (1, 1), (1, -1))], 1)
    rects, valid = bounding_rects(corners.min(1), corners.max(1), intrinsics, corners=corners)
    if spans and intrinsics.model == "none":
        obj, pix, start = quad_fragments(intrinsics.project(corners), rects, valid, intrinsics.width)
    else:
        obj, pix, start = rect_fragments(rects, valid, intrinsics.width)
    planes = leaf_planes(centres, leaves.axis_length[sel], leaves.axis_width[sel], leaves.half_length[sel],
                         leaves.half_width[sel])
    t, s, lw = intersect_leaves(rays.x[pix], rays.y[pix], planes, np.diff(start))
    hit = np.isfinite(t)
    return pix[hit], t[hit], sel[obj[hit]], s[hit], lw[hit]


def quad_fragments(quads: np.ndarray, rects: np.ndarray, valid: np.ndarray, width: int
                   ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Like :func:`rect_fragments`, but only the pixels of each row that a convex quad covers.

    Args:
        quads: ``float[N, 4, 2]`` projected corners in order around each quad (pinhole projection
            keeps straight edges straight).
        rects, valid: from :func:`bounding_rects` of the same quads.
        width: image width.

    Returns:
        ``obj``, ``pix`` and ``start`` as :func:`rect_fragments` (fragments of object i consecutive).
    """
    heights = np.where(valid, rects[:, 3] - rects[:, 1] + 1, 0)
    n_pairs = int(heights.sum())
    pair_obj = np.repeat(np.arange(len(rects)), heights)
    first = np.concatenate([[0], np.cumsum(heights)[:-1]])
    row = rects[pair_obj, 1] + np.arange(n_pairs) - first[pair_obj]
    y = row.astype(np.float64)
    x_min = np.full(n_pairs, np.inf)
    x_max = np.full(n_pairs, -np.inf)
    q = quads[pair_obj]  # [P, 4, 2]
    for e in range(4):
        ax, ay = q[:, e, 0], q[:, e, 1]
        bx, by = q[:, (e + 1) % 4, 0], q[:, (e + 1) % 4, 1]
        crosses = (y >= np.minimum(ay, by)) & (y <= np.maximum(ay, by))
        dy = by - ay
        flat = np.abs(dy) < 1e-9
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.where(flat, ax, ax + (y - ay) / np.where(flat, 1.0, dy) * (bx - ax))
        x_lo = np.where(flat, np.minimum(ax, bx), x)
        x_hi = np.where(flat, np.maximum(ax, bx), x)
        x_min = np.where(crosses, np.minimum(x_min, x_lo), x_min)
        x_max = np.where(crosses, np.maximum(x_max, x_hi), x_max)
    has = np.isfinite(x_min)
    # One pixel of slack on each side for rounding.
    u0 = np.maximum(np.where(has, np.ceil(x_min) - 1, 0), rects[pair_obj, 0]).astype(np.int64)
    u1 = np.minimum(np.where(has, np.floor(x_max) + 1, -1), rects[pair_obj, 2]).astype(np.int64)
    counts = np.where(has, np.maximum(u1 - u0 + 1, 0), 0)
    pair_start = np.concatenate([[0], np.cumsum(counts)])
    total = int(pair_start[-1])
    local = np.arange(total, dtype=np.int32) - np.repeat(pair_start[:-1].astype(np.int32), counts)
    pix = np.repeat((row * width + u0).astype(np.int32), counts) + local
    per_obj = np.bincount(pair_obj, weights=counts, minlength=len(rects)).astype(np.int64)
    start = np.concatenate([[0], np.cumsum(per_obj)])
    obj = np.repeat(np.arange(len(rects), dtype=np.int32), per_obj)
    return obj, pix, start


def _capsule_fragments(caps, sel: np.ndarray, intrinsics: Intrinsics, rays: RayTable):
    """Hits of the capsules ``sel``: (pix, t, ids)."""
    a, b, radius = caps.start[sel], caps.end[sel], caps.radius[sel]
    rects, valid = bounding_rects(np.minimum(a, b) - radius[:, None], np.maximum(a, b) + radius[:, None], intrinsics)
    obj, pix, start = rect_fragments(rects, valid, intrinsics.width)
    consts = capsule_constants(a, b, radius)
    t = _capsule_hits(rays.x[pix], rays.y[pix], [np.repeat(row, np.diff(start)) for row in consts])
    hit = np.isfinite(t)
    return pix[hit], t[hit], sel[obj[hit]]


def _unhidden(sel: np.ndarray, lo: np.ndarray, hi: np.ndarray, open_sum: np.ndarray, intrinsics: Intrinsics):
    """The objects of ``sel`` whose pixel rectangle has at least one pixel not yet covered by the near row."""
    rects, valid = bounding_rects(lo, hi, intrinsics)
    u0, v0, u1, v1 = rects.T
    free = open_sum[v1 + 1, u1 + 1] - open_sum[v0, u1 + 1] - open_sum[v1 + 1, u0] + open_sum[v0, u0]
    return sel[valid & (free > 0)]


def cast_scene(scene: Scene, intrinsics: Intrinsics, rays: RayTable | None = None, hedge_visible=None,
               cull_hidden: bool = True, leaf_spans: bool = True) -> Geometry:
    """Cast every pixel's ray into the scene.

    The near row (look-alikes included) is cast first; next-row objects whose pixel rectangle the
    near row already covers completely (at a nearer depth than :data:`_FAR_ROW_MIN_Z`) are skipped,
    which halves the work behind a dense canopy without changing any pixel.

    Args:
        scene: the scene (camera frame).
        intrinsics: the camera.
        rays: precomputed :func:`pixel_rays` (recomputed when ``None``).
        hedge_visible: ``(hedge, pixel_index, depth) -> bool`` mask of foliage-wall hits
            (the ragged top and gaps are texture driven, so the shading module supplies it).
        cull_hidden: skip next-row objects hidden behind the near row (same result, faster).
        leaf_spans: intersect leaves only on the rows' spans their projected rectangle covers
            (same result, about half the work of the whole bounding rectangle).

    Returns:
        :class:`Geometry`.
    """
    import cv2

    rays = rays or pixel_rays(intrinsics)
    h, w = intrinsics.height, intrinsics.width
    if hedge_visible is None:
        hedge_visible = lambda hedge, idx, t: np.ones(len(idx), bool)  # noqa: E731
    depth = np.full(h * w, np.inf, np.float32)
    ids = np.full(h * w, SKY, np.int32)
    apples, leaves, caps = scene.apples, scene.leaves, scene.capsules
    leaf_base, capsule_base = len(apples), len(apples) + len(leaves)
    distractor_base = capsule_base + len(caps)
    pieces: List[Tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    leaf_hits: List[Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
    apple_passes = []

    near_apples = np.flatnonzero(~apples.background_row)
    near_leaves = np.flatnonzero(~leaves.background_row)
    near_caps = np.flatnonzero(~caps.background_row)
    far_apples = np.flatnonzero(apples.background_row)
    far_leaves = np.flatnonzero(leaves.background_row)
    far_caps = np.flatnonzero(caps.background_row)
    for stage in ("near", "far"):
        if stage == "far" and cull_hidden:
            # Cull next-row objects hidden behind the near row (summed-area table of open pixels).
            open_sum = cv2.integral((depth.reshape(h, w) > _FAR_ROW_MIN_Z).astype(np.uint8))
            r = apples.semi_axes[far_apples].max(1)[:, None]
            far_apples = _unhidden(far_apples, apples.centres[far_apples] - r, apples.centres[far_apples] + r,
                                   open_sum, intrinsics)
            ext = (leaves.half_length[far_leaves] * 1.25)[:, None]  # the outline reaches 1.17 half lengths
            far_leaves = _unhidden(far_leaves, leaves.centres[far_leaves] - ext, leaves.centres[far_leaves] + ext,
                                   open_sum, intrinsics)
            a, b, rad = caps.start[far_caps], caps.end[far_caps], caps.radius[far_caps, None]
            far_caps = _unhidden(far_caps, np.minimum(a, b) - rad, np.maximum(a, b) + rad, open_sum, intrinsics)
        sel_apples, sel_leaves, sel_caps = ((near_apples, near_leaves, near_caps) if stage == "near"
                                            else (far_apples, far_leaves, far_caps))
        pix, t, obj, rects, valid, start, t_all = _apple_fragments(apples, sel_apples, intrinsics, rays)
        apple_passes.append((sel_apples, rects, valid, start, t_all))
        stage_pieces = [(pix, t, obj)]
        pix, t, obj, s, lw = _leaf_fragments(leaves, sel_leaves, intrinsics, rays, leaf_spans)
        leaf_hits.append((pix, obj + leaf_base, s, lw))
        stage_pieces.append((pix, t, obj + leaf_base))
        pix, t, obj = _capsule_fragments(caps, sel_caps, intrinsics, rays)
        stage_pieces.append((pix, t, obj + capsule_base))
        if stage == "near" and len(scene.distractors):
            pix, t, obj = _apple_fragments(scene.distractors, np.arange(len(scene.distractors)), intrinsics, rays)[:3]
            stage_pieces.append((pix, t, obj + distractor_base))
        for pix, t, _ in stage_pieces:
            np.minimum.at(depth, pix, t)
        pieces.extend(stage_pieces)

    for pix, t, obj in pieces:
        winner = t <= depth[pix]
        ids[pix[winner]] = obj[winner]
    _background(scene, rays, hedge_visible, depth, ids)

    rects_all = np.zeros((len(apples), 4), np.int64)
    valid_all = np.zeros(len(apples), bool)
    amodal: List[np.ndarray | None] = [None] * len(apples)
    for sel, rects, valid, start, t_all in apple_passes:
        rects_all[sel], valid_all[sel] = rects, valid
        for k in np.flatnonzero(valid):
            u0, v0, u1, v1 = rects[k]
            amodal[sel[k]] = np.isfinite(t_all[start[k]:start[k + 1]]).reshape(v1 - v0 + 1, u1 - u0 + 1)
    leaf_local = np.zeros((h * w, 2), np.float32)
    for pix, gid, s, lw in leaf_hits:
        on_top = ids[pix] == gid
        leaf_local[pix[on_top], 0] = s[on_top]
        leaf_local[pix[on_top], 1] = lw[on_top]
    return Geometry(depth.reshape(h, w), ids.reshape(h, w), leaf_base, capsule_base, rects_all, valid_all, amodal,
                    leaf_local.reshape(h, w, 2), distractor_base)
