"""The picture of one frame's picking result: what was decided for each apple, readable by a person.

At the image's native resolution (the drawing is on the frame itself, pixel for pixel), with a
side panel to the right (``panel=True``, the default) holding the legend and one table row per
apple, so no text sits on the fruit:

- **States**: pickable and each reason of :data:`pomona.localize.REASONS` have their own style
  (:data:`STYLES`): a colour of the Okabe-Ito palette (told apart with the common colour-vision
  deficiencies) *and* a line pattern (solid, dashed, dotted) and centre marker, so no state depends
  on colour alone. Masks, when given, are tinted in their state's colour.
- **Outlines**: an apple with a size is outlined by the fruit its size estimator found (the
  sphere of ``fruit_centre`` and ``diameter_m`` projected through the intrinsics); that is the
  minimum enclosing circle exactly where the circle model is the estimator (``size_estimator ==
  "circle"``) and the perspective silhouette's circle otherwise. An apple without a size is
  outlined by its mask (or its box without masks): the enclosing circle is never drawn for it.
- **Labels**: each apple carries its ``index`` in a small tag, placed around it where it overlaps no
  other tag (:func:`place_labels`; a leader line joins a tag pushed away from its apple); the
  panel's table gives, per index, the decision (``#order`` or the reason), the picking point and
  the diameter with its estimator. Pickable tags are filled.
- **Ground truth** (``truth`` masks, optional): drawn beside the predictions as thin white/black
  dashed outlines, with their own legend entry.

:func:`draw_overlay` returns the picture as RGB (for a viewer or a ROS image topic), and takes
:class:`~pomona.localize.Apple` objects or their ``to_dict()`` records (a ``pomona.picking/1``
record's ``apples``); :func:`write_overlay` writes it as a PNG.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import cv2
import numpy as np

from pomona.data.frame import RGBDFrame
from pomona.errors import ImageReadError
from pomona.localize import REASONS, Apple
from pomona.utils.io import atomic_write_bytes

__all__ = ["Style", "STYLES", "OKABE_ITO", "PICKABLE_BGR", "NOT_PICKABLE_BGR", "MIN_LABELLED_RADIUS_PX",
           "MIN_PANEL_HEIGHT", "draw_overlay", "write_overlay", "place_labels", "legend_states", "state_of"]

PathLike = Union[str, "os.PathLike[str]"]
AppleLike = Union[Apple, Mapping[str, Any]]

#: Okabe & Ito's colour-blind-safe palette, RGB.
OKABE_ITO = {
    "orange": (230, 159, 0), "sky_blue": (86, 180, 233), "bluish_green": (0, 158, 115), "yellow": (240, 228, 66),
    "blue": (0, 114, 178), "vermillion": (213, 94, 0), "reddish_purple": (204, 121, 167), "grey": (153, 153, 153),
}


@dataclasses.dataclass(frozen=True)
class Style:
    """How one state is drawn: ``rgb`` colour, ``dash`` ``(on, off)`` pixels at 1000 px image size
    (``None`` = solid), centre ``marker`` (``"dot"``, ``"x"``, ``"plus"``, ``"square"``,
    ``"diamond"``, ``"triangle"``) and the legend's ``label``."""

    rgb: Tuple[int, int, int]
    dash: Optional[Tuple[int, int]]
    marker: str
    label: str

    @property
    def bgr(self) -> Tuple[int, int, int]:
        return (self.rgb[2], self.rgb[1], self.rgb[0])


_C = OKABE_ITO
#: ``None`` (pickable) and every reason -> its style; each (colour, dash, marker) is unique.
STYLES: Dict[Optional[str], Style] = {
    None: Style(_C["blue"], None, "dot", "pickable (#order)"),
    "too_small": Style(_C["grey"], (2, 4), "x", "too small"),
    "low_score": Style(_C["yellow"], (10, 6), "plus", "low score"),
    "cut_by_border": Style(_C["reddish_purple"], (10, 6), "square", "cut by the image border"),
    "merged": Style(_C["orange"], None, "diamond", "merged (parts follow)"),
    "occluded": Style(_C["vermillion"], (10, 6), "x", "occluded"),
    "centre_off_apple": Style(_C["vermillion"], (2, 4), "triangle", "centre off the apple"),
    "no_valid_depth": Style(_C["sky_blue"], (2, 4), "square", "no valid depth"),
    "out_of_range": Style(_C["bluish_green"], (10, 6), "triangle", "out of the working range"),
    "invalid_point": Style(_C["grey"], (10, 6), "diamond", "invalid point"),
    "implausible_size": Style(_C["yellow"], (2, 4), "triangle", "implausible size (depth unit?)"),
}
TRUTH_STYLE = Style((255, 255, 255), (6, 4), "x", "ground truth (mask outline)")
assert set(STYLES) == {None, *REASONS}, "every reason needs a style"

# the first version's names (blue = pickable, red = not), kept for callers that import them
PICKABLE_BGR = STYLES[None].bgr
NOT_PICKABLE_BGR = (0, 0, 255)
MIN_LABELLED_RADIUS_PX = 20.0
#: Images less high than this get no side panel (it could not hold a legend).
MIN_PANEL_HEIGHT = 240


# ---------------------------------------------------------------------------- public API
def draw_overlay(
    frame: RGBDFrame,
    apples: Sequence[AppleLike],
    masks: Optional[np.ndarray] = None,
    truth: Optional[np.ndarray] = None,
    panel: bool = True,
) -> np.ndarray:
    """The picture of ``frame`` as ``uint8[H, W (+ panel), 3]`` RGB (see the module docstring).

    Args:
        apples: :class:`Apple` objects or their dicts, e.g. a ``pomona.picking/1`` record's ``apples``.
        masks: ``bool[N, H, W]`` at the frame size, indexed by ``index`` (parts of merged masks,
            whose index lies beyond, use their own ``part_mask``), tinted under the outlines.
        truth: ``bool[G, H, W]`` ground-truth masks drawn beside the predictions, or ``None``.
        panel: append the side panel (legend and table; images under :data:`MIN_PANEL_HEIGHT`
            pixels get none); without it a compact legend sits in a corner of the image (where it
            fits) and the tags alone name the apples.
    """
    return cv2.cvtColor(_draw_bgr(frame, apples, masks, truth, panel), cv2.COLOR_BGR2RGB)


def write_overlay(
    frame: RGBDFrame,
    apples: Sequence[AppleLike],
    path: PathLike,
    masks: Optional[np.ndarray] = None,
    truth: Optional[np.ndarray] = None,
    panel: bool = True,
) -> None:
    """Draw :func:`draw_overlay`'s picture and write it as PNG (atomically)."""
    ok, encoded = cv2.imencode(".png", _draw_bgr(frame, apples, masks, truth, panel))
    if not ok:  # pragma: no cover - cv2 encodes any uint8 BGR image
        raise ImageReadError("cannot encode the overlay as PNG", path)
    atomic_write_bytes(path, encoded.tobytes())


def state_of(apple: AppleLike) -> Optional[str]:
    """The apple's state: ``None`` (pickable) or its reason."""
    return _get(apple, "reason")


def legend_states(apples: Sequence[AppleLike]) -> List[Optional[str]]:
    """The states the legend shows: pickable always, then each reason present, in :data:`REASONS` order."""
    present = {state_of(a) for a in apples}
    return [None] + [r for r in REASONS if r in present]


def place_labels(
    anchors: Sequence[Tuple[float, float, float]],
    sizes: Sequence[Tuple[int, int]],
    image_size: Tuple[int, int],
    gap: float = 4.0,
) -> List[Tuple[int, int, int, int]]:
    """Rectangles ``(x0, y0, x1, y1)`` for tags of ``sizes`` ``(w, h)`` next to circles ``anchors``
    ``(u, v, r)``, in the given order, overlapping neither each other nor (where there is room) the
    other circles' centres, inside the ``(width, height)`` image.

    Candidates go around each circle (above, below, right, left, the diagonals) at growing
    distances; the first that is free wins; if none is, the candidate overlapping the placed tags
    least. Greedy: earlier anchors get the closer places (pass the important apples first).
    """
    width, height = image_size
    placed: List[Tuple[int, int, int, int]] = []
    centres = [(u, v) for u, v, _ in anchors]
    directions = [(0, -1), (0, 1), (1, 0), (-1, 0), (1, -1), (-1, -1), (1, 1), (-1, 1)]
    for k, ((u, v, r), (w, h)) in enumerate(zip(anchors, sizes)):
        best, best_cost, found = None, np.inf, False
        for ring in range(6):
            reach = r + gap + ring * (h + gap)
            for dx, dy in directions:
                norm = np.hypot(dx, dy)
                cx, cy = u + dx / norm * (reach + w / 2), v + dy / norm * (reach + h / 2)
                x0 = int(round(np.clip(cx - w / 2, 0, max(width - w, 0))))
                y0 = int(round(np.clip(cy - h / 2, 0, max(height - h, 0))))
                rect = (x0, y0, x0 + w, y0 + h)
                cost = sum(_overlap(rect, other) for other in placed)
                cost += sum(w * h for j, (cu, cv) in enumerate(centres) if j != k and _inside(cu, cv, rect))
                if cost < best_cost:
                    best, best_cost = rect, cost
                if cost == 0:
                    found = True
                    break
            if found:
                break
        placed.append(best)
    return placed


# ---------------------------------------------------------------------------- drawing
def _get(apple: AppleLike, name: str) -> Any:
    return apple.get(name) if isinstance(apple, Mapping) else getattr(apple, name, None)


def _draw_bgr(frame, apples, masks, truth, panel) -> np.ndarray:
    image = cv2.cvtColor(np.ascontiguousarray(frame.rgb), cv2.COLOR_RGB2BGR)
    h, w = image.shape[:2]
    scale = max(w, h) / 1000.0
    thickness = max(1, int(round(2 * scale)))
    apples = list(apples)
    if masks is not None and len(masks):
        _tint(image, apples, masks)
    if truth is not None and len(truth):
        for mask in truth:
            _draw_contours(image, mask, TRUTH_STYLE, max(1, thickness // 2), scale, halo=(0, 0, 0))
    ranked = sorted(apples, key=_rank)
    for apple in ranked:
        _draw_apple(image, frame, apple, masks, thickness, scale)
    font_scale = max(0.4, 0.45 * scale)
    _draw_tags(image, ranked, font_scale, thickness)
    if not panel or h < MIN_PANEL_HEIGHT:
        _corner_legend(image, legend_states(apples), truth is not None and len(truth) > 0, font_scale, scale)
        return image
    return np.concatenate([image, _panel(apples, truth is not None and len(truth) > 0, h, font_scale, scale)], axis=1)


def _rank(apple: AppleLike):
    """Pickable apples first (in picking order), then the rest by index."""
    order = _get(apple, "order")
    return (0, order, 0) if _get(apple, "pickable") and order is not None else (1, 0, _get(apple, "index") or 0)


def _mask_of(apple: AppleLike, masks: Optional[np.ndarray], shape: Tuple[int, int]) -> Optional[np.ndarray]:
    index = _get(apple, "index")
    if masks is not None and index is not None and 0 <= index < len(masks):
        return masks[index]
    if isinstance(apple, Apple):
        return apple.full_part_mask(*shape)
    return None


def _tint(image: np.ndarray, apples, masks: np.ndarray) -> None:
    tint = np.zeros_like(image)
    covered = np.zeros(image.shape[:2], bool)
    for apple in apples:
        mask = _mask_of(apple, masks, image.shape[:2])
        if mask is None or (_get(apple, "reason") == "merged"):
            continue  # a merged mask's parts are tinted instead
        tint[mask] = STYLES.get(state_of(apple), STYLES["invalid_point"]).bgr
        covered |= mask
    image[covered] = (0.65 * image[covered] + 0.35 * tint[covered]).astype(np.uint8)


def _draw_apple(image, frame, apple, masks, thickness, scale) -> None:
    style = STYLES.get(state_of(apple), STYLES["invalid_point"])
    line = thickness + (1 if _get(apple, "pickable") else 0)
    outline = _fruit_outline(frame, apple)
    if outline is not None:
        _draw_polyline(image, outline, style, line, scale, closed=True)
    else:  # no size: the mask's own outline (or its box), never an enclosing circle
        mask = _mask_of(apple, masks, image.shape[:2])
        if mask is not None and mask.any():
            _draw_contours(image, mask, style, line, scale)
        elif _get(apple, "box_px") is not None:
            x0, y0, x1, y1 = (float(v) for v in _get(apple, "box_px"))
            box = np.array([[x0, y0], [x1 - 1, y0], [x1 - 1, y1 - 1], [x0, y1 - 1]])
            _draw_polyline(image, box, style, line, scale, closed=True)
    centre = _marker_position(frame, apple)
    if centre is not None:
        _marker(image, centre, style, max(3, int(round(5 * scale))), thickness)


def _fruit_outline(frame: RGBDFrame, apple: AppleLike, points: int = 72) -> Optional[np.ndarray]:
    """The projected outline of the sphere the size estimator found, ``float[points, 2]``, or None."""
    centre, diameter = _get(apple, "fruit_centre"), _get(apple, "diameter_m")
    if centre is None or diameter is None or frame.intrinsics is None:
        return None
    c = np.asarray(centre, np.float64)
    distance = float(np.linalg.norm(c))
    radius = 0.5 * float(diameter)
    if not (np.isfinite(distance) and np.isfinite(radius)) or distance <= radius or radius <= 0:
        return None
    axis = c / distance
    helper = np.array([0.0, 1.0, 0.0]) if abs(axis[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(helper, axis)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    theta = np.arcsin(radius / distance)
    phi = np.linspace(0.0, 2.0 * np.pi, points, endpoint=False)
    rays = np.cos(theta) * axis + np.sin(theta) * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
    with np.errstate(all="ignore"):
        uv = frame.intrinsics.project(rays)
    return uv if np.isfinite(uv).all() else None


def _marker_position(frame: RGBDFrame, apple: AppleLike) -> Optional[Tuple[float, float]]:
    """The picking point in the image where there is one, else the circle's centre."""
    point = _get(apple, "picking_point")
    if point is not None and frame.intrinsics is not None:
        with np.errstate(all="ignore"):
            uv = frame.intrinsics.project(np.asarray(point, np.float64))
        if np.isfinite(uv).all():
            return float(uv[0]), float(uv[1])
    centre = _get(apple, "centre_px")
    return None if centre is None else (float(centre[0]), float(centre[1]))


def _draw_polyline(image, points, style: Style, thickness: int, scale: float, closed: bool,
                   halo: Optional[Tuple[int, int, int]] = (0, 0, 0)) -> None:
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    if len(pts) < 2:
        return
    if closed:
        pts = np.concatenate([pts, pts[:1]])
    segments = _dash(pts, style.dash, scale)
    kind = cv2.LINE_AA if thickness >= 2 else cv2.LINE_8  # thin anti-aliased lines wash the colour out
    for seg in segments:  # a dark halo keeps light colours visible on bright fruit and sky
        arr = np.round(seg).astype(np.int32).reshape(-1, 1, 2)
        if halo is not None:
            cv2.polylines(image, [arr], False, halo, thickness + 2, kind)
    for seg in segments:
        arr = np.round(seg).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(image, [arr], False, style.bgr, thickness, kind)


def _dash(points: np.ndarray, dash: Optional[Tuple[int, int]], scale: float) -> List[np.ndarray]:
    """Split a polyline into its dashes (``(on, off)`` lengths scaled with the image)."""
    if dash is None:
        return [points]
    on, off = (max(3.0, d * scale) for d in dash)  # at least 3 px, so dots stay visible on small images
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    length = np.concatenate([[0.0], np.cumsum(steps)])
    if length[-1] <= 0:
        return [points]
    samples = np.arange(0.0, length[-1], 0.5)
    xy = np.stack([np.interp(samples, length, points[:, 0]), np.interp(samples, length, points[:, 1])], axis=1)
    phase = np.mod(samples, on + off) < on
    out, start = [], None
    for i, inside in enumerate(phase):
        if inside and start is None:
            start = i
        if (not inside or i == len(phase) - 1) and start is not None:
            end = i if not inside else i + 1
            if end - start >= 2:
                out.append(xy[start:end])
            start = None
    return out


def _draw_contours(image, mask, style, thickness, scale, halo=(0, 0, 0)) -> None:
    contours, _ = cv2.findContours(np.ascontiguousarray(mask).astype(np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_SIMPLE)
    for contour in contours:
        _draw_polyline(image, contour[:, 0].astype(np.float64), style, thickness, scale, closed=True, halo=halo)


def _marker(image, centre, style: Style, size: int, thickness: int) -> None:
    u, v = int(round(centre[0])), int(round(centre[1]))
    colour, halo = style.bgr, (0, 0, 0)
    if style.marker == "dot":
        cv2.circle(image, (u, v), size, halo, -1, cv2.LINE_AA)
        cv2.circle(image, (u, v), max(1, size - 1), colour, -1, cv2.LINE_AA)
        return
    shapes = {
        "x": [((-1, -1), (1, 1)), ((-1, 1), (1, -1))],
        "plus": [((-1, 0), (1, 0)), ((0, -1), (0, 1))],
    }
    if style.marker in shapes:
        for width, col in ((thickness + 2, halo), (thickness, colour)):
            for (a, b), (c, d) in shapes[style.marker]:
                cv2.line(image, (u + a * size, v + b * size), (u + c * size, v + d * size), col, width, cv2.LINE_AA)
        return
    polygons = {
        "square": [(-1, -1), (1, -1), (1, 1), (-1, 1)],
        "diamond": [(0, -1), (1, 0), (0, 1), (-1, 0)],
        "triangle": [(0, -1), (1, 1), (-1, 1)],
    }
    poly = np.array([(u + a * size, v + b * size) for a, b in polygons[style.marker]], np.int32).reshape(-1, 1, 2)
    cv2.polylines(image, [poly], True, halo, thickness + 2, cv2.LINE_AA)
    cv2.polylines(image, [poly], True, colour, thickness, cv2.LINE_AA)


def _draw_tags(image, apples, font_scale, thickness) -> None:
    h, w = image.shape[:2]
    texts, sizes, anchors = [], [], []
    for apple in apples:
        centre, radius = _get(apple, "centre_px"), _get(apple, "radius_px")
        if centre is None:
            continue
        text = str(_get(apple, "index"))
        (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, font_scale, 1)
        texts.append((apple, text, th, base))
        sizes.append((tw + 6, th + base + 4))
        anchors.append((float(centre[0]), float(centre[1]), float(radius or 0.0)))
    rects = place_labels(anchors, sizes, (w, h))
    for (apple, text, th, base), rect, (u, v, r) in zip(texts, rects, anchors):
        style = STYLES.get(state_of(apple), STYLES["invalid_point"])
        x0, y0, x1, y1 = rect
        cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
        away = np.hypot(cx - u, cy - v)
        if away > r + (y1 - y0) * 1.5 + 6:  # pushed away: a leader line from the fruit's edge
            edge = (u + (cx - u) * r / away, v + (cy - v) * r / away)
            cv2.line(image, (int(edge[0]), int(edge[1])), (int(cx), int(cy)), style.bgr, 1, cv2.LINE_AA)
        filled = bool(_get(apple, "pickable"))
        cv2.rectangle(image, (x0, y0), (x1 - 1, y1 - 1), style.bgr if filled else (255, 255, 255), -1)
        cv2.rectangle(image, (x0, y0), (x1 - 1, y1 - 1), style.bgr, max(1, thickness // 2))
        colour = (255, 255, 255) if filled else (0, 0, 0)
        cv2.putText(image, text, (x0 + 3, y1 - base - 2), cv2.FONT_HERSHEY_SIMPLEX, font_scale, colour, 1, cv2.LINE_AA)


def _overlap(a, b) -> float:
    w = min(a[2], b[2]) - max(a[0], b[0])
    h = min(a[3], b[3]) - max(a[1], b[1])
    return float(w * h) if w > 0 and h > 0 else 0.0


def _inside(u, v, rect) -> bool:
    return rect[0] <= u < rect[2] and rect[1] <= v < rect[3]


# ---------------------------------------------------------------------------- legend and table
def _row_text(apple: AppleLike) -> str:
    index = _get(apple, "index")
    if _get(apple, "pickable"):
        state = f"pick #{_get(apple, 'order')}"
    else:
        state = str(_get(apple, "reason"))
    split = _get(apple, "split_from")
    if split is not None:
        state += f" (part of {split})"
    parts = [f"{index:>3}", state]
    point = _get(apple, "picking_point")
    if point is not None:
        parts.append("({:.0f}, {:.0f}, {:.0f}) mm".format(*(1000.0 * np.asarray(point, np.float64))))
    diameter = _get(apple, "diameter_m")
    if diameter is not None:
        estimator = _get(apple, "size_estimator") or _get(apple, "size_source") or "?"
        parts.append(f"d {1000.0 * float(diameter):.0f} mm {estimator}")
    score = _get(apple, "score")
    if score is not None:
        parts.append(f"s {float(score):.2f}")
    return "  ".join(parts)


def _panel(apples, with_truth: bool, height: int, font_scale: float, scale: float) -> np.ndarray:
    rows = [_row_text(a) for a in sorted(apples, key=_rank)]
    legend = legend_states(apples)
    line_h = cv2.getTextSize("Ag", cv2.FONT_HERSHEY_SIMPLEX, font_scale, 1)[0][1] + int(round(10 * max(scale, 0.6)))
    sample = int(round(40 * max(scale, 0.6)))
    entries = [(STYLES[s], STYLES[s].label) for s in legend]
    if with_truth:
        entries.append((TRUTH_STYLE, TRUTH_STYLE.label))
    notes = ["outline: the fruit its size estimator found", "(apples without a size: their mask)"]
    header = "index  decision  picking point  diameter  score"
    top = line_h * (2 + len(entries) + len(notes)) + line_h // 2  # title, legend, notes, gap, then the table
    per_column = max(1, (height - top - line_h) // line_h)
    columns = [rows[i : i + per_column] for i in range(0, len(rows), per_column)] or [[]]
    shown = columns[:3]  # at most three columns; the rest is in the record
    text_w = lambda t: cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, font_scale, 1)[0][0]  # noqa: E731
    column_w = [max([text_w(t) for t in col] + [text_w(header)]) + 24 for col in shown]
    legend_w = max([text_w(label) for _, label in entries] + [0]) + sample + 30
    width = int(max(sum(column_w) + 10, legend_w, 200 * max(scale, 0.6)))
    panel = np.full((height, width, 3), 255, np.uint8)
    y = line_h
    pickable = sum(1 for a in apples if _get(a, "pickable"))
    _text(panel, f"{len(apples)} apples, {pickable} pickable", 10, y, font_scale, bold=True)
    y += line_h
    for style, label in entries:
        mid = y - line_h // 3
        line_style = style if style is not TRUTH_STYLE else dataclasses.replace(style, rgb=(0, 0, 0))
        _draw_polyline(panel, np.array([[10.0, mid], [10.0 + sample, mid]]), line_style, 2, scale, closed=False,
                       halo=None if style is TRUTH_STYLE else (0, 0, 0))
        _marker(panel, (10 + sample / 2, mid), line_style, max(3, int(round(4 * max(scale, 0.6)))), 1)
        _text(panel, label, 20 + sample, y, font_scale)
        y += line_h
    for note in notes:
        _text(panel, note, 10, y, 0.85 * font_scale)
        y += line_h
    y = top
    x = 10
    for col, w in zip(shown, column_w):
        _text(panel, header, x, y, font_scale, bold=True)
        for k, row in enumerate(col):
            _text(panel, row, x, y + line_h * (k + 1), font_scale)
        x += w
    left = len(rows) - sum(len(c) for c in shown)
    if left > 0:
        _text(panel, f"... {left} more in the JSON record", 10, height - line_h // 3, font_scale)
    return panel


def _corner_legend(image, legend, with_truth: bool, font_scale: float, scale: float) -> None:
    entries = [STYLES[s] for s in legend] + ([TRUTH_STYLE] if with_truth else [])
    line_h = cv2.getTextSize("Ag", cv2.FONT_HERSHEY_SIMPLEX, font_scale, 1)[0][1] + 8
    sample = int(round(30 * max(scale, 0.6)))
    width = max(cv2.getTextSize(s.label, cv2.FONT_HERSHEY_SIMPLEX, font_scale, 1)[0][0] for s in entries) + sample + 24
    height = line_h * len(entries) + 8
    if width > image.shape[1] // 2 or height > image.shape[0] // 2:
        return  # no room: the picture is too small for a legend
    box = image[:height, :width]
    box[:] = (0.3 * box + 0.7 * 255).astype(np.uint8)
    for k, style in enumerate(entries):
        y = 4 + line_h * (k + 1)
        mid = y - line_h // 3
        line_style = style if style is not TRUTH_STYLE else dataclasses.replace(style, rgb=(0, 0, 0))
        _draw_polyline(image, np.array([[6.0, mid], [6.0 + sample, mid]]), line_style, 2, scale, closed=False,
                       halo=None if style is TRUTH_STYLE else (0, 0, 0))
        _text(image, style.label, 12 + sample, y, font_scale)


def _text(image, text, x, y, font_scale, bold: bool = False) -> None:
    cv2.putText(image, text, (int(x), int(y)), cv2.FONT_HERSHEY_SIMPLEX, font_scale, (20, 20, 20), 2 if bold else 1,
                cv2.LINE_AA)
