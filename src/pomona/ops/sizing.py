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
from typing import Optional, Tuple

import cv2
import numpy as np

__all__ = [
    "Silhouette",
    "outline_points",
    "rectify",
    "fit_circle",
    "fit_silhouette",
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


# ---------------------------------------------------------------------------- rectified plane
def _basis(axis: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to ``axis`` and to each other; ``e1`` close to the image ``u``."""
    x, y, z = (float(c) for c in axis)
    if abs(y) < 0.9:  # e1 = (0, 1, 0) x axis, normalised
        e1 = np.array([z, 0.0, -x]) / np.hypot(x, z)
    else:  # e1 = (1, 0, 0) x axis
        e1 = np.array([0.0, -z, y]) / np.hypot(y, z)
    e2 = np.array([y * e1[2] - z * e1[1], z * e1[0] - x * e1[2], x * e1[1] - y * e1[0]])  # axis x e1
    return e1, e2


def rectify(rays: np.ndarray, axis: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gnomonic projection of unit ``rays`` ``[M, 3]`` on the plane at distance 1 along ``axis``.

    Returns ``(xy [M, 2], e1, e2)``: in-plane coordinates along the basis ``e1, e2``. A cone of
    half-angle ``theta`` around ``axis`` maps to the circle of radius ``tan(theta)`` at the origin.
    """
    e1, e2 = _basis(axis)
    return (rays @ np.stack([e1, e2], axis=1)) / (rays @ axis)[:, None], e1, e2


def _solve3(m: np.ndarray, v: np.ndarray) -> Optional[np.ndarray]:
    """``m^-1 v`` for one symmetric 3x3 system by Cramer's rule (``None`` when singular).

    The fits below solve hundreds of these per frame; ``np.linalg.solve``'s per-call overhead was
    a tenth of the localization time.
    """
    (a, b, c), (_, e, f), (_, _, i) = m.tolist()
    d0, d1, d2 = v.tolist()
    c0, c1, c2 = e * i - f * f, c * f - b * i, b * f - c * e  # first column of the adjugate
    det = a * c0 + b * c1 + c * c2
    if not det or not np.isfinite(det):
        return None
    x = (d0 * c0 + d1 * c1 + d2 * c2) / det
    y = (d0 * c1 + d1 * (a * i - c * c) + d2 * (b * c - a * f)) / det
    z = (d0 * c2 + d1 * (b * c - a * f) + d2 * (a * e - b * b)) / det
    return np.array([x, y, z])


def _kasa(points: np.ndarray) -> Optional[Tuple[np.ndarray, float]]:
    """Algebraic circle fit ``|p|^2 = 2 c.p + k`` by its 3x3 normal equations."""
    a = np.empty((len(points), 3))
    a[:, :2] = 2.0 * points
    a[:, 2] = 1.0
    b = (points * points).sum(1)
    sol = _solve3(a.T @ a, a.T @ b)
    if sol is None:
        return None
    centre = sol[:2]
    r2 = sol[2] + centre @ centre
    if not np.isfinite(r2) or r2 <= 0:
        return None
    return centre, float(np.sqrt(r2))


def _geometric_circle(points: np.ndarray, centre: np.ndarray, radius: float, steps: int = 3):
    """A few Gauss-Newton steps on ``| |p - c| - r |`` (the algebraic fit is biased on arcs)."""
    params = np.array([centre[0], centre[1], radius])
    jac = np.empty((len(points), 3))
    jac[:, 2] = -1.0
    for _ in range(steps):
        diff = points - params[:2]
        dist = np.maximum(np.sqrt((diff * diff).sum(1)), 1e-12)
        residual = dist - params[2]
        jac[:, :2] = -diff / dist[:, None]
        step = _solve3(jac.T @ jac, -(jac.T @ residual))
        if step is None:
            break
        params = params + step
        if np.abs(step).max() < 1e-4:
            break
    return params[:2], float(params[2])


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
    seed = _kasa(points)
    if seed is None:
        return None
    centre, radius = _geometric_circle(points, *seed) if geometric else seed
    inliers = np.ones(len(points), bool)
    for _ in range(rounds):
        diff = points - centre
        residual = np.abs(np.sqrt((diff * diff).sum(1)) - radius)
        keep = residual <= max(min_threshold, 2.5 * 1.4826 * _median(residual))
        if keep.sum() < 5:
            break
        if keep.all() and inliers.all():
            break  # nothing to trim: the fit stands
        inliers = keep
        if geometric:
            centre, radius = _geometric_circle(points[inliers], centre, radius)
        else:
            refit = _kasa(points[inliers])
            if refit is None:
                break
            centre, radius = refit
    if not (np.all(np.isfinite(centre)) and np.isfinite(radius) and radius > 0):
        return None
    return centre, radius, inliers


def _coverage(points: np.ndarray, centre: np.ndarray) -> float:
    angles = np.arctan2(points[:, 1] - centre[1], points[:, 0] - centre[0])
    sectors = np.floor((angles + np.pi) / (2 * np.pi) * COVERAGE_SECTORS).astype(np.int64) % COVERAGE_SECTORS
    return float(np.count_nonzero(np.bincount(sectors, minlength=COVERAGE_SECTORS))) / COVERAGE_SECTORS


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
    outline, on_hull = outline_points(mask, offset, image_size)
    if np.count_nonzero(on_hull) < 8:
        return None
    # move the points out to the silhouette edge, along the direction from the hull points' middle
    middle = outline[on_hull].mean(axis=0)
    outward = outline - middle
    outward /= np.maximum(np.linalg.norm(outward, axis=1, keepdims=True), 1e-9)
    edge = outline + edge_px * outward
    rays = intrinsics.deproject(edge[:, 0], edge[:, 1], 1.0)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    focal = 0.5 * (float(intrinsics.fx) + float(intrinsics.fy))  # rectified units -> pixels
    axis = rays[on_hull].mean(axis=0)
    axis /= np.linalg.norm(axis)
    # 1. the hull points (a leaf's or a neighbour's cut is concave or a chord, not hull) place the
    #    axis and a first circle; re-centre the axis on it (converges in 1-2 rounds)
    use = on_hull.copy()
    radius = None
    for _ in range(max(1, iterations)):
        xy, e1, e2 = rectify(rays, axis)
        fit = fit_circle(focal * xy[use], rounds=1, geometric=False)
        if fit is None:
            return None
        centre, radius, keep = fit
        use[np.flatnonzero(use)[~keep]] = False
        axis = axis + (centre[0] * e1 + centre[1] * e2) / focal
        axis /= np.linalg.norm(axis)
        if np.hypot(*centre) < 0.3:  # pixels: the re-centred axis moves the circle by less than that
            break
    # 2. every outline point near that circle, inside or out (the hull alone leans on the outermost
    #    edge noise), in a trimmed geometric fit; the axis follows its centre
    for _ in range(2):  # twice: the band of the second pass is centred on the better circle
        xy, e1, e2 = rectify(rays, axis)
        scaled = focal * xy
        residual = np.abs(np.linalg.norm(scaled, axis=1) - radius)
        band = residual <= max(1.5, 2.5 * 1.4826 * _median(residual[use]))
        if np.count_nonzero(band) < 8:
            return None
        fit = fit_circle(scaled[band], rounds=1)
        if fit is None:
            return None
        centre, radius, keep = fit
        inliers = np.zeros(len(scaled), bool)
        inliers[np.flatnonzero(band)[keep]] = True
        use = inliers
        axis = axis + (centre[0] * e1 + centre[1] * e2) / focal
        axis /= np.linalg.norm(axis)
    xy, e1, e2 = rectify(rays, axis)
    centre = np.zeros(2)  # the axis now goes through the circle's centre
    points = focal * xy[inliers]
    coverage = _coverage(points, centre)
    residual = np.linalg.norm(points - centre, axis=1) - radius
    tan_axes, orientation = None, None
    if coverage >= min_coverage and len(points) >= 10:
        (_, _), (d1, d2), angle = cv2.fitEllipse(points.astype(np.float32))
        major, minor = max(d1, d2) / 2.0, min(d1, d2) / 2.0
        if np.isfinite(major) and 0 < minor <= major < 4 * radius:
            tan_axes = (float(major / focal), float(minor / focal))
            # OpenCV's angle is that of the first axis (d1); the major axis is d1 or d1 + 90 degrees
            major_angle = np.deg2rad(angle if d1 >= d2 else angle + 90.0)
            direction = np.cos(major_angle) * e1 + np.sin(major_angle) * e2
            orientation = float(np.rad2deg(np.arctan2(direction[1], direction[0])) % 180.0)
    return Silhouette(
        axis=axis,
        tan_radius=float(radius / focal),
        tan_axes=tan_axes,
        orientation_deg=orientation,
        coverage=coverage,
        num_points=int(inliers.sum()),
        rms_px=float(np.sqrt(np.mean(residual**2))),
    )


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
