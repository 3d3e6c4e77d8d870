"""Reductions over mask tensors, fast on the CPU.

``torch.any`` and ``sum`` over a ``bool`` tensor take 6-10x longer on the CPU than ``amax`` /
``sum`` over the same bytes read as ``uint8`` (``bool`` and ``uint8`` are both one byte, so the
reinterpretation is free): 1.7 ms against 0.3 ms for ``any`` over 120 masks of 120x160.

A ``uint8`` sum accumulates in ``int64``, and the CPU kernel first widens its whole input: counting
120 candidate masks of 184x320 (a 1280x720 frame) made a 54 MB temporary and took 30-38 ms.
:func:`count_on` therefore sums into ``int32`` a few rows at a time (2-3 ms, a 2 MB temporary).
"""

from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor

__all__ = ["any_along", "count_on", "extent"]


def any_along(masks: Tensor, dim: int) -> Tensor:
    """``masks.any(dim)`` for a bool (or 0/1 float) tensor: ``bool`` of the reduced shape."""
    if masks.dtype == torch.bool:
        return masks.view(torch.uint8).amax(dim) > 0
    return masks.amax(dim) > 0


#: elements per slice of :func:`count_on` (its int32 temporary: 2 MB)
COUNT_CHUNK = 1 << 19


def count_on(masks: Tensor) -> Tensor:
    """Non-zero pixels of each ``masks[i]`` (``[N, ...]``) as float32 ``[N]``: exact integer counts
    (masks of up to 2**31 - 1 pixels)."""
    if len(masks) == 0:
        return torch.zeros(0, dtype=torch.float32, device=masks.device)
    flat = masks.reshape(len(masks), -1)
    if flat.dtype != torch.bool:
        flat = flat != 0
    flat = flat.view(torch.uint8)
    rows = max(1, COUNT_CHUNK // max(1, flat.shape[1]))
    if rows >= len(flat):
        return flat.sum(1, dtype=torch.int32).float()
    out = torch.empty(len(flat), dtype=torch.float32, device=flat.device)
    for start in range(0, len(flat), rows):
        out[start : start + rows] = flat[start : start + rows].sum(1, dtype=torch.int32)
    return out


def extent(on: Tensor) -> Tuple[Tensor, Tensor]:
    """First and last True index along dim 1 of ``bool[n, L]`` (rows without one: ``L`` and ``-1``)."""
    length = on.shape[1]
    index = torch.arange(length, device=on.device)
    return torch.where(on, index, length).amin(1), torch.where(on, index, -1).amax(1)
