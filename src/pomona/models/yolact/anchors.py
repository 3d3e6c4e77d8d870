"""YOLACT's anchors: one size per level, three aspect ratios, centred on the cells.

YOLACT's scales 24, 48, 96, 192, 384 on P3-P7 are 3 x the level stride; aspect ratios 1, 1/2, 2
(torchvision's ``AnchorGenerator`` shapes: for ratio r, h / w = r at the area of the size squared).
torchvision places anchors at the top-left corner of each cell (``j * stride``); YOLACT (and
mmdetection's version) at its centre, ``(j + 0.5) * stride``, which is what is used here.
"""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import torch
from torch import Tensor
from torchvision.models.detection.anchor_utils import AnchorGenerator

from pomona.errors import ModelError

__all__ = ["YOLACTAnchors", "DEFAULT_ASPECT_RATIOS"]

DEFAULT_ASPECT_RATIOS: Tuple[float, ...] = (1.0, 0.5, 2.0)
_CACHE_SIZE = 16


class YOLACTAnchors:
    """Anchors ``float[A, 4]`` (xyxy, input pixels) for a padded input size, cached per size and device.

    Args:
        strides: level strides (8, 16, 32, 64, 128 for P3-P7).
        sizes: one anchor size per level (None: 3 x stride, YOLACT's scales).
        aspect_ratios: h / w ratios, the same on every level.

    Order: level, row, column, aspect ratio, matching :class:`~.network.YOLACTHead`'s outputs.
    """

    def __init__(self, strides: Sequence[int], sizes: Optional[Sequence[float]] = None,
                 aspect_ratios: Sequence[float] = DEFAULT_ASPECT_RATIOS):
        self.strides = [int(s) for s in strides]
        self.sizes = [float(s) for s in (sizes if sizes is not None else [3 * s for s in self.strides])]
        if len(self.sizes) != len(self.strides):
            raise ModelError(f"{len(self.sizes)} anchor sizes for {len(self.strides)} levels")
        if not aspect_ratios or any(r <= 0 for r in aspect_ratios) or any(s <= 0 for s in self.sizes):
            raise ModelError(f"anchor sizes and aspect ratios must be positive, got {self.sizes}, {list(aspect_ratios)}")
        self.aspect_ratios = tuple(float(r) for r in aspect_ratios)
        self._generator = AnchorGenerator(sizes=tuple((s,) for s in self.sizes),
                                          aspect_ratios=(self.aspect_ratios,) * len(self.sizes))
        self._cache: Dict[Tuple, Tensor] = {}

    @property
    def num_anchors(self) -> int:
        """Anchors per location."""
        return len(self.aspect_ratios)

    def __call__(self, grid_sizes: Sequence[Tuple[int, int]], device=None) -> Tensor:
        """``grid_sizes``: (h, w) per level -> ``float32[A, 4]``."""
        key = (tuple(tuple(int(v) for v in g) for g in grid_sizes), str(device))
        if key not in self._cache:
            if len(grid_sizes) != len(self.strides):
                raise ModelError(f"{len(grid_sizes)} feature levels for {len(self.strides)} anchor levels")
            self._generator.set_cell_anchors(torch.float32, torch.device(device or "cpu"))
            strides = [[torch.tensor(s, device=device), torch.tensor(s, device=device)] for s in self.strides]
            per_level: List[Tensor] = self._generator.grid_anchors([list(g) for g in grid_sizes], strides)
            if len(self._cache) >= _CACHE_SIZE:  # images of many sizes (validation): forget the oldest
                self._cache.pop(next(iter(self._cache)))
            self._cache[key] = torch.cat([a.float() + s / 2.0 for a, s in zip(per_level, self.strides)])
        return self._cache[key]
