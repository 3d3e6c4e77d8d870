"""Reductions over mask tensors, fast on the CPU.

``torch.any`` and ``sum`` over a ``bool`` tensor take 6-10x longer on the CPU than ``amax`` /
``sum`` over the same bytes read as ``uint8`` (``bool`` and ``uint8`` are both one byte, so the
reinterpretation is free): 1.7 ms against 0.3 ms for ``any`` over 120 masks of 120x160.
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


def count_on(masks: Tensor) -> Tensor:
    """Non-zero pixels of each ``masks[i]`` (``[N, ...]``) as float32 ``[N]``: exact integer counts."""
    flat = masks.reshape(len(masks), -1)
    if flat.dtype == torch.bool:
        return flat.view(torch.uint8).sum(1).float()
    return (flat != 0).sum(1).float()


def extent(on: Tensor) -> Tuple[Tensor, Tensor]:
    """First and last True index along dim 1 of ``bool[n, L]`` (rows without one: ``L`` and ``-1``)."""
    length = on.shape[1]
    index = torch.arange(length, device=on.device)
    return torch.where(on, index, length).amin(1), torch.where(on, index, -1).amax(1)
