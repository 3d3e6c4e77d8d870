"""Pure geometry on masks, depth and 3D points for picking-point localization.

Pixel convention (the same as :mod:`pomona.camera`): the centre of the top-left pixel is
``(0, 0)``, ``u`` to the right, ``v`` down. A pixel belongs to a circle when its centre lies
inside it. Nothing here reads files or knows about models.
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Tuple

import cv2
import numpy as np

__all__ = [
    "Circle",
    "SphereFit",
    "mask_bbox",
    "min_enclosing_circle",
    "circle_mask",
    "disc_pixel_count",
    "squared_distance_grid",
    "mask_circle_iou",
    "robust_disc_depth",
    "sphere_radius_from_circle",
    "fit_sphere_lstsq",
    "fit_sphere_ransac",
    "fit_sphere_in_cone",
]


@dataclasses.dataclass(frozen=True)
class Circle:
    """A circle in pixels: centre ``(u, v)`` and ``radius``."""

    u: float
    v: float
    radius: float


@dataclasses.dataclass(frozen=True)
class SphereFit:
    """Result of a sphere fit: ``centre`` ``float64[3]`` and ``radius`` (units of the points),
    the number of inliers and the RMS geometric residual over them."""

    centre: np.ndarray
    radius: float
    num_inliers: int
    rms: float


# ---------------------------------------------------------------------------- 2-D: masks and circles
def mask_bbox(mask: np.ndarray) -> Optional[Tuple[int, int, int, int]]:
    """``bool[H, W]`` -> ``(x, y, w, h)`` of its non-zero pixels, or ``None`` for an empty mask.

    Uses ``cv2.boundingRect`` on a zero-copy ``uint8`` view of a contiguous mask.
    """
    view = _as_u8(mask)
    x, y, w, h = cv2.boundingRect(view)
    if w == 0 or h == 0:
        return None
    return int(x), int(y), int(w), int(h)


def _as_u8(mask: np.ndarray) -> np.ndarray:
    mask = np.ascontiguousarray(mask)
    return mask.view(np.uint8) if mask.dtype == bool else (mask != 0).astype(np.uint8)


def min_enclosing_circle(mask: np.ndarray, offset: Tuple[float, float] = (0.0, 0.0)) -> Optional[Circle]:
    """The smallest circle enclosing every pixel centre of ``mask`` (``bool[H, W]``).

    Computed by OpenCV on the convex hull of the outer contours: ``minEnclosingCircle`` is
    O(n^3) on the ordered points of ``findContours`` in some OpenCV builds, and the enclosing
    circle of a point set equals that of its hull. All outer contours are pooled, so a mask
    split in pieces (e.g. by a branch) gets the circle around all of them. ``offset`` ``(u0, v0)``
    is added to the centre (for masks cropped out of a larger image). Empty mask -> ``None``.
    """
    contours, _ = cv2.findContours(_as_u8(mask), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    points = contours[0] if len(contours) == 1 else np.concatenate(contours, axis=0)
    hull = cv2.convexHull(points)
    (u, v), radius = cv2.minEnclosingCircle(hull)
    return Circle(float(u) + offset[0], float(v) + offset[1], float(radius))


def squared_distance_grid(height: int, width: int, u: float, v: float) -> np.ndarray:
    """``float32[height, width]``: squared distance of every pixel centre from ``(u, v)``."""
    du = np.arange(width, dtype=np.float32) - np.float32(u)
    dv = np.arange(height, dtype=np.float32) - np.float32(v)
    return dv[:, None] * dv[:, None] + du[None, :] * du[None, :]


def _radius2(radius: float) -> float:
    # a small tolerance keeps the pixels that define a minimum enclosing circle inside it
    return radius * radius + 1e-4 * max(radius, 1.0)


def circle_mask(height: int, width: int, circle: Circle, radius_scale: float = 1.0) -> np.ndarray:
    """``bool[height, width]``: the pixels whose centre lies within ``radius_scale * circle.radius``."""
    return squared_distance_grid(height, width, circle.u, circle.v) <= _radius2(circle.radius * radius_scale)


def disc_pixel_count(circle: Circle) -> int:
    """Number of pixel centres (integer lattice points) inside ``circle``, wherever it lies
    (also outside any image); the same count :func:`circle_mask` would give on an unbounded grid."""
    r2 = _radius2(circle.radius)
    reach = np.sqrt(r2)
    rows = np.arange(np.ceil(circle.v - reach), np.floor(circle.v + reach) + 1.0)
    half = np.sqrt(np.maximum(r2 - (rows - circle.v) ** 2, 0.0))
    counts = np.floor(circle.u + half) - np.ceil(circle.u - half) + 1.0
    return int(np.maximum(counts, 0).sum())


def mask_circle_iou(mask: np.ndarray, circle: Circle, disc: Optional[np.ndarray] = None) -> float:
    """IoU of ``mask`` (``bool[H, W]``) and the pixel disc of ``circle``.

    The disc is counted in full even where it reaches outside the image, so an apple cut by
    the image border scores like one occluded by the border (the robot cannot see it whole
    either). ``disc`` may pass the precomputed ``circle_mask`` of the mask's shape.
    """
    if disc is None:
        disc = circle_mask(mask.shape[0], mask.shape[1], circle)
    inter = int(np.count_nonzero(mask & disc))
    union = disc_pixel_count(circle) + int(np.count_nonzero(mask)) - inter
    return inter / union if union > 0 else 0.0


# ---------------------------------------------------------------------------- depth
def robust_disc_depth(
    depth: np.ndarray,
    mask: np.ndarray,
    circle: Circle,
    disc_fraction: float = 0.3,
    min_valid_px: int = 5,
    statistic: str = "median",
    central_disc: Optional[np.ndarray] = None,
) -> Tuple[Optional[float], int, str]:
    """A robust depth of the visible fruit surface near the circle centre.

    Takes the valid depth (``> 0``) of the mask pixels inside the central disc of radius
    ``disc_fraction * circle.radius``; when fewer than ``min_valid_px`` are there (holes, a
    leaf), falls back to all valid mask pixels. ``statistic`` is ``"median"`` or ``"trimmed"``
    (mean of the 25-75 % quantile band).

    The value is a *surface* depth: on a sphere of radius R the median over a disc of radius
    ``a`` lies ``R (1 - sqrt(1 - a^2 / (2 R^2)))`` behind the apex, i.e. 0.023 R (< 1 mm for
    apples) at the default ``disc_fraction=0.3``.

    Args:
        depth: ``float32[H, W]`` metres, 0 = no depth.
        mask: ``bool[H, W]``.
        central_disc: the precomputed ``bool[H, W]`` central disc (then ``disc_fraction`` is unused).
    Returns:
        ``(z or None, number of pixels used, "disc" | "mask" | "none")``.
    """
    valid = mask & (depth > 0)
    if central_disc is None:
        radius = max(circle.radius * disc_fraction, 1.0)
        central_disc = circle_mask(mask.shape[0], mask.shape[1], Circle(circle.u, circle.v, radius))
    values = depth[valid & central_disc]
    if values.size >= min_valid_px:
        return _statistic(values, statistic), int(values.size), "disc"
    values = depth[valid]
    if values.size >= max(1, min_valid_px):
        return _statistic(values, statistic), int(values.size), "mask"
    return None, int(values.size), "none"


def _statistic(values: np.ndarray, statistic: str) -> float:
    if statistic == "median":  # np.partition: np.median's generic machinery costs more than the work here
        k = values.size // 2
        if values.size % 2:
            return float(np.partition(values, k)[k])
        part = np.partition(values, (k - 1, k))
        return float(0.5 * (float(part[k - 1]) + float(part[k])))
    if statistic == "trimmed":
        lo, hi = np.quantile(values, [0.25, 0.75])
        band = values[(values >= lo) & (values <= hi)]
        if band.size == 0:  # two values: the band between their quartiles holds neither
            return _statistic(values, "median")
        return float(band.mean(dtype=np.float64))  # float64: a float32 sum of huge values overflows
    raise ValueError(f"unknown depth statistic {statistic!r}; expected 'median' or 'trimmed'")


def sphere_radius_from_circle(radius_px: float, focal_px: float, surface_depth: float) -> float:
    """Radius of a sphere from its image circle and the depth of its front-most point.

    A sphere of radius R whose centre lies at distance D on the ray projects to a circle of
    radius ``r = f tan(asin(R / D))``; with ``t = r / f`` and the apex depth ``zs = D - R`` this
    solves to ``R = t zs (t + sqrt(1 + t^2))``. Same unit as ``surface_depth``.
    """
    t = radius_px / focal_px
    return float(t * surface_depth * (t + np.sqrt(1.0 + t * t)))


# ---------------------------------------------------------------------------- 3-D: spheres
def _algebraic_sphere(points: np.ndarray) -> Optional[Tuple[np.ndarray, float]]:
    """Linear least squares of ``|p|^2 = 2 c.p + d`` over ``float64[M, 3]`` points (M >= 4)."""
    a = np.concatenate([2.0 * points, np.ones((len(points), 1))], axis=1)
    b = (points * points).sum(axis=1)
    sol, _, rank, _ = np.linalg.lstsq(a, b, rcond=None)
    if rank < 4:
        return None
    centre = sol[:3]
    r2 = sol[3] + centre @ centre
    if not np.isfinite(r2) or r2 <= 0:
        return None
    return centre, float(np.sqrt(r2))


def fit_sphere_lstsq(points: np.ndarray, iterations: int = 8) -> Optional[SphereFit]:
    """Least-squares sphere through ``float[M, 3]`` points (M >= 4).

    The algebraic fit seeds a few Gauss-Newton steps on the geometric distance
    ``| |p - c| - R |``, which is unbiased on partial caps where the algebraic fit is not.
    Returns ``None`` for degenerate input (fewer than 4 points, all coplanar).
    """
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if len(points) < 4:
        return None
    seed = _algebraic_sphere(points)
    if seed is None:
        return None
    centre, radius = seed
    params = np.array([*centre, radius])
    for _ in range(iterations):
        diff = points - params[:3]
        dist = np.linalg.norm(diff, axis=1)
        dist = np.where(dist > 0, dist, 1e-12)
        residual = dist - params[3]
        jac = np.concatenate([-diff / dist[:, None], -np.ones((len(points), 1))], axis=1)
        try:  # normal equations of a 4-parameter problem: far cheaper than lstsq per step
            step = np.linalg.solve(jac.T @ jac, -(jac.T @ residual))
        except np.linalg.LinAlgError:
            return None
        params = params + step
        if np.abs(step).max() < 1e-9:
            break
    residual = np.linalg.norm(points - params[:3], axis=1) - params[3]
    if not np.all(np.isfinite(params)) or params[3] <= 0:
        return None
    return SphereFit(params[:3].copy(), float(params[3]), len(points), float(np.sqrt(np.mean(residual**2))))


def _batch_spheres_from_4(samples: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Exact spheres through each of ``float64[K, 4, 3]`` point quadruples -> centres ``[K, 3]``,
    radii ``[K]`` (NaN for degenerate quadruples)."""
    p0 = samples[:, 0]
    rows = samples[:, 1:] - p0[:, None, :]  # [K, 3, 3]
    rhs = 0.5 * ((samples[:, 1:] ** 2).sum(-1) - (p0**2).sum(-1)[:, None])  # [K, 3]
    det = np.linalg.det(rows)
    ok = np.abs(det) > 1e-15
    centres = np.full((len(samples), 3), np.nan)
    if ok.any():
        centres[ok] = np.linalg.solve(rows[ok], rhs[ok][..., None])[..., 0]
    radii = np.linalg.norm(centres - p0, axis=1)
    return centres, radii


def fit_sphere_ransac(
    points: np.ndarray,
    radius_range: Tuple[float, float] = (0.025, 0.060),
    inlier_threshold: float = 0.003,
    iterations: int = 100,
    min_inliers: int = 20,
    max_points: int = 400,
    viewpoint: Optional[np.ndarray] = np.zeros(3),
    rng: Optional[np.random.Generator] = None,
) -> Optional[SphereFit]:
    """RANSAC sphere fit with a physical radius gate, refined by least squares on the inliers.

    Hypotheses are exact spheres through 4 random points; those with a radius outside
    ``radius_range`` or (when ``viewpoint`` is given) a centre nearer the camera than the mean
    point are rejected before scoring, since the camera sees the outside of the fruit. The
    best hypothesis by inlier count (distance to the surface below ``inlier_threshold``) is
    refined with :func:`fit_sphere_lstsq` on its inliers; the refined radius must pass the
    gate too.

    Args:
        points: ``float[M, 3]`` (metres for the default gate and threshold).
        max_points: points are randomly subsampled to this many for speed.
        rng: random generator (a fixed seed by default, so results are reproducible).
    Returns:
        A :class:`SphereFit`, or ``None`` when no gated sphere has ``min_inliers`` inliers.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if len(points) < max(4, min_inliers):
        return None
    if len(points) > max_points:
        points = points[rng.choice(len(points), max_points, replace=False)]
    # Quadruples with a repeated point are degenerate and dropped by the determinant test.
    idx = rng.integers(0, len(points), size=(iterations, 4))
    centres, radii = _batch_spheres_from_4(points[idx])
    lo, hi = radius_range
    ok = np.isfinite(radii) & (radii >= lo) & (radii <= hi)
    if viewpoint is not None:
        mean_dist = np.linalg.norm(points.mean(axis=0) - viewpoint)
        ok &= np.linalg.norm(centres - viewpoint, axis=1) > mean_dist
    if not ok.any():
        return None
    centres, radii = centres[ok], radii[ok]
    # [K, M] distances from each hypothesis surface; K <= iterations, M <= max_points.
    # |p - c|^2 = |p|^2 - 2 p.c + |c|^2 as one matmul instead of a [K, M, 3] difference.
    sq = (points**2).sum(1)[None, :] - 2.0 * centres @ points.T + (centres**2).sum(1)[:, None]
    dist = np.abs(np.sqrt(np.maximum(sq, 0.0)) - radii[:, None])
    counts = (dist < inlier_threshold).sum(axis=1)
    best = int(np.argmax(counts))
    if counts[best] < min_inliers:
        return None
    inliers = points[dist[best] < inlier_threshold]
    refined = fit_sphere_lstsq(inliers)
    if refined is not None and lo <= refined.radius <= hi:
        # one more round: re-select inliers of the refined sphere
        dist_ref = np.abs(np.linalg.norm(points - refined.centre, axis=1) - refined.radius)
        inliers2 = points[dist_ref < inlier_threshold]
        again = fit_sphere_lstsq(inliers2) if len(inliers2) >= min_inliers else None
        if again is not None and lo <= again.radius <= hi:
            return again
        return refined
    centre, radius = centres[best], float(radii[best])
    resid = dist[best][dist[best] < inlier_threshold]
    return SphereFit(centre, radius, int(counts[best]), float(np.sqrt(np.mean(resid**2))))


def fit_sphere_in_cone(points: np.ndarray, ray: np.ndarray, half_angle: float) -> Optional[SphereFit]:
    """Sphere inscribed in the viewing cone of its silhouette, placed by the depth points.

    The camera sees a sphere of radius R whose centre lies at distance D along the unit ``ray``
    as a cone of half-angle ``alpha`` with ``R = D sin(alpha)``; the silhouette (the enclosing
    circle) fixes ``ray`` and ``alpha``, leaving one unknown. Each point ``p`` on the front
    surface gives it in closed form (the larger root of ``|p - D ray| = D sin(alpha)``), and the
    median over the points is the estimate: no iterations, and robust to the depth bias real
    time-of-flight cameras show at grazing angles, which makes free fits too small.

    Args:
        points: ``float[M, 3]`` on the visible surface.
        ray: ``float[3]`` direction of the silhouette's centre (normalised here).
        half_angle: of the silhouette cone, radians.
    Returns:
        :class:`SphereFit` (``rms`` over all points), or ``None`` if no point lies in the cone.
    """
    points = np.asarray(points, np.float64).reshape(-1, 3)
    ray = np.asarray(ray, np.float64) / np.linalg.norm(ray)
    sin_a = float(np.sin(half_angle))
    along = points @ ray
    norm2 = (points * points).sum(axis=1)
    one_minus = 1.0 - sin_a * sin_a
    disc = along * along - one_minus * norm2
    ok = disc >= 0
    if not ok.any():
        return None
    distances = (along[ok] + np.sqrt(disc[ok])) / one_minus
    distance = float(np.median(distances))
    centre, radius = distance * ray, distance * sin_a
    residual = np.linalg.norm(points - centre, axis=1) - radius
    return SphereFit(centre, radius, int(ok.sum()), float(np.sqrt(np.mean(residual**2))))
