"""Instance masks + an RGB-D frame -> apples with a pickable decision and a 3D picking point.

Two methods, switched by :class:`LocalizeConfig`:

``method="paper"`` is section 2.2 of the segmentation paper, step by step: OpenCV's minimum
enclosing circle of the mask; keep apples with IoU(mask, circle) >= 0.5 (less occluded);
the circle centre pixel must lie on the mask (not on a leaf or branch); ``z`` is the depth at
that single pixel, and ``(x, y)`` follow from Eq. 12-13 through ``Intrinsics.deproject``
(which also undoes lens distortion when the intrinsics carry it).

``method="robust"`` keeps the same 2-D checks, plus three: at least ``centre_coverage`` of the
central disc must be mask; a mask touching the image border (within ``border_px``) is
``cut_by_border``, since the centre of a cut silhouette is not the fruit's; and a mask that
covers several fruit (shape or depth evidence, :mod:`pomona.ops.merge`) is ``merged`` and, where
it splits into fruit-shaped parts, each part is localized as an apple of its own (``split_from``
names the mask it came from; it gets the next free ``index``). It reads depth as the median
of the valid depth of the mask pixels in the central disc (radius ``disc_fraction`` x circle
radius), falling back to all mask pixels when the disc has fewer than ``min_valid_px`` readings,
so holes at the centre pixel and single flying pixels do not matter.

In both methods the picking point is the circle centre deprojected at that depth: a point on
the *visible surface* of the fruit (the point the gripper meets first), not the fruit centre.
The robust z is that surface depth too, with a bias of 0.023 R behind the apex (< 1 mm for
apples; see :func:`~pomona.ops.geometry.robust_disc_depth`); nothing is subtracted or added.

Fruit centre and diameter come from the size estimator ``size_estimator`` names (see
:mod:`pomona.sizing`; default: ``"silhouette"`` for the robust method -- the perspective
silhouette ``R = d sin(theta)`` with ``d`` the distance to the fruit centre from depth-consistent
readings of the eroded mask -- and the paper's ``"circle"`` model for ``method="paper"``; the
older ``sphere_fit=True`` selects ``sphere_model`` ``"cone"`` or ``"free"``). The fitted estimators
are held to the fruit-size prior ``radius_range_m`` (``--fruit-diameter-range``, 30-200 mm by
default: wide enough for the 120 mm reference sphere); when one gives no result or one outside
the prior, the circle model is used and ``size_note`` says so -- ``size_source`` always names the
estimator that produced the size, never silently another. ``axes_m`` holds the silhouette's two
axes (major, minor) when the outline shows them.

Approach: ``"ray"`` = along the camera ray through the picking point; ``"normal"`` = from the
picking point to the fitted centre (the surface normal, pointing into the fruit), which falls
back to the ray without a sphere fit.

Working range: ``min_depth_m`` / ``max_depth_m`` (default: none, i.e. the camera's own range) make
apples outside ``out_of_range``; it is a property of the robot, not of the data, and separate
from the background-removal threshold of :mod:`pomona.data.foreground` (the detection paper's
1.2 m, an image operation). :func:`working_range_warning` says when most apples with depth fall
outside it.

Sanity of the result: a pickable apple always has a finite picking point with ``0 < z`` (inside
the working range) and a diameter within ``[min_diameter_m, max_diameter_m]`` (2-25 cm by
default: real apples are 4-12 cm). A size outside that range at the measured depth means the
depth is wrong, most often its unit (a depth PNG in cm read as mm makes every apple 10x too
near and 10x too small; RealSense 0.25 mm units read as mm make them 4x too far and too large):
such an apple is ``implausible_size`` and :func:`depth_unit_warning` turns a majority of them
into one warning about the depth unit. A point or size that is not finite (which valid
intrinsics and depth never give; the check is a last guard) is ``invalid_point`` and its 3D
fields are left ``None``. Degenerate masks are never pickable: a mask whose enclosing circle has
a radius under 1 px is ``too_small`` (whatever ``min_area_px``), and one that reaches two
opposite image borders is ``cut_by_border`` in both methods (the frame cuts it on both sides, so
its circle says nothing about the fruit; e.g. an all-True mask). A detection scoring under
``min_score`` is ``low_score``.

Picking order: pickable apples first; among them front-most first, in depth layers of
``order_depth_bin_m`` (5 cm), and within a layer the least occluded (highest circle IoU)
first; remaining ties by score. Non-pickable apples get ``order=None``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

import cv2
import numpy as np

from pomona.data.frame import RGBDFrame
from pomona.errors import CameraError, ConfigError, DataError, SizeMismatchError
from pomona.ops.geometry import (
    Circle,
    disc_pixel_count,
    mask_bbox,
    min_enclosing_circle,
    robust_disc_depth,
    squared_distance_grid,
)
from pomona.ops.merge import split_by_depth, split_by_shape
from pomona.sizing import SIZE_ESTIMATORS, SizeContext, estimate_sizes

__all__ = [
    "LocalizeConfig", "Apple", "localize", "resize_masks", "picking_order", "depth_unit_warning",
    "working_range_warning", "summary_warnings", "size_estimator_of", "REASONS",
]

#: Why an apple is not pickable, in the order the checks run (the first failing one is reported),
#: each a different thing for a robot to do:
#: ``too_small`` (fewer than ``min_area_px`` pixels, or an enclosing circle under 1 px radius),
#: ``low_score`` (detection score under ``min_score``: look again),
#: ``cut_by_border`` (the mask reaches the image border -- within ``border_px`` for the robust
#: method, two opposite borders for both: move the camera),
#: ``merged`` (one mask covering several fruit, by shape or depth; its parts, where it splits, are
#: localized as apples of their own), ``occluded`` (a partial silhouette: circle IoU under the
#: threshold -- a leaf or branch in front: approach from elsewhere), ``centre_off_apple``,
#: ``no_valid_depth``, ``out_of_range`` (outside ``[min_depth_m, max_depth_m]``),
#: ``invalid_point`` (a picking point, fruit centre or size that is not finite: a last guard),
#: ``implausible_size`` (diameter outside ``[min_diameter_m, max_diameter_m]`` at the measured
#: depth: the depth, most likely its unit, is wrong).
REASONS = ("too_small", "low_score", "cut_by_border", "merged", "occluded", "centre_off_apple", "no_valid_depth",
           "out_of_range", "invalid_point", "implausible_size")
#: ``size_source`` of each size estimator: the family names of the first ``pomona.picking/1`` records.
SIZE_SOURCE = {"cone": "sphere_fit", "free": "sphere_fit"}
#: An enclosing circle smaller than this (pixels; a mask of one or two pixels) has no measurable size.
MIN_RADIUS_PX = 1.0
#: Diameter of a typical apple (metres), the reference of :func:`depth_unit_warning`.
TYPICAL_DIAMETER_M = 0.075
METHODS = ("paper", "robust")
SPHERE_MODELS = ("cone", "free")
APPROACHES = ("ray", "normal")

Vec3 = Tuple[float, float, float]


@dataclasses.dataclass(frozen=True)
class LocalizeConfig:
    """Options of :func:`localize`.

    Attributes:
        method: ``"paper"`` (single centre pixel depth) or ``"robust"`` (median over the central disc).
        iou_threshold: minimum IoU(mask, enclosing circle) of a pickable apple (paper: 0.5).
        min_area_px: masks with fewer pixels are ``too_small``.
        max_depth_m, min_depth_m: the robot's working range: apples farther / nearer than these are
            ``out_of_range`` (``None``: no limit, the default -- the camera's own range). Not the
            background-removal threshold (:mod:`pomona.data.foreground`). Depth 0 means "no
            reading" and is never confused with "too far".
        disc_fraction: radius of the central disc as a fraction of the circle radius (robust).
        min_valid_px: fewest valid depth pixels the disc must hold before falling back to the mask (robust).
        centre_coverage: fraction of the central disc that must be mask (robust; 0 disables).
        border_px: (robust) a mask reaching within this many pixels of the image border is
            ``cut_by_border``: its circle centre is not the fruit's (-1 disables).
        depth_statistic: ``"median"`` or ``"trimmed"`` (interquartile mean) (robust).
        size_estimator: name in :data:`pomona.sizing.SIZE_ESTIMATORS` (``"silhouette"``,
            ``"circle"``, ``"cone"``, ``"free"``, ``"naive"``); ``None`` (default): ``sphere_model``
            when ``sphere_fit``, else ``"circle"`` for the paper's method and ``"silhouette"`` for
            the robust one (:func:`size_estimator_of`).
        sphere_fit: the older switch for the sphere fits: ``size_estimator`` = ``sphere_model``.
        sphere_model: ``"cone"``: the sphere inscribed in the enclosing circle's viewing cone,
            placed along the ray by the median of per-point closed-form distances;
            ``"free"``: RANSAC + least squares over all four sphere parameters.
        radius_range_m: the fruit-size prior (metres of radius; ``--fruit-diameter-range`` gives it
            as diameters): the fitted estimators' sizes outside it are not used (the circle model
            is, and ``size_note`` says so). Default 15-100 mm (diameters 30-200 mm): real apples
            are 40-120 mm and the reference spheres 60 and 120 mm.
        ransac_threshold_m: inlier distance of the sphere fit.
        ransac_iterations: hypotheses tried.
        sphere_erode_px: the sensor's edge error: depth readings this close to the mask edge are
            left out of the size fits (mixed "flying" pixels, colour/depth registration offset).
        edge_px: how far the silhouette edge lies outside the centres of the mask's boundary
            pixels (0.5 for a mask that holds the pixels whose centre is on the fruit).
        sphere_max_points: the fit uses an even subset of at most this many points.
        approach: ``"ray"`` (along the camera ray through the picking point) or ``"normal"``
            (along the fitted surface normal, pointing into the fruit; the ray without a fit).
        order_depth_bin_m: width of the depth layers used for the picking order.
        min_diameter_m, max_diameter_m: an apple whose diameter (sphere fit or circle model) at its
            measured depth lies outside this range is ``implausible_size`` (``None`` disables a
            bound). The defaults, 2 and 25 cm, leave a wide margin around real apples (4-12 cm, and
            a circle model that overestimates a silhouette with a stem or leaf attached) and catch
            a depth in the wrong unit: cm read as mm makes sizes 10x too small, 0.1 mm read as mm
            10x too large (0.25 mm units 4x: caught from 6.3 cm apples up).
        min_score: detections scoring under this are ``low_score`` (``None``: no check).
        split_merged: (robust) look for masks covering several fruit (``merged``) and localize
            the parts of those that split.
        merge_iou: masks whose circle IoU is under this are examined for a shape merge (a round
            fruit scores about 0.8 or more, two touching ones 0.5).
        merge_min_gap_m: least depth gap between the two layers of a depth merge.
        depth_bias_m: the sensor's front-surface bias: subtracted from every depth reading (a
            time-of-flight camera reads fruit a few mm deep by subsurface scattering). Default 0;
            it moves the picking point and centre by itself, the diameter by ``2 R b / d`` only.
    """

    method: str = "robust"
    iou_threshold: float = 0.5
    min_area_px: int = 100
    max_depth_m: Optional[float] = None
    disc_fraction: float = 0.3
    min_valid_px: int = 5
    centre_coverage: float = 0.5
    border_px: int = 0
    depth_statistic: str = "median"
    size_estimator: Optional[str] = None
    sphere_fit: bool = False
    sphere_model: str = "cone"
    radius_range_m: Tuple[float, float] = (0.015, 0.100)
    ransac_threshold_m: float = 0.003
    ransac_iterations: int = 100
    sphere_erode_px: int = 2
    edge_px: float = 0.5
    sphere_max_points: int = 500
    approach: str = "ray"
    order_depth_bin_m: float = 0.05
    min_diameter_m: Optional[float] = 0.02
    max_diameter_m: Optional[float] = 0.25
    min_depth_m: Optional[float] = None
    min_score: Optional[float] = None
    split_merged: bool = True
    merge_iou: float = 0.8
    merge_min_gap_m: float = 0.04
    depth_bias_m: float = 0.0

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ConfigError(f"unknown localization method {self.method!r}; expected one of {METHODS}")
        if self.approach not in APPROACHES:
            raise ConfigError(f"unknown approach {self.approach!r}; expected one of {APPROACHES}")
        if self.sphere_model not in SPHERE_MODELS:
            raise ConfigError(f"unknown sphere model {self.sphere_model!r}; expected one of {SPHERE_MODELS}")
        if self.depth_statistic not in ("median", "trimmed"):
            raise ConfigError(f"unknown depth statistic {self.depth_statistic!r}; expected 'median' or 'trimmed'")
        if not 0.0 <= self.iou_threshold <= 1.0:
            raise ConfigError(f"iou_threshold must lie in [0, 1], got {self.iou_threshold}")
        if not 0.0 < self.disc_fraction <= 1.0:
            raise ConfigError(f"disc_fraction must lie in (0, 1], got {self.disc_fraction}")
        lo, hi = self.radius_range_m
        if not 0 < lo < hi:
            raise ConfigError(f"radius_range_m must be (low, high) with 0 < low < high, got {self.radius_range_m}")
        if self.size_estimator is not None and self.size_estimator not in SIZE_ESTIMATORS:
            raise ConfigError(f"unknown size estimator {self.size_estimator!r}; expected one of "
                              f"{tuple(SIZE_ESTIMATORS)}")
        for name in ("max_depth_m", "min_depth_m"):
            value = getattr(self, name)
            if value is not None and not (np.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a positive number of metres or None, got {value}")
        if self.min_depth_m is not None and self.max_depth_m is not None and self.min_depth_m >= self.max_depth_m:
            raise ConfigError(f"the working range needs min_depth_m ({self.min_depth_m}) below max_depth_m "
                              f"({self.max_depth_m})")
        if self.min_score is not None and not 0.0 <= self.min_score <= 1.0:
            raise ConfigError(f"min_score must lie in [0, 1] or be None, got {self.min_score}")
        if not np.isfinite(self.edge_px) or not 0.0 <= self.edge_px <= 5.0:
            raise ConfigError(f"edge_px must lie in [0, 5] pixels, got {self.edge_px}")
        if not np.isfinite(self.depth_bias_m) or abs(self.depth_bias_m) > 0.1:
            raise ConfigError(f"depth_bias_m must be a few millimetres (|bias| <= 0.1 m), got {self.depth_bias_m}")
        for name in ("min_diameter_m", "max_diameter_m"):
            value = getattr(self, name)
            if value is not None and not (np.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a positive number of metres or None, got {value}")
        if self.min_diameter_m is not None and self.max_diameter_m is not None:
            if self.min_diameter_m >= self.max_diameter_m:
                raise ConfigError(f"min_diameter_m ({self.min_diameter_m}) must be below max_diameter_m "
                                  f"({self.max_diameter_m})")


@dataclasses.dataclass
class Apple:
    """One localized apple. Pixels in the frame's image, 3D in metres in the colour camera frame.

    Attributes:
        index: position of its mask in the input.
        score: detection score (``None`` for ground-truth masks).
        pickable: ``reason is None``.
        reason: ``None`` or one of :data:`REASONS`.
        centre_px: ``(u, v)`` of the minimum enclosing circle; ``radius_px`` its radius.
        circle_iou: IoU(mask, circle).
        area_px: mask pixels.
        depth_m: surface depth used for the picking point; ``depth_source`` says where it came
            from (``"centre_pixel"``, ``"disc"``, ``"mask"``) and ``depth_pixels`` how many readings.
        picking_point: ``(x, y, z)`` on the visible surface, or ``None`` without depth.
        fruit_centre, diameter_m: from the size estimator named by ``size_estimator`` (a name of
            :data:`pomona.sizing.SIZE_ESTIMATORS`); ``size_source`` is its family as in the first
            records: ``"sphere_fit"`` (``cone``, ``free``), ``"circle"``, and the newer
            ``"silhouette"`` and ``"naive"``. ``axes_m`` = ``(major, minor)`` diameters of the
            silhouette when its outline shows them (``"silhouette"`` only); ``size_note`` says
            why the configured estimator was not the one used (``None`` when it was).
        approach: unit vector of the gripper's travel towards the fruit.
        order: rank in the picking order (0 first) for pickable apples, else ``None``.
        box_px: ``(x0, y0, x1, y1)`` enclosing the mask's pixels (x1, y1 one past the last), or
            ``None`` for an empty mask.
        split_from: for a part of a ``merged`` mask, the ``index`` of that mask (the part's own
            ``index`` follows the input masks); ``None`` otherwise.
        part_mask: for such a part, its mask inside ``box_px`` (``bool[y1 - y0, x1 - x0]``); not
            part of :meth:`to_dict` (the record carries it as RLE).
    """

    index: int
    score: Optional[float]
    pickable: bool
    reason: Optional[str]
    centre_px: Optional[Tuple[float, float]]
    radius_px: Optional[float]
    circle_iou: float
    area_px: int
    depth_m: Optional[float] = None
    depth_source: Optional[str] = None
    depth_pixels: int = 0
    picking_point: Optional[Vec3] = None
    fruit_centre: Optional[Vec3] = None
    diameter_m: Optional[float] = None
    size_source: Optional[str] = None
    approach: Optional[Vec3] = None
    order: Optional[int] = None
    box_px: Optional[Tuple[float, float, float, float]] = None
    axes_m: Optional[Tuple[float, float]] = None
    size_estimator: Optional[str] = None
    size_note: Optional[str] = None
    split_from: Optional[int] = None
    part_mask: Optional[np.ndarray] = dataclasses.field(default=None, repr=False, compare=False)

    def to_dict(self) -> Dict[str, Any]:
        """JSON-ready dict (tuples become lists, numbers plain floats); without ``part_mask``."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "part_mask"}
        for key, value in out.items():
            if isinstance(value, tuple):
                out[key] = [float(x) for x in value]
        return out

    def full_part_mask(self, height: int, width: int) -> Optional[np.ndarray]:
        """``part_mask`` pasted into a ``bool[height, width]`` frame, or ``None`` when not a part."""
        if self.part_mask is None or self.box_px is None:
            return None
        x0, y0 = int(self.box_px[0]), int(self.box_px[1])
        out = np.zeros((height, width), bool)
        out[y0 : y0 + self.part_mask.shape[0], x0 : x0 + self.part_mask.shape[1]] = self.part_mask
        return out


# ---------------------------------------------------------------------------- public API
def localize(
    masks: np.ndarray,
    frame: RGBDFrame,
    scores: Optional[Sequence[float]] = None,
    config: Optional[LocalizeConfig] = None,
    boxes: Optional[np.ndarray] = None,
) -> List[Apple]:
    """Localize every masked apple of one frame.

    Args:
        masks: ``bool[N, H', W']`` instance masks (float masks are thresholded at 0.5); when
            ``(H', W')`` differs from the frame's size they are resized to it with
            nearest-neighbour interpolation (same aspect ratio required).
        frame: the RGB-D frame (depth in metres, 0 = none; intrinsics of the colour camera).
            Without depth every apple that passes the 2-D checks is ``no_valid_depth``.
        scores: ``float[N]`` detection scores, or ``None``.
        config: :class:`LocalizeConfig` (default: robust method, silhouette sizing, no working range).
        boxes: optional ``float[N, 4]`` ``x1 y1 x2 y2`` in frame pixels that contain the masks
            (boxes computed from the masks, or Mask R-CNN's, whose masks are pasted inside their
            box); they spare the scan of each full-frame mask for its extent. Mask pixels more
            than 2 px outside its box are ignored.
    Returns:
        One :class:`Apple` per mask, in input order (``order`` gives the picking order), then one
        per part of each ``merged`` mask that split (``split_from`` set, ``index`` counting on).
        Empty input -> ``[]``. A pickable apple always has a finite picking point with
        ``0 < z`` inside the working range and a diameter within the configured range (see :data:`REASONS`).
    Raises:
        DataError: masks that are not boolean / integer / float, or scores or boxes that are not
            finite numbers; :class:`SizeMismatchError` (a DataError) for shapes that disagree.
        CameraError: depth without intrinsics.
    """
    config = config or LocalizeConfig()
    source = frame.frame_id
    masks = np.asarray(masks)
    if masks.dtype.kind not in "biuf":
        raise DataError(f"masks must be boolean, integer or float (0..1), got dtype {masks.dtype}", source)
    if masks.dtype.kind == "f":  # soft masks in 0..1
        masks = masks >= 0.5
    if masks.ndim == 2:
        masks = masks[None]
    if masks.ndim != 3:
        raise SizeMismatchError(f"masks must be [N, H, W], got shape {masks.shape}", source)
    if scores is not None:
        scores = _finite_numbers(scores, "scores", source)
        if scores.ndim != 1 or len(scores) != len(masks):
            raise SizeMismatchError(f"{len(masks)} masks but scores of shape {scores.shape}", source)
    if len(masks) == 0:
        return []
    if frame.height == 0 or frame.width == 0:
        raise SizeMismatchError(f"the frame is empty ({frame.width}x{frame.height} pixels)", source)
    if frame.depth is not None and frame.intrinsics is None:
        raise CameraError("the frame has depth but no intrinsics, so points cannot be deprojected", source)
    if boxes is not None:
        boxes = _finite_numbers(boxes, "boxes", source)
        if boxes.size == 0 or boxes.ndim == 1:
            boxes = boxes.reshape(-1, 4) if boxes.size % 4 == 0 else boxes
        if boxes.ndim != 2 or boxes.shape[1] != 4:
            raise SizeMismatchError(f"boxes must be [N, 4] (x1 y1 x2 y2), got shape {boxes.shape}", source)
        if len(boxes) != len(masks):
            raise SizeMismatchError(f"{len(masks)} masks but {len(boxes)} boxes", source)
        if masks.shape[1:] != (frame.height, frame.width):
            boxes = boxes * np.array([frame.width / masks.shape[2], frame.height / masks.shape[1]] * 2)
    masks = resize_masks(masks, frame.height, frame.width, source=source)
    if config.depth_bias_m and frame.depth is not None:
        depth = np.where(frame.depth > 0, np.maximum(frame.depth - np.float32(config.depth_bias_m), 0), 0)
        frame = dataclasses.replace(frame, depth=depth.astype(np.float32))
    apples: List[Apple] = []
    windows: List[Optional[Tuple[int, int, int, int]]] = []
    mask_of: List[np.ndarray] = []
    pending: List[Tuple[int, Optional[float], np.ndarray, Tuple[float, float, float, float]]] = []
    for i in range(len(masks)):
        score = None if scores is None else float(scores[i])
        apple, window, parts = _localize_one(i, masks[i], frame, score, config, None if boxes is None else boxes[i])
        apples.append(apple)
        windows.append(window)
        mask_of.append(masks[i])
        for part in parts:
            pending.append((i, score, *part))
    for parent, score, part_mask, part_box in pending:  # the parts of merged masks, after all masks
        apple, window, _ = _localize_one(len(apples), part_mask, frame, score, config, np.asarray(part_box),
                                         split=False)
        apple.split_from = parent
        if apple.box_px is not None:
            x0, y0, x1, y1 = (int(v) for v in apple.box_px)
            apple.part_mask = part_mask[y0:y1, x0:x1].copy()
        apples.append(apple)
        windows.append(window)
        mask_of.append(part_mask)
    _add_3d(apples, windows, mask_of, frame, config)
    picking_order(apples, config.order_depth_bin_m)
    return apples


def size_estimator_of(config: LocalizeConfig) -> str:
    """The size estimator ``config`` asks for: ``size_estimator``, else ``sphere_model`` when
    ``sphere_fit``, else ``"circle"`` for the paper's method and ``"silhouette"`` for the robust one."""
    if config.size_estimator is not None:
        return config.size_estimator
    if config.sphere_fit:
        return config.sphere_model
    return "circle" if config.method == "paper" else "silhouette"


def _finite_numbers(values: Any, name: str, source: Any) -> np.ndarray:
    """``values`` as a float64 array, or :class:`DataError` when they are not all finite numbers."""
    try:
        array = np.asarray(values, np.float64)
    except (TypeError, ValueError, OverflowError):
        raise DataError(f"{name} must be numbers, got {type(values).__name__} {_preview(values)}", source) from None
    if not np.isfinite(array).all():
        bad = np.argwhere(~np.isfinite(array))[0]
        raise DataError(f"{name} must be finite, got {array[tuple(bad)]} at index {tuple(int(i) for i in bad)}",
                        source)
    return array


def _preview(values: Any) -> str:
    text = repr(values)
    return text if len(text) <= 60 else text[:57] + "..."


def resize_masks(masks: np.ndarray, height: int, width: int, source: Any = None) -> np.ndarray:
    """``[N, h, w]`` masks -> ``bool[N, height, width]`` by nearest-neighbour resize (a no-op when
    the size already matches). Raises :class:`SizeMismatchError` when the aspect ratios differ
    by more than 2 %, which means a crop rather than a rescale."""
    masks = np.asarray(masks)
    n, h, w = masks.shape
    if (h, w) == (height, width):
        return masks.astype(bool, copy=False)
    if h == 0 or w == 0 or abs((w / h) / (width / height) - 1.0) > 0.02:
        raise SizeMismatchError(f"masks are {w}x{h}, which is not a rescale of the {width}x{height} frame", source)
    out = np.empty((n, height, width), bool)
    for i in range(n):
        out[i] = cv2.resize(masks[i].astype(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST) > 0
    return out


def picking_order(apples: List[Apple], depth_bin_m: float = 0.05) -> List[Apple]:
    """Set ``order`` on the pickable apples (in place) and return them sorted: front-most depth
    layer first (layers ``depth_bin_m`` thick), then highest circle IoU, then highest score."""
    pickable = [a for a in apples if a.pickable]
    for a in apples:
        a.order = None

    def key(a: Apple):
        layer = np.floor(a.depth_m / depth_bin_m) if a.depth_m is not None else np.inf
        return (layer, -a.circle_iou, -(a.score if a.score is not None else 0.0), a.index)

    ranked = sorted(pickable, key=key)
    for rank, apple in enumerate(ranked):
        apple.order = rank
    return ranked


#: Reasons whose apples passed the 2-D checks and have a depth, so their size speaks for the depth.
_SIZED_REASONS = (None, "out_of_range", "implausible_size")


def depth_unit_warning(
    apples: Iterable[Union[Apple, Mapping[str, Any]]], config: Optional[LocalizeConfig] = None
) -> Optional[str]:
    """One warning when the apples' sizes say the depth is in the wrong unit, else ``None``.

    Looks at the apples that passed the 2-D checks and have a size (pickable, ``out_of_range``
    or ``implausible_size``; :class:`Apple` objects or their :meth:`Apple.to_dict` form, e.g. of
    several frames). When at least two of them, and more than half, lie outside ``config``'s
    ``[min_diameter_m, max_diameter_m]``, the message gives the median diameter, how many times
    a typical apple (:data:`TYPICAL_DIAMETER_M`) that is, and what to change. A size ``k`` times
    too large means the depth is ``k`` times too large, i.e. the file's unit is ``k`` times
    smaller than the one it was read with (0.25 mm units read as mm: ~4x), and the other way
    round (cm read as mm: ~0.1x).
    """
    cfg = config or LocalizeConfig()
    if cfg.min_diameter_m is None and cfg.max_diameter_m is None:
        return None
    sizes = []
    for apple in apples:
        fields = apple if isinstance(apple, Mapping) else vars(apple)
        diameter = fields.get("diameter_m")
        if fields.get("reason") in _SIZED_REASONS and diameter is not None and np.isfinite(diameter) and diameter > 0:
            sizes.append(float(diameter))
    off = [d for d in sizes if not _plausible_diameter(d, cfg)]
    if len(off) < 2 or 2 * len(off) <= len(sizes):
        return None
    median = float(np.median(sizes))
    factor = median / TYPICAL_DIAMETER_M
    ratio, far, unit = (factor, "far", "smaller") if factor >= 1 else (1 / factor, "near", "larger")
    how = f"~{ratio:.2g}x too {far}: is the depth file's unit ~{ratio:.2g}x {unit} than the one it was read with"
    hint = next((text for k, text in _UNIT_MIXUPS if abs(np.log(factor / k)) < np.log(1.5)), None)
    return (
        f"depth unit looks wrong: {len(off)} of {len(sizes)} apples with depth have an implausible size (median "
        f"diameter {100 * median:.3g} cm, ~{factor:.2g}x a typical {100 * TYPICAL_DIAMETER_M:.3g} cm apple), so the "
        f"depth reads {how}{f' ({hint})' if hint else ''}? Pass --depth-unit (m, dm, cm, mm, 100um, um) or set "
        f"\"depth_scale\" (metres per unit) in the intrinsics JSON"
    )


#: (size factor, the mix-up that gives it) for the hint of :func:`depth_unit_warning`.
_UNIT_MIXUPS = ((0.1, "cm read as mm"), (0.001, "m read as mm"), (4.0, "RealSense 0.25 mm units read as mm"),
                (10.0, "0.1 mm read as mm"), (1000.0, "mm read as m"))


def working_range_warning(
    apples: Iterable[Union[Apple, Mapping[str, Any]]], config: Optional[LocalizeConfig] = None
) -> Optional[str]:
    """One warning when most apples with a depth lie outside the working range, else ``None``.

    Counts the apples with a depth (:class:`Apple` objects or their dicts, e.g. of several frames);
    when at least two of them, and more than half, are ``out_of_range``, the message gives how many,
    the range and where their depths actually lie, so a run with a working range meant for another
    camera position (e.g. the detection paper's 1.2 m background threshold used as a range on a
    frame taken from 1.3-1.9 m) does not silently make every apple unpickable.
    """
    cfg = config or LocalizeConfig()
    if cfg.min_depth_m is None and cfg.max_depth_m is None:
        return None
    depths, outside = [], 0
    for apple in apples:
        fields = apple if isinstance(apple, Mapping) else vars(apple)
        depth = fields.get("depth_m")
        if depth is None or not np.isfinite(depth):
            continue
        depths.append(float(depth))
        outside += fields.get("reason") == "out_of_range"
    if outside < 2 or 2 * outside <= len(depths):
        return None
    lo = "0" if cfg.min_depth_m is None else f"{cfg.min_depth_m:g}"
    hi = "inf" if cfg.max_depth_m is None else f"{cfg.max_depth_m:g}"
    p10, p50, p90 = np.percentile(depths, [10, 50, 90])
    return (
        f"{outside} of {len(depths)} apples with depth lie outside the working range {lo}-{hi} m (their depths: "
        f"median {p50:.2f} m, 10-90 % {p10:.2f}-{p90:.2f} m), so they are out_of_range, not unpickable for any other "
        f"reason: widen or drop the range (--working-range) if it was not meant for this camera position"
    )


def summary_warnings(
    apples: Iterable[Union[Apple, Mapping[str, Any]]], config: Optional[LocalizeConfig] = None
) -> List[str]:
    """The warnings a run's summary should carry: :func:`depth_unit_warning` and
    :func:`working_range_warning` (those that apply, in that order)."""
    apples = list(apples)
    found = (depth_unit_warning(apples, config), working_range_warning(apples, config))
    return [w for w in found if w]


# ---------------------------------------------------------------------------- one apple
def _box_window(mask: np.ndarray, box: Optional[np.ndarray]) -> Optional[Tuple[int, int, int, int]]:
    """``(x, y, w, h)`` of the mask's pixels, searched only inside ``box`` (+2 px) when given."""
    if box is None:
        return mask_bbox(mask)
    h, w = mask.shape
    x0, y0 = max(int(np.floor(box[0])) - 2, 0), max(int(np.floor(box[1])) - 2, 0)
    x1, y1 = min(int(np.ceil(box[2])) + 2, w), min(int(np.ceil(box[3])) + 2, h)
    if x1 <= x0 or y1 <= y0:
        return None
    inner = mask_bbox(mask[y0:y1, x0:x1])
    return None if inner is None else (inner[0] + x0, inner[1] + y0, inner[2], inner[3])


def _localize_one(
    index: int, mask: np.ndarray, frame: RGBDFrame, score: Optional[float], cfg: LocalizeConfig, box=None,
    split: bool = True,
) -> Tuple[Apple, Optional[Tuple[int, int, int, int]], List[Tuple[np.ndarray, Tuple[float, float, float, float]]]]:
    """The 2-D checks and the depth of one apple -> (apple, its circle window ``x0 y0 x1 y1``,
    the parts ``(full-frame mask, box x1 y1 x2 y2)`` of a merged mask that splits)."""
    bbox = _box_window(mask, box)
    if bbox is None:
        return Apple(index, score, False, "too_small", None, None, 0.0, 0), None, []
    bx, by, bw, bh = bbox
    circle = min_enclosing_circle(mask[by : by + bh, bx : bx + bw], offset=(bx, by))
    # Work in the window of the circle (it encloses the whole mask), clipped to the image.
    x0, y0 = max(int(np.floor(circle.u - circle.radius)), 0), max(int(np.floor(circle.v - circle.radius)), 0)
    x1 = min(int(np.ceil(circle.u + circle.radius)) + 1, frame.width)
    y1 = min(int(np.ceil(circle.v + circle.radius)) + 1, frame.height)
    local_mask = mask[y0:y1, x0:x1]
    local_circle = Circle(circle.u - x0, circle.v - y0, circle.radius)
    # one distance grid serves the circle disc (IoU) and the central disc (coverage, depth)
    d2 = squared_distance_grid(y1 - y0, x1 - x0, local_circle.u, local_circle.v)
    disc = d2 <= circle.radius**2 + 1e-4 * max(circle.radius, 1.0)
    central = d2 <= max(circle.radius * cfg.disc_fraction, 1.0) ** 2
    area = int(np.count_nonzero(local_mask))
    inter = int(np.count_nonzero(local_mask & disc))
    inside = circle.u - circle.radius >= 0 and circle.v - circle.radius >= 0 and (
        circle.u + circle.radius <= frame.width - 1 and circle.v + circle.radius <= frame.height - 1
    )
    disc_area = int(np.count_nonzero(disc)) if inside else disc_pixel_count(circle)  # counts off-image pixels too
    iou = inter / max(disc_area + area - inter, 1)
    apple = Apple(index, score, False, None, (circle.u, circle.v), circle.radius, iou, area,
                  box_px=(float(bx), float(by), float(bx + bw), float(by + bh)))
    local_depth = None if frame.depth is None else frame.depth[y0:y1, x0:x1]

    reasons: List[str] = []
    if area < cfg.min_area_px or circle.radius < MIN_RADIUS_PX:
        reasons.append("too_small")
    if cfg.min_score is not None and score is not None and score < cfg.min_score:
        reasons.append("low_score")
    if _cut_by_border(bbox, frame, cfg) or _spans_frame(bbox, frame):
        reasons.append("cut_by_border")
    parts: List[np.ndarray] = []
    if split and not reasons and cfg.method == "robust" and cfg.split_merged:
        parts = _merged_parts(local_mask, local_depth, iou, cfg)
        if parts:
            reasons.append("merged")
    if iou < cfg.iou_threshold:
        reasons.append("occluded")
    if not _centre_on_mask(local_mask, local_circle, central, cfg):
        reasons.append("centre_off_apple")

    if local_depth is not None:
        _read_depth(apple, local_mask, local_depth, local_circle, central, "centre_off_apple" in reasons, cfg)
    if apple.depth_m is None:
        reasons.append("no_valid_depth")
    elif not _in_working_range(apple.depth_m, cfg):
        reasons.append("out_of_range")

    for reason in REASONS:  # report the first failing check in the documented order
        if reason in reasons:
            apple.reason = reason
            break
    apple.pickable = apple.reason is None
    out_parts = []
    for part in parts:
        full = np.zeros(mask.shape, bool)
        full[y0:y1, x0:x1] = part
        px, py, pw, ph = mask_bbox(part)
        out_parts.append((full, (float(px + x0), float(py + y0), float(px + x0 + pw), float(py + y0 + ph))))
    return apple, (x0, y0, x1, y1), out_parts


def _merged_parts(mask: np.ndarray, depth: Optional[np.ndarray], iou: float, cfg: LocalizeConfig) -> List[np.ndarray]:
    """The fruit-shaped parts of a mask that covers several fruit (shape, then depth evidence), or []."""
    parts = split_by_shape(mask) if iou < cfg.merge_iou else None
    if parts is None and depth is not None:
        parts = split_by_depth(mask, depth, min_gap_m=cfg.merge_min_gap_m)
    parts = [p for p in (parts or []) if np.count_nonzero(p) >= cfg.min_area_px]
    return parts if len(parts) >= 2 else []


def _in_working_range(z: float, cfg: LocalizeConfig) -> bool:
    return (cfg.max_depth_m is None or z <= cfg.max_depth_m) and (cfg.min_depth_m is None or z >= cfg.min_depth_m)


def centre_pixel(circle: Circle) -> Tuple[int, int]:
    """The pixel ``(u, v)`` holding the circle centre (halves round up, unlike Python's ``round``)."""
    return int(np.floor(circle.u + 0.5)), int(np.floor(circle.v + 0.5))


def _cut_by_border(bbox: Tuple[int, int, int, int], frame: RGBDFrame, cfg: LocalizeConfig) -> bool:
    if cfg.method == "paper" or cfg.border_px < 0:
        return False
    x, y, w, h = bbox
    m = cfg.border_px
    return x <= m or y <= m or x + w - 1 >= frame.width - 1 - m or y + h - 1 >= frame.height - 1 - m


def _spans_frame(bbox: Tuple[int, int, int, int], frame: RGBDFrame) -> bool:
    """The mask reaches two opposite image borders (both methods, whatever ``border_px``): the
    frame cuts it on both sides, so its enclosing circle is not the fruit's (an all-True mask)."""
    x, y, w, h = bbox
    return (x <= 0 and x + w >= frame.width) or (y <= 0 and y + h >= frame.height)


def _centre_on_mask(mask: np.ndarray, circle: Circle, central: np.ndarray, cfg: LocalizeConfig) -> bool:
    """Paper step 4: the circle centre pixel is on the apple. The robust method also wants
    ``centre_coverage`` of the central disc on the apple (a thin branch across the centre)."""
    u, v = centre_pixel(circle)
    h, w = mask.shape
    if not (0 <= u < w and 0 <= v < h) or not mask[v, u]:
        return False
    if cfg.method == "paper" or cfg.centre_coverage <= 0:
        return True
    return np.count_nonzero(mask & central) >= cfg.centre_coverage * np.count_nonzero(central)


def _read_depth(
    apple: Apple,
    mask: np.ndarray,
    depth: np.ndarray,
    circle: Circle,
    central: np.ndarray,
    centre_off: bool,
    cfg: LocalizeConfig,
) -> None:
    if cfg.method == "paper":
        # The paper reads the single pixel under the circle centre; off the apple it would be
        # the depth of whatever covers the centre, so it is not read at all.
        if centre_off:
            return
        u, v = centre_pixel(circle)
        z = float(depth[v, u])
        if z > 0:
            apple.depth_m, apple.depth_source, apple.depth_pixels = z, "centre_pixel", 1
        return
    z, used, source = robust_disc_depth(
        depth, mask, circle, cfg.disc_fraction, cfg.min_valid_px, cfg.depth_statistic, central_disc=central
    )
    if z is not None:
        apple.depth_m, apple.depth_source, apple.depth_pixels = z, source, used


def _add_3d(apples: List[Apple], windows, masks: Sequence[np.ndarray], frame: RGBDFrame, cfg: LocalizeConfig) -> None:
    """Picking points (deprojected in one vectorised call), fruit centres, diameters and approach
    directions of the apples that have a depth; then the last checks (``invalid_point``,
    ``implausible_size``) on each."""
    with_depth = [i for i, a in enumerate(apples) if a.depth_m is not None]
    if not with_depth:
        return
    intr = frame.intrinsics
    chosen = [apples[i] for i in with_depth]
    us = np.array([a.centre_px[0] for a in chosen])
    vs = np.array([a.centre_px[1] for a in chosen])
    zs = np.array([a.depth_m for a in chosen])
    estimator = size_estimator_of(cfg)
    with np.errstate(all="ignore"):  # non-finite results are caught per apple by _check_3d
        points = intr.deproject(us, vs, zs)  # [M, 3]
        rays = points / np.linalg.norm(points, axis=1, keepdims=True)
    contexts = []
    for k, i in enumerate(with_depth):
        x0, y0, x1, y1 = windows[i]
        contexts.append(SizeContext(
            mask=masks[i][y0:y1, x0:x1], depth=frame.depth[y0:y1, x0:x1], offset=(x0, y0), intrinsics=intr,
            image_size=(frame.width, frame.height), centre_px=apples[i].centre_px, radius_px=apples[i].radius_px,
            surface_depth=apples[i].depth_m, picking_point=points[k], config=cfg,
        ))
    with np.errstate(all="ignore"):  # as above
        sized = estimate_sizes(estimator, contexts)  # (all apples at once: one batch fit for the silhouettes)
    for k, i in enumerate(with_depth):
        apple = apples[i]
        apple.picking_point = _vec(points[k])
        estimate, apple.size_estimator, apple.size_note = sized[k]
        apple.size_source = SIZE_SOURCE.get(apple.size_estimator, apple.size_estimator)
        centre = np.asarray(estimate.centre, np.float64)
        apple.fruit_centre = _vec(centre)
        apple.diameter_m = float(estimate.diameter_m)
        if estimate.axes_m is not None:
            apple.axes_m = (float(estimate.axes_m[0]), float(estimate.axes_m[1]))
        approach = rays[k]
        if cfg.approach == "normal" and apple.size_estimator not in ("circle", "naive"):
            inward = centre - points[k]
            length = float(np.linalg.norm(inward))
            if length > 1e-9:
                approach = inward / length
        apple.approach = _vec(approach)
        _check_3d(apple, cfg)


def _check_3d(apple: Apple, cfg: LocalizeConfig) -> None:
    """The last guard: never a non-finite depth or 3D value in any apple (they become ``None``),
    and a pickable apple has a finite point at ``0 < z <= max_depth_m`` and a plausible diameter."""
    values = (apple.picking_point, apple.fruit_centre, apple.approach, (apple.diameter_m,), apple.axes_m or ())
    finite = all(np.isfinite(v).all() for v in values)
    if not finite or not apple.picking_point[2] > 0:
        apple.picking_point = apple.fruit_centre = apple.approach = apple.diameter_m = apple.size_source = None
        apple.axes_m = apple.size_estimator = None
        if not np.isfinite(apple.depth_m):
            apple.depth_m = None
        apple.reason = apple.reason or "invalid_point"
    elif apple.reason is None and not _in_working_range(apple.picking_point[2], cfg):
        apple.reason = "out_of_range"  # checked on depth_m before; z is the same number
    elif apple.reason is None and not _plausible_diameter(apple.diameter_m, cfg):
        apple.reason = "implausible_size"
    apple.pickable = apple.reason is None


def _plausible_diameter(diameter: float, cfg: LocalizeConfig) -> bool:
    return (cfg.min_diameter_m is None or diameter >= cfg.min_diameter_m) and (
        cfg.max_diameter_m is None or diameter <= cfg.max_diameter_m
    )


def _vec(x: np.ndarray) -> Vec3:
    return (float(x[0]), float(x[1]), float(x[2]))
