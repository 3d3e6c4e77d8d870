"""SOLOv2 target assignment: which grid cell of which level predicts which instance.

All tensor ops on the targets' device; the only Python loops run over levels and images.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Sequence, Tuple, Union

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["LevelTargets", "assign_level", "build_targets", "center_of_mass", "mask_targets", "pad_masks"]


@dataclass
class LevelTargets:
    """Targets of one level for a batch.

    Attributes:
        labels: int64[B, S*S] category index per cell, ``num_classes`` for background.
        instance_index: int64[B, S*S] index of the instance (within its image) per cell, -1 if none.
    """

    labels: Tensor
    instance_index: Tensor

    @property
    def positive(self) -> Tensor:
        return self.instance_index >= 0


def center_of_mass(masks: Tensor) -> Tuple[Tensor, Tensor]:
    """Centre of mass ``(cy, cx)`` float[N] in pixels of bool/uint8[N, H, W] masks (0 for empty ones)."""
    masks = masks.float()
    area = masks.sum((1, 2)).clamp(min=1)
    ys = torch.arange(masks.shape[1], device=masks.device, dtype=torch.float32)
    xs = torch.arange(masks.shape[2], device=masks.device, dtype=torch.float32)
    cy = (masks.sum(2) * ys).sum(1) / area
    cx = (masks.sum(1) * xs).sum(1) / area
    return cy, cx


def _cell(coord: Tensor, extent: int, grid: int) -> Tensor:
    """Grid cell index of pixel coordinates along an axis of ``extent`` pixels."""
    return torch.floor(coord / extent * grid).long()


def assign_level(
    boxes: Tensor,
    labels: Tensor,
    masks: Tensor,
    *,
    grid: Union[int, Tuple[int, int]],
    scale_range: Tuple[float, float],
    input_size: Tuple[int, int],
    pos_scale: float = 0.2,
    num_classes: int = 1,
) -> Tuple[Tensor, Tensor]:
    """Positive cells of one level for one image.

    An instance trains this level when ``lower <= sqrt(w h) <= upper`` of its box and its mask is
    not empty. Its cells are the grid cells covered by the centre region (mask centre of mass +-
    ``pos_scale`` * half the box size), limited to the centre cell +- 1. Where instances overlap,
    the later one wins (as in the reference implementation).

    Args:
        boxes: float[N, 4] xyxy in input pixels.
        labels: int64[N] 0-based categories.
        masks: bool/uint8[N, H, W] at the input (padded) size.
        grid: S, or (S_rows, S_cols) for a rectangular grid (grids that follow the input size).
        scale_range: (lower, upper) of sqrt(box area).
        input_size: (H, W) of the padded input the grid spans.

    Returns:
        ``(cell_labels int64[S*S] with num_classes = background, cell_instance int64[S*S], -1 = none)``
        (row-major; ``S_rows * S_cols`` cells for a rectangular grid).
    """
    device = boxes.device
    rows, cols = (grid, grid) if isinstance(grid, int) else (int(grid[0]), int(grid[1]))
    cell_labels = torch.full((rows * cols,), num_classes, dtype=torch.int64, device=device)
    cell_instance = torch.full((rows * cols,), -1, dtype=torch.int64, device=device)
    if len(boxes) == 0:
        return cell_labels, cell_instance
    height, width = input_size
    wh = (boxes[:, 2:] - boxes[:, :2]).clamp(min=0)
    scale = (wh[:, 0] * wh[:, 1]).sqrt()
    hit = (scale >= scale_range[0]) & (scale <= scale_range[1]) & (masks.flatten(1).sum(1) > 0)
    if not bool(hit.any()):
        return cell_labels, cell_instance
    index = hit.nonzero().squeeze(1)
    cy, cx = center_of_mass(masks[index])
    half_h = 0.5 * wh[index, 1] * pos_scale
    half_w = 0.5 * wh[index, 0] * pos_scale
    centre_row, centre_col = _cell(cy, height, rows), _cell(cx, width, cols)
    top = torch.maximum(_cell(cy - half_h, height, rows).clamp(min=0), centre_row - 1)
    bottom = torch.minimum(_cell(cy + half_h, height, rows).clamp(max=rows - 1), centre_row + 1)
    left = torch.maximum(_cell(cx - half_w, width, cols).clamp(min=0), centre_col - 1)
    right = torch.minimum(_cell(cx + half_w, width, cols).clamp(max=cols - 1), centre_col + 1)
    row_cells = torch.arange(rows, device=device)
    col_cells = torch.arange(cols, device=device)
    rows_in = (row_cells[None] >= top[:, None]) & (row_cells[None] <= bottom[:, None])  # [n, S_rows]
    cols_in = (col_cells[None] >= left[:, None]) & (col_cells[None] <= right[:, None])
    covers = (rows_in[:, :, None] & cols_in[:, None, :]).flatten(1)  # [n, S_rows*S_cols]
    order = torch.arange(len(index), device=device)[:, None].expand_as(covers)
    winner = torch.where(covers, order, torch.full_like(order, -1)).max(0).values  # later instance wins
    positive = winner >= 0
    cell_instance[positive] = index[winner[positive]]
    cell_labels[positive] = labels[cell_instance[positive]]
    return cell_labels, cell_instance


def build_targets(
    targets: Sequence[dict],
    *,
    num_grids: Sequence[Union[int, Tuple[int, int]]],
    scale_ranges: Sequence[Tuple[float, float]],
    input_size: Tuple[int, int],
    pos_scale: float,
    num_classes: int,
) -> List[LevelTargets]:
    """Per-level targets for a batch.

    Args:
        targets: per image ``boxes`` float[N, 4] (input pixels), ``labels`` int64[N] 1-based and
            ``masks`` [N, h, w] at the resized image size (padded here to ``input_size``).
        input_size: (H, W) of the padded batch.

    Returns:
        One :class:`LevelTargets` per level.
    """
    per_level: List[Tuple[List[Tensor], List[Tensor]]] = [([], []) for _ in num_grids]
    for target in targets:
        masks = pad_masks(target["masks"], input_size)
        labels = target["labels"].long() - 1
        for level, (grid, scale_range) in enumerate(zip(num_grids, scale_ranges)):
            cell_labels, cell_instance = assign_level(
                target["boxes"], labels, masks, grid=grid, scale_range=tuple(scale_range),
                input_size=input_size, pos_scale=pos_scale, num_classes=num_classes,
            )
            per_level[level][0].append(cell_labels)
            per_level[level][1].append(cell_instance)
    return [LevelTargets(torch.stack(lab), torch.stack(ins)) for lab, ins in per_level]


def pad_masks(masks: Tensor, size: Tuple[int, int]) -> Tensor:
    """Zero-pad uint8/bool[N, h, w] masks at the bottom/right to ``size`` (H, W)."""
    height, width = size
    masks = masks.to(torch.uint8)
    return F.pad(masks, (0, width - masks.shape[-1], 0, height - masks.shape[-2]))


def mask_targets(masks: Tensor, input_size: Tuple[int, int], out_size: Tuple[int, int]) -> Tensor:
    """Binary float[N, h', w'] masks at the mask-feature size from [N, h, w] at the resized size."""
    padded = pad_masks(masks, input_size).float()
    if len(padded) == 0:
        return padded.new_zeros((0,) + tuple(out_size))
    return (F.interpolate(padded[None], size=out_size, mode="bilinear", align_corners=False)[0] >= 0.5).float()
