"""Fruit size and centre estimators, one registry: ``name -> estimator(context) -> SizeEstimate | None``.

:func:`pomona.localize.localize` runs the estimator that :class:`~pomona.localize.LocalizeConfig`
names (``size_estimator``); when it gives no result, or one outside the fruit-size prior
(``radius_range_m``), the circle model is used instead and the apple says why (``size_note``), so a
size never comes silently from another estimator than the one asked for (``size_source`` names
the one that produced it).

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
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, Optional, Tuple

import cv2
import numpy as np

from pomona.ops.geometry import fit_sphere_in_cone, fit_sphere_ransac
from pomona.ops.sizing import centre_distance, fit_silhouette

__all__ = ["SizeContext", "SizeEstimate", "SIZE_ESTIMATORS", "register_size_estimator", "estimate_size"]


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
        return fn

    return decorator


def estimate_size(name: str, context: SizeContext) -> Tuple[SizeEstimate, str, Optional[str]]:
    """Run estimator ``name``; ``(estimate, source, note)``.

    ``source`` is the estimator that produced the estimate: ``name``, or ``"circle"`` when ``name``
    gave none or one outside the prior (``note`` then says which and why; else ``None``).
    """
    estimate = SIZE_ESTIMATORS[name](context)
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
    cone = fit_silhouette(ctx.mask, ctx.intrinsics, ctx.offset, ctx.image_size, edge_px=ctx.config.edge_px)
    if cone is None:
        return None
    sin_half = cone.sin_half_angle
    distance, used, _ = centre_distance(ctx.mask, ctx.depth, ctx.offset, ctx.intrinsics, cone.axis, sin_half,
                                        erode_px=ctx.config.sphere_erode_px)
    if distance is None:
        return None
    axes = None
    if cone.tan_axes is not None:
        axes = tuple(float(2.0 * distance * np.sin(np.arctan(t))) for t in cone.tan_axes)
    return SizeEstimate(distance * cone.axis, float(2.0 * distance * sin_half), axes, used)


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
