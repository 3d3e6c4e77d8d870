"""Fruit size and centre estimators, one registry: ``name -> estimator(context) -> SizeEstimate | None``.

:func:`pomona.localize.localize` runs the estimator that :class:`~pomona.localize.LocalizeConfig`
names (``size_estimator``); when it gives no result, or one outside the fruit-size prior
(``radius_range_m``), the circle model is used instead and the apple says why (``size_note``), so a
size never comes silently from another estimator than the one asked for (``size_source`` names
the one that produced it). An estimator may also have a batch form (:data:`BATCH_ESTIMATORS`,
run by :func:`estimate_sizes`) that sizes all apples of a frame in one call with the same results;
``silhouette`` has one (:func:`~pomona.ops.sizing.fit_silhouettes`).

The estimators (compared on real and synthetic frames by ``pomona experiment sizing``):

``silhouette`` (default of the robust method)
    The perspective silhouette model of :mod:`pomona.ops.sizing`: a circle fitted to the rays of
    the fruit's own outline (convex hull part, image border dropped) in the plane perpendicular to
    the viewing cone, so off-axis fruit are not stretched; ``R = d sin(theta)`` with ``d`` the
    distance to the *centre* from the depth-consistent median of closed-form per-point distances
    over the mask eroded by the edge error. Also reports the two axes of an ellipse fitted to the
    same outline (``axes_m``) when at least 3/4 of the outline is the fruit's own.
``circle`` (the paper's method)
    The minimum enclosing circle of the mask in the image, and the surface depth at its centre:
    ``R = t z (t + sqrt(1 + t^2))`` with ``t = r / f``. Overestimates with stems, leaves or
    neighbours in the mask and off the optical axis.
``cone``
    The sphere inscribed in the enclosing circle's viewing cone, placed by the median of the
    closed-form per-point distances (the earlier ``sphere_model="cone"`` fit).
``free``
    RANSAC + least squares over all four sphere parameters on the mask's 3D points (earlier
    ``sphere_model="free"``): needs clean, dense depth; too small on time-of-flight data, whose
    grazing-angle points lie too deep.
``naive``
    Mask width in pixels x surface depth / f (a reference line for the comparison).

Lens distortion is part of the camera model (:class:`~pomona.camera.Intrinsics` ``model`` /
``coeffs``): the silhouette and sphere fits deproject through it, so the outline is undistorted
before the fit; coefficients 0 give exactly the pinhole result. :func:`calibrate_from_spheres`
self-calibrates the focal length, and optionally the radial coefficient ``k1``, from reference
spheres of known diameter in the frame (see there for how many constraints they give).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np

from pomona.errors import CameraError, DataError
from pomona.ops.geometry import fit_sphere_in_cone, fit_sphere_ransac
from pomona.ops.sizing import Silhouette, centre_distance, fit_silhouettes

__all__ = ["SizeContext", "SizeEstimate", "SIZE_ESTIMATORS", "BATCH_ESTIMATORS", "register_size_estimator",
           "estimate_size", "estimate_sizes",
           "SphereCalibration", "radial_elongation", "calibrate_from_spheres"]


@dataclasses.dataclass
class SizeContext:
    """What an estimator may use for one apple.

    Attributes:
        mask: ``bool[h, w]`` window of the apple's mask; ``depth`` the same window of the frame's
            depth (metres, 0 = none); ``offset`` = ``(u0, v0)`` of the window in the frame.
        intrinsics: of the frame; ``image_size`` ``(width, height)`` of the frame.
        centre_px, radius_px: the minimum enclosing circle (frame pixels).
        surface_depth: the apple's robust surface depth (metres).
        picking_point: ``float[3]`` surface point on the ray through the circle centre.
        config: the :class:`~pomona.localize.LocalizeConfig`.
    """

    mask: np.ndarray
    depth: np.ndarray
    offset: Tuple[int, int]
    intrinsics: Any
    image_size: Tuple[int, int]
    centre_px: Tuple[float, float]
    radius_px: float
    surface_depth: float
    picking_point: np.ndarray
    config: Any

    @property
    def ray(self) -> np.ndarray:
        """Unit ray through the picking point."""
        return self.picking_point / np.linalg.norm(self.picking_point)


@dataclasses.dataclass
class SizeEstimate:
    """Fruit centre ``float[3]`` (metres), diameter and, when the outline shows them, the two
    axes ``(major, minor)`` of the silhouette; ``points`` = depth readings used."""

    centre: np.ndarray
    diameter_m: float
    axes_m: Optional[Tuple[float, float]] = None
    points: int = 0


Estimator = Callable[[SizeContext], Optional[SizeEstimate]]
#: name -> estimator; see the module docstring.
SIZE_ESTIMATORS: Dict[str, Estimator] = {}
#: Estimators that fit a 3-D size and are held to the fruit-size prior ``radius_range_m``.
PRIOR_GATED = ("silhouette", "cone", "free")


def register_size_estimator(name: str) -> Callable[[Estimator], Estimator]:
    def decorator(fn: Estimator) -> Estimator:
        SIZE_ESTIMATORS[name] = fn
        BATCH_ESTIMATORS.pop(name, None)  # a batch form of the estimator this one replaces is not its
        return fn

    return decorator


BatchEstimator = Callable[[Sequence[SizeContext]], List[Optional[SizeEstimate]]]
#: name -> an estimator of the same name that sizes several apples of a frame in one call (same
#: estimates as one call each, faster); :func:`estimate_sizes` uses it where there is one.
BATCH_ESTIMATORS: Dict[str, BatchEstimator] = {}


def estimate_size(name: str, context: SizeContext) -> Tuple[SizeEstimate, str, Optional[str]]:
    """Run estimator ``name``; ``(estimate, source, note)``.

    ``source`` is the estimator that produced the estimate: ``name``, or ``"circle"`` when ``name``
    gave none or one outside the prior (``note`` then says which and why; else ``None``).
    """
    return estimate_sizes(name, [context])[0]


def estimate_sizes(name: str, contexts: Sequence[SizeContext]) -> List[Tuple[SizeEstimate, str, Optional[str]]]:
    """:func:`estimate_size` of every context (the apples of one frame), in one call of the
    estimator's batch form where :data:`BATCH_ESTIMATORS` has one."""
    if name in BATCH_ESTIMATORS:
        estimates = BATCH_ESTIMATORS[name](contexts)
    else:
        estimates = [SIZE_ESTIMATORS[name](context) for context in contexts]
    return [_checked(name, estimate, context) for estimate, context in zip(estimates, contexts)]


def _checked(name: str, estimate: Optional[SizeEstimate], context: SizeContext):
    note = None
    if estimate is None:
        note = f"{name}: no estimate (too little outline or depth); circle model used"
    elif name in PRIOR_GATED and not _within_prior(estimate.diameter_m, context.config):
        lo, hi = context.config.radius_range_m
        note = (f"{name}: diameter {1000 * estimate.diameter_m:.0f} mm outside the fruit-diameter prior "
                f"{2000 * lo:.0f}-{2000 * hi:.0f} mm; circle model used")
        estimate = None
    if estimate is None:
        return _circle(context), "circle", note
    return estimate, name, None


def _within_prior(diameter: float, config: Any) -> bool:
    lo, hi = config.radius_range_m
    return bool(np.isfinite(diameter) and 2 * lo <= diameter <= 2 * hi)


@register_size_estimator("circle")
def _circle(ctx: SizeContext) -> SizeEstimate:
    focal = 0.5 * (ctx.intrinsics.fx + ctx.intrinsics.fy)
    t = ctx.radius_px / focal
    radius = t * ctx.surface_depth * (t + np.sqrt(1.0 + t * t))  # = sphere_radius_from_circle
    return SizeEstimate(ctx.picking_point + ctx.ray * radius, float(2.0 * radius))


@register_size_estimator("naive")
def _naive(ctx: SizeContext) -> Optional[SizeEstimate]:
    _, _, width, _ = cv2.boundingRect(ctx.mask.astype(np.uint8))
    radius = 0.5 * width * ctx.surface_depth / float(ctx.intrinsics.fx)
    return SizeEstimate(ctx.picking_point + ctx.ray * radius, float(2.0 * radius))


def _depth_points(ctx: SizeContext) -> Optional[np.ndarray]:
    core = ctx.mask
    if ctx.config.sphere_erode_px > 0:
        kernel = np.ones((3, 3), np.uint8)
        core = cv2.erode(ctx.mask.astype(np.uint8), kernel, iterations=ctx.config.sphere_erode_px) > 0
    vs, us = np.nonzero(core & (ctx.depth > 0))
    if len(us) < 20:
        return None
    if len(us) > ctx.config.sphere_max_points:  # an even subset: the fits need hundreds, not thousands
        keep = np.linspace(0, len(us) - 1, ctx.config.sphere_max_points).astype(np.int64)
        vs, us = vs[keep], us[keep]
    return ctx.intrinsics.deproject(us + ctx.offset[0], vs + ctx.offset[1], ctx.depth[vs, us])


@register_size_estimator("cone")
def _cone(ctx: SizeContext) -> Optional[SizeEstimate]:
    points = _depth_points(ctx)
    if points is None:
        return None
    ray, half_angle = _enclosing_cone(ctx.intrinsics, ctx.centre_px, ctx.radius_px)
    fit = fit_sphere_in_cone(points, ray, half_angle)
    return None if fit is None else SizeEstimate(fit.centre, float(2.0 * fit.radius), points=fit.num_inliers)


@register_size_estimator("free")
def _free(ctx: SizeContext) -> Optional[SizeEstimate]:
    points = _depth_points(ctx)
    if points is None:
        return None
    cfg = ctx.config
    fit = fit_sphere_ransac(points, radius_range=cfg.radius_range_m, inlier_threshold=cfg.ransac_threshold_m,
                            iterations=cfg.ransac_iterations)
    return None if fit is None else SizeEstimate(fit.centre, float(2.0 * fit.radius), points=fit.num_inliers)


@register_size_estimator("silhouette")
def _silhouette(ctx: SizeContext) -> Optional[SizeEstimate]:
    return _silhouettes([ctx])[0]


def _silhouettes(contexts: Sequence[SizeContext]) -> List[Optional[SizeEstimate]]:
    """The silhouette estimate of every context; the outlines of the contexts that share a frame
    (intrinsics, image size, ``edge_px``) are fitted together (:func:`fit_silhouettes`)."""
    groups: Dict[Tuple[int, Tuple[int, int], float], List[int]] = {}
    for k, ctx in enumerate(contexts):
        groups.setdefault((id(ctx.intrinsics), tuple(ctx.image_size), float(ctx.config.edge_px)), []).append(k)
    cones: List[Optional[Silhouette]] = [None] * len(contexts)
    for members in groups.values():
        first = contexts[members[0]]
        fitted = fit_silhouettes([contexts[k].mask for k in members], first.intrinsics,
                                 [contexts[k].offset for k in members], first.image_size, edge_px=first.config.edge_px)
        for k, cone in zip(members, fitted):
            cones[k] = cone
    return [None if cone is None else _silhouette_estimate(ctx, cone) for ctx, cone in zip(contexts, cones)]


def _silhouette_estimate(ctx: SizeContext, cone: Silhouette) -> Optional[SizeEstimate]:
    sin_half = cone.sin_half_angle
    distance, used, _ = centre_distance(ctx.mask, ctx.depth, ctx.offset, ctx.intrinsics, cone.axis, sin_half,
                                        erode_px=ctx.config.sphere_erode_px)
    if distance is None:
        return None
    axes = None
    if cone.tan_axes is not None:
        axes = tuple(float(2.0 * distance * np.sin(np.arctan(t))) for t in cone.tan_axes)
    return SizeEstimate(distance * cone.axis, float(2.0 * distance * sin_half), axes, used)


BATCH_ESTIMATORS["silhouette"] = _silhouettes


def _enclosing_cone(intr, centre_px, radius_px) -> Tuple[np.ndarray, float]:
    """Unit ray through the enclosing circle's centre and the cone half-angle, averaged over four
    rim points (deprojected, so lens distortion is accounted for)."""
    u, v = centre_px
    rim_u = np.array([u + radius_px, u - radius_px, u, u])
    rim_v = np.array([v, v, v + radius_px, v - radius_px])
    ray = intr.deproject(u, v, 1.0)
    ray = ray / np.linalg.norm(ray)
    rims = intr.deproject(rim_u, rim_v, np.ones(4))
    rims = rims / np.linalg.norm(rims, axis=1, keepdims=True)
    half_angle = float(np.mean(np.arccos(np.clip(rims @ ray, -1.0, 1.0))))
    return ray, half_angle


# ---------------------------------------------------------------------------- self-calibration
@dataclasses.dataclass(frozen=True)
class SphereCalibration:
    """Intrinsics fitted to reference spheres by :func:`calibrate_from_spheres`.

    Attributes:
        intrinsics: the start intrinsics with the fitted ``fx`` (``fy`` keeps its ratio to ``fx``)
            and, when fitted, ``k1`` (``model="brown_conrady"``; the other coefficients kept).
        diameter_m: each sphere's silhouette diameter at those intrinsics.
        elongation: each sphere's signed radial elongation there (:func:`radial_elongation`;
            ``nan`` where its outline shows too little for an ellipse).
        cost: the minimised sum of squares (see :func:`calibrate_from_spheres`).
        constraints, parameters: how many numbers the fit used and fitted.
    """

    intrinsics: Any
    diameter_m: Tuple[float, ...]
    elongation: Tuple[float, ...]
    cost: float
    constraints: int
    parameters: int

    @property
    def k1(self) -> float:
        return float(self.intrinsics.coeffs[0]) if self.intrinsics.model != "none" else 0.0


def radial_elongation(cone: Silhouette) -> float:
    """Signed elongation of a silhouette along the direction away from the optical axis:
    ``(a - b) / mean(a, b) x cos(2 (orientation - radial direction))`` of its ellipse axes, in the
    plane perpendicular to the viewing cone. A sphere seen through the right camera model is round
    there (0) wherever it lies in the image; a wrong radial distortion stretches off-axis spheres
    along (``> 0``) or across (``< 0``) the radius. ``nan`` without ellipse axes."""
    if cone.tan_axes is None or cone.orientation_deg is None:
        return float("nan")
    major, minor = cone.tan_axes
    radial = np.arctan2(cone.axis[1], cone.axis[0])  # in the camera's x-y plane, like orientation_deg
    return float((major - minor) / (0.5 * (major + minor)) * np.cos(2.0 * (np.deg2rad(cone.orientation_deg) - radial)))


def _with_lens(intrinsics: Any, focal: float, k1: Optional[float]) -> Any:
    changes: Dict[str, Any] = {"fx": float(focal), "fy": float(focal) * intrinsics.fy / intrinsics.fx}
    if k1 is not None:
        coeffs = (float(k1),) + tuple(intrinsics.coeffs[1:])
        changes["coeffs"] = coeffs
        changes["model"] = "brown_conrady" if intrinsics.model == "none" else intrinsics.model
        if not any(coeffs):
            changes["model"] = "none"
    return dataclasses.replace(intrinsics, **changes)


def _sphere_fits(masks: Sequence[np.ndarray], depth: np.ndarray, intrinsics: Any, edge_px: float,
                 erode_px: int) -> Tuple[np.ndarray, np.ndarray]:
    """Silhouette diameters (m) and radial elongations of full-frame ``masks`` (NaN where no fit)."""
    size = (int(intrinsics.width), int(intrinsics.height))
    diameters, elongations = np.full(len(masks), np.nan), np.full(len(masks), np.nan)
    cones = fit_silhouettes(masks, intrinsics, None, size, edge_px=edge_px)
    for i, (mask, cone) in enumerate(zip(masks, cones)):
        if cone is None:
            continue
        distance, _, _ = centre_distance(mask, depth, (0, 0), intrinsics, cone.axis, cone.sin_half_angle,
                                         erode_px=erode_px)
        if distance is None:
            continue
        diameters[i] = 2.0 * distance * cone.sin_half_angle
        elongations[i] = radial_elongation(cone)
    return diameters, elongations


def calibrate_from_spheres(
    masks: Sequence[np.ndarray],
    depth: np.ndarray,
    intrinsics: Any,
    diameters_m: Sequence[float],
    fit_k1: bool = False,
    shape_weight: float = 1.0,
    k1_grid: Sequence[float] = tuple(np.round(np.arange(-0.1, 0.601, 0.02), 4)),
    edge_px: float = 0.5,
    erode_px: int = 2,
) -> SphereCalibration:
    """Focal length (and optionally ``k1``) at which the silhouette estimator sizes reference spheres right.

    Each sphere of known diameter ``D`` gives two numbers: its size (residual ``log(D_est / D)``,
    which scales as ``1 / f``) and its shape (:func:`radial_elongation`, 0 for the right lens
    model). Both are relative errors of the outline (one pixel on a radius of ``r`` pixels moves
    each by about ``1 / r``), so they are summed with one weight (``shape_weight`` x the shape
    terms; 0 = sizes only). ``f`` alone is one parameter; ``f`` and ``k1`` are two -- with two
    spheres their two sizes alone determine both exactly, so the shapes are what keep ``k1`` from
    absorbing outline errors (sizes only: ``shape_weight=0``; shown for comparison, not advised).

    ``k1`` is searched on ``k1_grid`` (values the camera model refuses as non-invertible over the
    image are skipped, a finer grid refines the best); for each ``k1`` the best ``f`` follows in
    closed form from the mean log size ratio, iterated. ``cx, cy`` and the other coefficients stay.

    Args:
        masks: full-frame ``bool[H, W]`` masks of the spheres (fully visible); ``depth`` ``float[H, W]``
            metres (0 = none); ``intrinsics`` the start (:class:`~pomona.camera.Intrinsics`).
        diameters_m: the spheres' true diameters.
    Raises:
        DataError: no spheres, a mask whose silhouette or depth gives no size, or lengths that differ.
    """
    masks = [np.asarray(m, bool) for m in masks]
    truth = np.asarray(diameters_m, np.float64)
    if not masks or len(masks) != truth.size:
        raise DataError(f"calibrate_from_spheres needs one diameter per mask, got {len(masks)} masks and "
                        f"{truth.size} diameters")
    if not np.all(np.isfinite(truth) & (truth > 0)):
        raise DataError(f"sphere diameters must be positive, got {truth.tolist()}")

    def evaluate(focal: float, k1: Optional[float]):
        intr = _with_lens(intrinsics, focal, k1)
        for _ in range(4):  # f from the mean log ratio (exact for the pinhole, converges with distortion)
            diameters, elongations = _sphere_fits(masks, depth, intr, edge_px, erode_px)
            bad = np.flatnonzero(~np.isfinite(diameters))
            if bad.size:
                raise DataError(f"sphere {int(bad[0])}: no silhouette size (too little outline or depth) at "
                                f"fx={intr.fx:.1f}, k1={0.0 if k1 is None else k1:g}")
            step = float(np.exp(np.mean(np.log(diameters / truth))))
            intr = _with_lens(intrinsics, intr.fx * step, k1)
            if abs(step - 1.0) < 1e-5:
                break
        diameters, elongations = _sphere_fits(masks, depth, intr, edge_px, erode_px)
        shape = elongations[np.isfinite(elongations)]
        cost = float(np.sum(np.log(diameters / truth) ** 2) + shape_weight * np.sum(shape**2))
        return cost, intr, diameters, elongations

    focal0 = float(intrinsics.fx)
    if not fit_k1:
        best = evaluate(focal0, None)
    else:
        def search(grid):
            found = None
            for k1 in grid:
                try:
                    trial = evaluate(focal0, float(k1))
                except CameraError:  # this k1 folds the image: not a lens
                    continue
                if found is None or trial[0] < found[0]:
                    found = trial
            return found

        grid = np.asarray(k1_grid, np.float64)
        best = search(grid)
        if best is None:
            raise DataError(f"no k1 on the grid {grid.tolist()} gives an invertible lens model")
        step = float(np.min(np.diff(np.unique(grid)))) if grid.size > 1 else 0.0
        if step > 0:
            k = best[1].coeffs[0] if best[1].model != "none" else 0.0
            finer = search(k + np.linspace(-step, step, 9))
            if finer is not None and finer[0] < best[0]:
                best = finer
    cost, intr, diameters, elongations = best
    return SphereCalibration(intrinsics=intr, diameter_m=tuple(float(d) for d in diameters),
                             elongation=tuple(float(e) for e in elongations), cost=cost,
                             constraints=int(truth.size + (np.count_nonzero(np.isfinite(elongations))
                                                           if shape_weight > 0 else 0)),
                             parameters=2 if fit_k1 else 1)
