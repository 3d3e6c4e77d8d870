"""The paper's Fig. 12 picture of one frame: circles, picking order and picking points.

Blue circle = pickable, red = not; pickable apples are labelled ``#order (x, y, z) mm``, the
others with their reason. :func:`draw_overlay` returns the picture (for a viewer or a ROS image
topic), :func:`write_overlay` writes it as a PNG.
"""

from __future__ import annotations

import os
from typing import Optional, Sequence, Union

import cv2
import numpy as np

from pomona.data.frame import RGBDFrame
from pomona.errors import ImageReadError
from pomona.localize import Apple
from pomona.utils.io import atomic_write_bytes

__all__ = ["PICKABLE_BGR", "NOT_PICKABLE_BGR", "MIN_LABELLED_RADIUS_PX", "draw_overlay", "write_overlay"]

PathLike = Union[str, "os.PathLike[str]"]

PICKABLE_BGR = (255, 0, 0)  # blue, as in the paper's Fig. 12
NOT_PICKABLE_BGR = (0, 0, 255)  # red
MIN_LABELLED_RADIUS_PX = 20.0  # at 1000 px image size; smaller non-pickable apples get no text


def draw_overlay(frame: RGBDFrame, apples: Sequence[Apple], masks: Optional[np.ndarray] = None) -> np.ndarray:
    """The Fig. 12 style picture of ``frame`` as ``uint8[H, W, 3]`` RGB.

    ``masks`` (``bool[N, H, W]`` at the frame size, indexed by ``apple.index``), when given, are
    tinted underneath.
    """
    return cv2.cvtColor(_draw_bgr(frame, apples, masks), cv2.COLOR_BGR2RGB)


def write_overlay(
    frame: RGBDFrame, apples: Sequence[Apple], path: PathLike, masks: Optional[np.ndarray] = None
) -> None:
    """Draw :func:`draw_overlay`'s picture and write it as PNG (atomically)."""
    ok, encoded = cv2.imencode(".png", _draw_bgr(frame, apples, masks))
    if not ok:  # pragma: no cover - cv2 encodes any uint8 BGR image
        raise ImageReadError("cannot encode the overlay as PNG", path)
    atomic_write_bytes(path, encoded.tobytes())


def _draw_bgr(frame: RGBDFrame, apples: Sequence[Apple], masks: Optional[np.ndarray]) -> np.ndarray:
    image = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR)
    if masks is not None and len(masks):
        tint = np.zeros_like(image)
        for apple in apples:
            colour = PICKABLE_BGR if apple.pickable else NOT_PICKABLE_BGR
            tint[masks[apple.index]] = colour
        covered = tint.any(axis=2)
        image[covered] = (0.65 * image[covered] + 0.35 * tint[covered]).astype(np.uint8)
    scale = max(frame.width, frame.height) / 1000.0
    thickness = max(1, int(round(2 * scale)))
    font_scale = max(0.35, 0.3 * scale)
    for apple in apples:
        if apple.centre_px is None:
            continue
        colour = PICKABLE_BGR if apple.pickable else NOT_PICKABLE_BGR
        centre = (int(round(apple.centre_px[0])), int(round(apple.centre_px[1])))
        cv2.circle(image, centre, int(round(apple.radius_px)), colour, thickness, cv2.LINE_AA)
        cv2.circle(image, centre, thickness + 1, colour, -1, cv2.LINE_AA)
        # Like the paper's Fig. 12, only pickable apples carry coordinates; reasons are written on
        # apples large enough to hold a label, so dense scenes stay readable.
        if apple.pickable or apple.radius_px >= MIN_LABELLED_RADIUS_PX * scale:
            _label(image, _label_text(apple), centre, int(round(apple.radius_px)), colour, font_scale, thickness)
    return image


def _label_text(apple: Apple) -> str:
    if apple.pickable and apple.picking_point is not None:
        x, y, z = (1000.0 * c for c in apple.picking_point)
        return f"#{apple.order} ({x:.0f}, {y:.0f}, {z:.0f}) mm"
    return apple.reason or ""


def _label(image, text, centre, radius, colour, font_scale, thickness) -> None:
    if not text:
        return
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, font_scale, 1)
    x = int(np.clip(centre[0] - w // 2, 0, max(image.shape[1] - w, 0)))
    y = centre[1] - radius - 4
    if y - h < 0:
        y = centre[1] + radius + h + 4
    y = int(np.clip(y, h, image.shape[0] - base))
    cv2.rectangle(image, (x - 1, y - h - 2), (x + w + 1, y + base), (255, 255, 255), -1)
    cv2.putText(image, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, font_scale, colour, 1, cv2.LINE_AA)
