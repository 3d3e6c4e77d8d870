"""Fruit size under perspective: the silhouette's viewing cone and the distance to the fruit centre.

A sphere of radius ``R`` whose centre lies at distance ``d`` from the camera is seen as a cone of
half-angle ``theta`` with ``R = d sin(theta)``; ``d`` is the distance to the *centre*, not the depth
of the surface. Off the optical axis the image of a sphere is an ellipse, stretched along the radial
direction by ``1 / cos(phi)`` (``phi`` = angle of the centre off the axis: 24 % at the corner of a
90-degree camera), so circles fitted in the image overestimate fruit there. :func:`fit_silhouette`
therefore works on the *rays* of the outline: it maps them to the plane perpendicular to the cone
axis (the gnomonic projection, where a sphere's silhouette is an exact circle of radius
``tan(theta)``), fits a circle there and re-centres the axis until it is the sphere's.

Only the outline that the fruit itself makes is used: points on the image border are dropped
(the frame cut them), and only points on the convex hull of the outline (within a pixel) take
part, so the straight or concave edges that a leaf, a branch or a neighbour cuts into the
silhouette do not pull the circle in. A trimmed refit drops stems and spikes. The mask's outline
runs through the centres of its boundary pixels, half a pixel inside the silhouette edge; it is
moved out by ``edge_px`` (0.5) along the outward direction before fitting.

:func:`centre_distance` finds ``d`` from the depth of the visible surface: each 3D point ``p`` on
a sphere inside the cone gives ``d`` in closed form (the larger root of ``|p - d a| = d sin(theta)``).
Depth at mask edges is unreliable on time-of-flight and stereo sensors (mixed "flying" pixels between
fruit and background, and a colour/depth registration offset of a few pixels), so the points come
from the mask eroded by the sensor's edge error, and the estimate is depth-consistent: the median of
the per-point distances, then the median again over the points within a band around it. The size
depends on the depth only through ``d``: a depth bias ``b`` changes the diameter by ``2 R b / d``
(0.5 mm per cm of bias for a 75 mm apple at 1.4 m), whereas one pixel of outline changes it by
``2 R / r_px`` (2.7 mm for the same apple 28 px in radius): the outline is what matters.

Pixel convention as in :mod:`pomona.camera`: the centre of the top-left pixel is ``(0, 0)``.
"""

from __future__ import annotations

import dataclasses
from typing import List, Optional, Sequence, Tuple

import cv2
import numpy as np

__all__ = [
    "Silhouette",
    "outline_points",
    "rectify",
    "fit_circle",
    "fit_silhouette",
    "fit_silhouettes",
    "cone_distances",
    "consistent_median",
    "centre_distance",
]

#: Angular sectors used to measure how much of the fitted circle the outline supports.
COVERAGE_SECTORS = 36


@dataclasses.dataclass(frozen=True)
class Silhouette:
    """The viewing cone of a fruit's silhouette.

    Attributes:
        axis: ``float64[3]`` unit ray from the camera through the cone axis (the fruit centre
            lies on it for a sphere).
        tan_radius: tangent of the cone's half-angle (circle fit in the rectified plane).
        tan_axes: ``(major, minor)`` tangents of the semi-axes of an ellipse fitted to the same
            outline, or ``None`` when less than ``min_coverage`` of it is seen.
        orientation_deg: direction of the major axis in the image (degrees from the image
            ``u`` axis towards ``v``), or ``None`` with ``tan_axes``.
        coverage: fraction of the :data:`COVERAGE_SECTORS` sectors around the fitted centre that
            hold fitted outline points (1 = the whole outline is the fruit's own).
        num_points: outline points the circle was fitted to.
        rms_px: RMS distance of those points from the circle, rectified pixels.
    """

    axis: np.ndarray
    tan_radius: float
    tan_axes: Optional[Tuple[float, float]]
    orientation_deg: Optional[float]
    coverage: float
    num_points: int
    rms_px: float

    @property
    def sin_half_angle(self) -> float:
        """``sin(theta)`` of the cone's half-angle."""
        return float(self.tan_radius / np.sqrt(1.0 + self.tan_radius**2))


# ---------------------------------------------------------------------------- outline
def outline_points(
    mask: np.ndarray,
    offset: Tuple[float, float] = (0.0, 0.0),
    image_size: Optional[Tuple[int, int]] = None,
    hull_tolerance_px: float = 1.0,
) -> Tuple[np.ndarray, np.ndarray]:
    """``(points, on_hull)``: the outline of ``mask`` in frame pixels and which points are on its hull.

    ``points`` ``float64[M, 2]`` ``(u, v)``: the outer contours' pixel centres (every external contour
    of a mask in pieces) plus ``offset``, without those on the image border (``image_size`` =
    ``(width, height)`` of the frame; ``None`` keeps all). ``on_hull`` ``bool[M]``: within
    ``hull_tolerance_px`` of the contours' convex hull.
    """
    contours, _ = cv2.findContours(_as_u8(mask), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return np.zeros((0, 2)), np.zeros(0, bool)
    if len(contours) == 1:
        near = _near_hull_of_contour(contours[0], hull_tolerance_px)
        points = contours[0][:, 0].astype(np.float64)
    else:  # a mask in pieces: one hull around all of them
        points = np.concatenate(contours, axis=0)[:, 0].astype(np.float64)
        hull = cv2.convexHull(points.astype(np.float32))[:, 0].astype(np.float64)
        near = _distance_to_polygon(points, hull) <= hull_tolerance_px
    points = points + np.asarray(offset, np.float64)
    if image_size is not None:
        w, h = image_size
        u, v = points[:, 0], points[:, 1]
        inside = (u > 0) & (v > 0) & (u < w - 1) & (v < h - 1)
        points, near = points[inside], near[inside]
    return points, near


def _as_u8(mask: np.ndarray) -> np.ndarray:
    mask = np.ascontiguousarray(mask)
    return mask.view(np.uint8) if mask.dtype == bool else (mask != 0).astype(np.uint8)


def _near_hull_of_contour(contour: np.ndarray, tolerance: float, max_edge_fraction: float = 0.6) -> np.ndarray:
    """``bool[M]``: the points of one closed contour ``int32[M, 1, 2]`` within ``tolerance`` of its
    convex hull. Each point lies between two consecutive hull vertices along the contour, so it
    is compared with that hull edge only (O(M), not O(M x hull)).

    Points on a hull edge longer than ``max(8 px, max_edge_fraction x`` the enclosing radius``)``
    are not counted: a fruit's own outline bends within that length (the flat runs of a digital
    circle are about ``2 sqrt(r)`` long), a straight cut -- a leaf edge, the image border, a box
    -- does not. The edge's two end points, which lie on the fruit's arc, are kept."""
    points = contour[:, 0].astype(np.float64)
    m = len(points)
    if m < 3:
        return np.ones(m, bool)
    index = np.sort(cv2.convexHull(contour, returnPoints=False)[:, 0])
    if len(index) < 2:
        return np.ones(m, bool)
    edge = np.searchsorted(index, np.arange(m), side="right") - 1  # -1: before the first vertex
    start = index[edge % len(index)]  # wraps: the points before index[0] belong to the last edge
    end = index[(edge + 1) % len(index)]
    a, b = points[start], points[end]
    ab = b - a
    length = np.linalg.norm(ab, axis=1)
    ap = points - a
    cross = np.abs(ab[:, 0] * ap[:, 1] - ab[:, 1] * ap[:, 0]) / np.maximum(length, 1e-12)
    # a degenerate edge (the same vertex twice) measures the distance to that vertex
    distance = np.where(length > 1e-12, cross, np.linalg.norm(ap, axis=1))
    (_, _), enclosing = cv2.minEnclosingCircle(contour[index])
    straight = (length > max(8.0, max_edge_fraction * enclosing)) & (np.arange(m) != start) & (np.arange(m) != end)
    return (distance <= tolerance) & ~straight


def _distance_to_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Distance of each of ``points`` ``[M, 2]`` to the closed polyline ``polygon`` ``[K, 2]``."""
    if len(polygon) == 1:
        return np.linalg.norm(points - polygon[0], axis=1)
    a = polygon
    b = np.roll(polygon, -1, axis=0)
    ab = b - a  # [K, 2]
    length2 = np.maximum((ab * ab).sum(1), 1e-12)
    ap = points[:, None, :] - a[None]  # [M, K, 2]
    t = np.clip((ap * ab[None]).sum(-1) / length2[None], 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return np.sqrt(((points[:, None, :] - closest) ** 2).sum(-1)).min(axis=1)


# ---------------------------------------------------------------------------- several fits at once
class _Segments:
    """The points of several fits concatenated, fit ``k`` owning ``counts[k]`` (> 0) consecutive
    points: per-fit sums, counts and medians in one numpy call each, whatever the number of fits
    (a frame's 30 apples cost about what one does: the fits below are a few hundred small array
    operations each, so their time was numpy's per-call overhead)."""

    def __init__(self, counts) -> None:
        self.counts = np.asarray(counts, np.int64)
        self.n = len(self.counts)
        self.starts = np.concatenate([[0], np.cumsum(self.counts)[:-1]]).astype(np.int64)
        self.seg = np.repeat(np.arange(self.n), self.counts)

    def sums(self, columns: np.ndarray, where: np.ndarray) -> np.ndarray:
        """``[n, k]``: per fit, the sums of ``columns`` ``[P, k]`` over its points where ``where``."""
        return np.add.reduceat(np.where(where[:, None], columns, 0.0), self.starts, axis=0)

    def count(self, where: np.ndarray) -> np.ndarray:
        return np.bincount(self.seg[where], minlength=self.n)

    def median(self, values: np.ndarray, where: np.ndarray) -> np.ndarray:
        """Per fit, the median of ``values`` over its points where ``where`` (NaN where none)."""
        keyed = np.where(where, values, np.inf)
        ordered = keyed[np.lexsort((keyed, self.seg))]  # by fit, then by value; the others last
        count = self.count(where)
        lo = self.starts + np.maximum(count - 1, 0) // 2
        hi = np.minimum(self.starts + count // 2, len(ordered) - 1)
        return np.where(count > 0, 0.5 * (ordered[lo] + ordered[hi]), np.nan)


def _solve3s(a, b, c, e, f, i, d0, d1, d2) -> Tuple[np.ndarray, np.ndarray]:
    """Per fit, the solution of the symmetric system ``[[a b c] [b e f] [c f i]] x = d`` by Cramer's
    rule, and whether it has one (a non-zero finite determinant)."""
    c0, c1, c2 = e * i - f * f, c * f - b * i, b * f - c * e  # first column of the adjugate
    det = a * c0 + b * c1 + c * c2
    ok = (det != 0) & np.isfinite(det)
    det = np.where(ok, det, 1.0)
    m12 = b * c - a * f
    x = (d0 * c0 + d1 * c1 + d2 * c2) / det
    y = (d0 * c1 + d1 * (a * i - c * c) + d2 * m12) / det
    z = (d0 * c2 + d1 * m12 + d2 * (a * e - b * b)) / det
    return np.stack([x, y, z], axis=1), ok


def _kasas(points: np.ndarray, segs: _Segments, where: np.ndarray):
    """Algebraic circle fit ``|p|^2 = 2 c.p + k`` of every fit's points ``where``, by its 3x3 normal
    equations -> ``(centres [n, 2], radii [n], ok [n])``."""
    x, y = points[:, 0], points[:, 1]
    b = x * x + y * y
    s = segs.sums(np.stack([x * x, x * y, x, y * y, y, np.ones_like(x), x * b, y * b, b], axis=1), where)
    sol, ok = _solve3s(4 * s[:, 0], 4 * s[:, 1], 2 * s[:, 2], 4 * s[:, 3], 2 * s[:, 4], s[:, 5],
                       2 * s[:, 6], 2 * s[:, 7], s[:, 8])
    centres = sol[:, :2]
    r2 = sol[:, 2] + (centres * centres).sum(1)
    ok &= np.isfinite(r2) & (r2 > 0)
    return centres, np.sqrt(np.where(ok, r2, 1.0)), ok


def _geometric_circles(points: np.ndarray, segs: _Segments, where: np.ndarray, centres: np.ndarray,
                       radii: np.ndarray, active: np.ndarray, steps: int = 3):
    """A few Gauss-Newton steps on ``| |p - c| - r |`` for the ``active`` fits (the algebraic fit is
    biased on arcs); a fit stops when its step is below 1e-4 or its system is singular."""
    params = np.concatenate([centres, radii[:, None]], axis=1)
    active = active.copy()
    seg = segs.seg
    for _ in range(steps):
        if not active.any():
            break
        diff = points - params[seg, :2]
        dist = np.maximum(np.sqrt((diff * diff).sum(1)), 1e-12)
        residual = dist - params[seg, 2]
        jx, jy = -diff[:, 0] / dist, -diff[:, 1] / dist  # the Jacobian's third column is -1
        s = segs.sums(np.stack([jx * jx, jx * jy, jx, jy * jy, jy, np.ones_like(jx), jx * residual, jy * residual,
                                residual], axis=1), where)
        step, ok = _solve3s(s[:, 0], s[:, 1], -s[:, 2], s[:, 3], -s[:, 4], s[:, 5], -s[:, 6], -s[:, 7], s[:, 8])
        active &= ok
        params = np.where(active[:, None], params + step, params)
        active &= ~(np.abs(step).max(1) < 1e-4)
    return params[:, :2], params[:, 2]


def _fit_circles(points: np.ndarray, segs: _Segments, where: np.ndarray, active: np.ndarray,
                 min_threshold: float = 1.0, rounds: int = 3, geometric: bool = True):
    """:func:`fit_circle` of every ``active`` fit's points ``where`` -> ``(centres [n, 2], radii [n],
    inliers [P] (within ``where``), ok [n])``."""
    seg = segs.seg
    total = segs.count(where)
    ok = active & (total >= 5)
    centres, radii, seeded = _kasas(points, segs, where)
    ok &= seeded
    if geometric:
        centres, radii = _geometric_circles(points, segs, where, centres, radii, ok)
    inliers = where & ok[seg]
    trimming = ok.copy()
    for _ in range(rounds):
        if not trimming.any():
            break
        diff = points - centres[seg]
        residual = np.abs(np.sqrt((diff * diff).sum(1)) - radii[seg])
        threshold = np.maximum(min_threshold, 2.5 * 1.4826 * segs.median(residual, where))
        keep = where & (residual <= threshold[seg])
        kept = segs.count(keep)
        # nothing to trim (every point kept, and every point was an inlier): the fit stands
        trimming &= (kept >= 5) & ~((kept == total) & (segs.count(inliers) == total))
        inliers = np.where(trimming[seg], keep, inliers)
        if geometric:
            refit_c, refit_r = _geometric_circles(points, segs, keep, centres, radii, trimming)
        else:
            refit_c, refit_r, refit = _kasas(points, segs, keep)
            trimming &= refit  # a failed refit keeps the last circle (and the trimmed inliers)
        centres = np.where(trimming[:, None], refit_c, centres)
        radii = np.where(trimming, refit_r, radii)
    ok &= np.isfinite(centres).all(1) & np.isfinite(radii) & (radii > 0)
    return centres, radii, inliers & ok[seg], ok


# ---------------------------------------------------------------------------- rectified plane
def _bases(axes: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Per unit axis ``[n, 3]``, two unit vectors perpendicular to it and to each other; ``e1``
    close to the image ``u``."""
    x, y, z = axes[:, 0], axes[:, 1], axes[:, 2]
    first = np.abs(y) < 0.9  # e1 = (0, 1, 0) x axis, normalised; else e1 = (1, 0, 0) x axis
    with np.errstate(divide="ignore", invalid="ignore"):  # (the branch not taken may divide by 0)
        e1 = np.where(first[:, None], np.stack([z, np.zeros_like(z), -x], 1) / np.hypot(x, z)[:, None],
                      np.stack([np.zeros_like(z), -z, y], 1) / np.hypot(y, z)[:, None])
    e2 = np.stack([y * e1[:, 2] - z * e1[:, 1], z * e1[:, 0] - x * e1[:, 2], x * e1[:, 1] - y * e1[:, 0]], 1)
    return e1, e2  # e2 = axis x e1


def _basis(axis: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to ``axis`` and to each other; ``e1`` close to the image ``u``."""
    e1, e2 = _bases(np.asarray(axis, np.float64).reshape(1, 3))
    return e1[0], e2[0]


def rectify(rays: np.ndarray, axis: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gnomonic projection of unit ``rays`` ``[M, 3]`` on the plane at distance 1 along ``axis``.

    Returns ``(xy [M, 2], e1, e2)``: in-plane coordinates along the basis ``e1, e2``. A cone of
    half-angle ``theta`` around ``axis`` maps to the circle of radius ``tan(theta)`` at the origin.
    """
    e1, e2 = _basis(axis)
    return (rays @ np.stack([e1, e2], axis=1)) / (rays @ axis)[:, None], e1, e2


def _rectify_segments(rays: np.ndarray, axes: np.ndarray, seg: np.ndarray):
    """:func:`rectify` of each fit's rays on the plane of its own axis -> ``(xy [P, 2], e1 [n, 3], e2 [n, 3])``."""
    e1, e2 = _bases(axes)
    along = np.einsum("pi,pi->p", rays, axes[seg])
    xy = np.stack([np.einsum("pi,pi->p", rays, e1[seg]), np.einsum("pi,pi->p", rays, e2[seg])], 1) / along[:, None]
    return xy, e1, e2


def _median(values: np.ndarray) -> float:
    k = values.size // 2
    if values.size % 2:
        return float(np.partition(values, k)[k])
    part = np.partition(values, (k - 1, k))
    return 0.5 * float(part[k - 1] + part[k])


def fit_circle(
    points: np.ndarray, min_threshold: float = 1.0, rounds: int = 3, geometric: bool = True
) -> Optional[Tuple[np.ndarray, float, np.ndarray]]:
    """Trimmed circle fit to ``float[M, 2]`` points -> ``(centre, radius, inlier mask)`` or ``None``.

    Algebraic (Kasa) seed, geometric refinement (``geometric``), then ``rounds`` refits on the
    points within ``max(min_threshold, 2.5 x 1.4826 x MAD)`` of the circle (stems, spikes and leaf
    edges out).
    """
    points = np.asarray(points, np.float64).reshape(-1, 2)
    if len(points) < 5:
        return None
    every = np.ones(len(points), bool)
    centres, radii, inliers, ok = _fit_circles(points, _Segments([len(points)]), every, np.ones(1, bool),
                                               min_threshold, rounds, geometric)
    return (centres[0], float(radii[0]), inliers) if ok[0] else None


def _recentre(axes: np.ndarray, centres: np.ndarray, e1: np.ndarray, e2: np.ndarray, focal: float) -> np.ndarray:
    """The axes moved through the circle centres (rectified pixels), normalised."""
    moved = axes + (centres[:, :1] * e1 + centres[:, 1:] * e2) / focal
    return moved / np.linalg.norm(moved, axis=1, keepdims=True)


def fit_silhouette(
    mask: np.ndarray,
    intrinsics,
    offset: Tuple[float, float] = (0.0, 0.0),
    image_size: Optional[Tuple[int, int]] = None,
    edge_px: float = 0.5,
    iterations: int = 4,
    min_coverage: float = 0.75,
) -> Optional[Silhouette]:
    """The viewing cone of the fruit outlined by ``mask`` (see the module docstring).

    Args:
        mask: ``bool[h, w]`` (a window of the frame; ``offset`` = ``(u0, v0)`` of its top-left pixel).
        intrinsics: :class:`~pomona.camera.Intrinsics` of the frame (distortion is undone).
        image_size: ``(width, height)`` of the frame: outline points on its border are not fruit
            outline and are dropped. ``None``: keep every point.
        edge_px: how far the silhouette edge lies outside the outline's pixel centres.
        iterations: re-centring rounds of the cone axis.
        min_coverage: least :attr:`Silhouette.coverage` for which the ellipse axes are reported.
    Returns:
        A :class:`Silhouette`, or ``None`` when fewer than 8 outline points support a circle.
    """
    return fit_silhouettes([mask], intrinsics, [offset], image_size, edge_px, iterations, min_coverage)[0]


def fit_silhouettes(
    masks: Sequence[np.ndarray],
    intrinsics,
    offsets: Optional[Sequence[Tuple[float, float]]] = None,
    image_size: Optional[Tuple[int, int]] = None,
    edge_px: float = 0.5,
    iterations: int = 4,
    min_coverage: float = 0.75,
) -> List[Optional[Silhouette]]:
    """:func:`fit_silhouette` of several fruit of one frame at once (``offsets[k]`` of ``masks[k]``;
    ``None``: all ``(0, 0)``): the same cones, each fit on its own outline, in a fraction of the
    time of one call per fruit."""
    results: List[Optional[Silhouette]] = [None] * len(masks)
    outlines, hulls, index = [], [], []
    for k, mask in enumerate(masks):
        outline, on_hull = outline_points(mask, (0.0, 0.0) if offsets is None else offsets[k], image_size)
        if np.count_nonzero(on_hull) >= 8:
            outlines.append(outline)
            hulls.append(on_hull)
            index.append(k)
    if not index:
        return results
    segs = _Segments([len(o) for o in outlines])
    seg = segs.seg
    outline, on_hull = np.concatenate(outlines), np.concatenate(hulls)
    hull_count = segs.count(on_hull)[:, None]
    # move the points out to the silhouette edge, along the direction from the hull points' middle
    outward = outline - (segs.sums(outline, on_hull) / hull_count)[seg]
    outward /= np.maximum(np.linalg.norm(outward, axis=1, keepdims=True), 1e-9)
    edge = outline + edge_px * outward
    rays = intrinsics.deproject(edge[:, 0], edge[:, 1], 1.0)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    focal = 0.5 * (float(intrinsics.fx) + float(intrinsics.fy))  # rectified units -> pixels
    axes = segs.sums(rays, on_hull) / hull_count
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    # 1. the hull points (a leaf's or a neighbour's cut is concave or a chord, not hull) place the
    #    axis and a first circle; re-centre the axis on it (converges in 1-2 rounds)
    alive = np.ones(segs.n, bool)
    use = on_hull.copy()
    radii = np.zeros(segs.n)
    looping = alive.copy()
    for _ in range(max(1, iterations)):
        if not looping.any():
            break
        xy, e1, e2 = _rectify_segments(rays, axes, seg)
        centres, fitted, inliers, ok = _fit_circles(focal * xy, segs, use, looping, rounds=1, geometric=False)
        alive &= ~looping | ok
        looping &= ok
        use = np.where(looping[seg], inliers, use)
        radii = np.where(looping, fitted, radii)
        axes = np.where(looping[:, None], _recentre(axes, centres, e1, e2, focal), axes)
        # pixels: the re-centred axis moves the circle by less than that
        looping &= ~(np.hypot(centres[:, 0], centres[:, 1]) < 0.3)
    # 2. every outline point near that circle, inside or out (the hull alone leans on the outermost
    #    edge noise), in a trimmed geometric fit; the axis follows its centre
    for _ in range(2):  # twice: the band of the second pass is centred on the better circle
        xy, e1, e2 = _rectify_segments(rays, axes, seg)
        scaled = focal * xy
        residual = np.abs(np.sqrt((scaled * scaled).sum(1)) - radii[seg])
        width = np.maximum(1.5, 2.5 * 1.4826 * segs.median(residual, use & alive[seg]))
        band = alive[seg] & (residual <= width[seg])
        alive &= segs.count(band) >= 8
        centres, fitted, inliers, ok = _fit_circles(scaled, segs, band, alive, rounds=1)
        alive &= ok
        use = np.where(alive[seg], inliers, use)
        radii = np.where(alive, fitted, radii)
        axes = np.where(alive[:, None], _recentre(axes, centres, e1, e2, focal), axes)
    xy, e1, e2 = _rectify_segments(rays, axes, seg)  # the axes now go through the circles' centres
    points = focal * xy
    inliers = use & alive[seg]
    angles = np.arctan2(points[:, 1], points[:, 0])
    sectors = np.floor((angles + np.pi) / (2 * np.pi) * COVERAGE_SECTORS).astype(np.int64) % COVERAGE_SECTORS
    seen = np.bincount((seg * COVERAGE_SECTORS + sectors)[inliers], minlength=segs.n * COVERAGE_SECTORS)
    coverage = np.count_nonzero(seen.reshape(segs.n, COVERAGE_SECTORS), axis=1) / COVERAGE_SECTORS
    residual = np.sqrt((points * points).sum(1)) - radii[seg]
    num_points = segs.count(inliers)
    squares = segs.sums((residual * residual)[:, None], inliers)[:, 0]
    chosen = np.flatnonzero(inliers)
    per_fit = np.split(chosen, np.cumsum(num_points)[:-1])
    for j in np.flatnonzero(alive):
        radius = float(radii[j])
        tan_axes, orientation = None, None
        if coverage[j] >= min_coverage and num_points[j] >= 10:
            (_, _), (d1, d2), angle = cv2.fitEllipse(points[per_fit[j]].astype(np.float32))
            major, minor = max(d1, d2) / 2.0, min(d1, d2) / 2.0
            if np.isfinite(major) and 0 < minor <= major < 4 * radius:
                tan_axes = (float(major / focal), float(minor / focal))
                # OpenCV's angle is that of the first axis (d1); the major axis is d1 or d1 + 90 degrees
                major_angle = np.deg2rad(angle if d1 >= d2 else angle + 90.0)
                direction = np.cos(major_angle) * e1[j] + np.sin(major_angle) * e2[j]
                orientation = float(np.rad2deg(np.arctan2(direction[1], direction[0])) % 180.0)
        results[index[j]] = Silhouette(
            axis=axes[j],
            tan_radius=float(radius / focal),
            tan_axes=tan_axes,
            orientation_deg=orientation,
            coverage=float(coverage[j]),
            num_points=int(num_points[j]),
            rms_px=float(np.sqrt(squares[j] / num_points[j])),
        )
    return results


# ---------------------------------------------------------------------------- distance from depth
def cone_distances(points: np.ndarray, axis: np.ndarray, sin_half: float) -> np.ndarray:
    """Per-point distance ``d`` of the sphere centre along unit ``axis`` for surface ``points``
    ``[M, 3]`` of a sphere inscribed in the cone of half-angle ``asin(sin_half)``: the larger root of
    ``|p - d axis| = d sin_half``. NaN for points outside the cone (no real root)."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    along = points @ axis
    norm2 = (points * points).sum(axis=1)
    one_minus = 1.0 - sin_half * sin_half
    disc = along * along - one_minus * norm2
    out = np.full(len(points), np.nan)
    ok = disc >= 0
    out[ok] = (along[ok] + np.sqrt(disc[ok])) / one_minus
    return out


def consistent_median(values: np.ndarray, band: float) -> Tuple[Optional[float], int]:
    """Median of the finite ``values`` within ``band`` of their median (depth consistency) and
    how many there were; ``(None, 0)`` without finite values."""
    values = np.asarray(values, np.float64)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return None, 0
    first = _median(values)
    near = values[np.abs(values - first) <= band]
    if near.size == 0:
        return first, int(values.size)
    return _median(near), int(near.size)


def centre_distance(
    mask: np.ndarray,
    depth: np.ndarray,
    offset: Tuple[float, float],
    intrinsics,
    axis: np.ndarray,
    sin_half: float,
    erode_px: int = 2,
    min_points: int = 10,
    band_fraction: float = 0.5,
    min_band_m: float = 0.01,
) -> Tuple[Optional[float], int, str]:
    """Distance from the camera to the fruit centre along ``axis`` from the mask's depth.

    Uses the valid depth (``> 0``) of the mask eroded by ``erode_px`` (the sensor's edge error),
    or of the whole mask when the eroded one holds fewer than ``min_points`` readings; each gives a
    closed-form distance (:func:`cone_distances`), combined by :func:`consistent_median` with a band
    of ``max(band_fraction x R, min_band_m)`` (R the radius at the first median).

    Returns:
        ``(d or None, readings used, "core" | "mask" | "none")``.
    """
    core = mask
    if erode_px > 0:
        core = cv2.erode(_as_u8(mask), np.ones((3, 3), np.uint8), iterations=int(erode_px)) > 0
    for region, name in ((core, "core"), (mask, "mask")):
        vs, us = np.nonzero(region & (depth > 0))
        if len(us) < min_points and name == "core":
            continue
        if len(us) == 0:
            break
        points = intrinsics.deproject(us + offset[0], vs + offset[1], depth[vs, us])
        distances = cone_distances(points, axis, sin_half)
        finite = distances[np.isfinite(distances)]
        if finite.size == 0:
            continue
        first = _median(finite)
        d, used = consistent_median(finite, max(band_fraction * first * sin_half, min_band_m))
        return d, used, name
    return None, 0, "none"
