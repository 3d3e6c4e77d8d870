"""Depth-based background removal ("Foreground-RGB" of the detection paper).

The detection paper blacks out every pixel farther than 1.2 m, and every pixel without depth,
so that the detector sees only the near canopy row. Pixels without depth (0) are treated apart
from pixels beyond the threshold: ``keep_missing=True`` keeps the former.
"""

from __future__ import annotations

from typing import Any, Tuple

import numpy as np

from pomona.errors import ConfigError, DepthError, SizeMismatchError

__all__ = ["DEFAULT_MAX_DEPTH", "foreground_mask", "remove_background"]

#: The detection paper's threshold in metres.
DEFAULT_MAX_DEPTH = 1.2


def _check_max_depth(max_depth: float) -> float:
    try:
        max_depth = float(max_depth)
    except (TypeError, ValueError):
        raise ConfigError(f"max_depth must be a number of metres, got {max_depth!r}", "max_depth") from None
    if not np.isfinite(max_depth) or max_depth <= 0:
        raise ConfigError(f"max_depth must be a positive number of metres, got {max_depth}", "max_depth")
    return max_depth


def foreground_mask(depth: np.ndarray, max_depth: float = DEFAULT_MAX_DEPTH, *, keep_missing: bool = False) -> np.ndarray:
    """Pixels to keep: ``0 < depth <= max_depth`` (plus ``depth == 0`` with ``keep_missing``).

    Args:
        depth: ``float32[H, W]`` metres, 0 = no depth.

    Returns:
        ``bool[H, W]``.
    """
    max_depth = _check_max_depth(max_depth)
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise DepthError(f"depth must be 2-D, got shape {depth.shape}")
    near = depth <= max_depth  # includes 0: "no depth" is decided below
    return near if keep_missing else near & (depth > 0)


def remove_background(
    frame: Any, max_depth: float = DEFAULT_MAX_DEPTH, *, keep_missing: bool = False
) -> Tuple[np.ndarray, np.ndarray]:
    """The Foreground-RGB image of a frame and its mask.

    Args:
        frame: an :class:`~pomona.data.frame.RGBDFrame` (``rgb``, ``depth``) or a
            :class:`~pomona.data.sample.Sample` (``image``, ``depth``).
        max_depth: metres; pixels farther away become black.
        keep_missing: keep pixels without depth (default: they become black, as in the paper).

    Returns:
        ``(foreground_rgb uint8[H, W, 3], foreground_mask bool[H, W])``; removed pixels are 0 in
        ``foreground_rgb`` and ``False`` in ``foreground_mask``.

    Raises:
        DepthError: the frame has no depth.
        SizeMismatchError: colour and depth differ in size.
    """
    rgb = getattr(frame, "rgb", None)
    if rgb is None:
        rgb = getattr(frame, "image", None)
    source = getattr(frame, "frame_id", None) or getattr(frame, "file_name", None) or None
    depth = getattr(frame, "depth", None)
    if rgb is None:
        raise DepthError("remove_background() needs a frame with a colour image", source)
    if depth is None:
        raise DepthError("the frame has no depth; background removal needs registered depth", source)
    if depth.shape != rgb.shape[:2]:
        raise SizeMismatchError(
            f"depth is {depth.shape[1]}x{depth.shape[0]} but colour is {rgb.shape[1]}x{rgb.shape[0]}", source
        )
    mask = foreground_mask(depth, max_depth, keep_missing=keep_missing)
    foreground_rgb = np.where(mask[:, :, None], rgb, np.uint8(0)).astype(np.uint8, copy=False)
    return foreground_rgb, mask
