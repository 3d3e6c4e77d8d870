"""RGBDFrame: one registered colour + depth image with the intrinsics of the colour camera.

The readers (``read_color``, ``read_depth``, ``load_frame``, ``read_frame_folder``) live in
:mod:`pomona.data.io`, which imports this module (and not the other way round).
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

from pomona.camera import Intrinsics
from pomona.errors import DepthError, ImageReadError, SizeMismatchError

__all__ = ["RGBDFrame"]


@dataclasses.dataclass
class RGBDFrame:
    """A colour image with depth registered to it.

    Attributes:
        rgb: ``uint8[H, W, 3]`` in RGB order.
        depth: ``float32[H, W]`` in metres along the optical axis; ``0`` means "no depth".
            Never NaN or negative (readers convert such values to 0). ``None`` for colour-only frames.
        intrinsics: of the colour camera (the one the depth is registered to), or ``None``.
        frame_id: a name for the frame (file stem, message index, ...).
        timestamp: seconds (float), when known.
    """

    rgb: np.ndarray
    depth: Optional[np.ndarray] = None
    intrinsics: Optional[Intrinsics] = None
    frame_id: Optional[str] = None
    timestamp: Optional[float] = None

    def __post_init__(self) -> None:
        src = self.frame_id
        rgb = self.rgb
        if not isinstance(rgb, np.ndarray) or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            desc = f"{rgb.dtype}{list(rgb.shape)}" if isinstance(rgb, np.ndarray) else type(rgb).__name__
            raise ImageReadError(f"colour must be uint8[H, W, 3] in RGB order, got {desc}", src)
        if rgb.shape[0] == 0 or rgb.shape[1] == 0:
            raise ImageReadError(f"colour image is empty ({rgb.shape[1]}x{rgb.shape[0]} pixels)", src)
        if self.depth is not None:
            depth = self.depth
            if not isinstance(depth, np.ndarray) or depth.ndim != 2:
                raise DepthError(f"depth must be a 2-D array, got shape {getattr(depth, 'shape', None)}", src)
            if depth.dtype != np.float32:
                raise DepthError(f"depth must be float32 metres, got {depth.dtype}", src)
            if depth.shape != rgb.shape[:2]:
                raise SizeMismatchError(
                    f"depth is {depth.shape[1]}x{depth.shape[0]} but colour is {rgb.shape[1]}x{rgb.shape[0]}", src
                )
            if not np.isfinite(depth).all() or (depth < 0).any():
                raise DepthError("depth holds NaN, infinite or negative values (0 must mean 'no depth')", src)
        if self.intrinsics is not None and self.intrinsics.size != (rgb.shape[1], rgb.shape[0]):
            w, h = self.intrinsics.size
            raise SizeMismatchError(
                f"intrinsics are for {w}x{h} but the colour image is {rgb.shape[1]}x{rgb.shape[0]}", src
            )

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])

    @property
    def valid_depth(self) -> np.ndarray:
        """``bool[H, W]``: pixels with a depth reading."""
        if self.depth is None:
            return np.zeros(self.rgb.shape[:2], bool)
        return self.depth > 0
