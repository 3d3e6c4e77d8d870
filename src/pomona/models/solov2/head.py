"""SOLOv2's kernel and category branches over S x S grids."""

from __future__ import annotations

import math
from typing import List, Optional, Sequence, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from pomona.errors import ModelError
from pomona.models.attention import ConvGNReLU, conv_block
from pomona.models.solov2.losses import PRIOR_TERMS
from pomona.models.solov2.neck import coordinate_channels

#: Initial (1, dx, dy, dx^2, dy^2, dx dy) weights of the position prior.
PRIOR_INIT = (2.0, 0.0, 0.0, -1.0, -1.0, 0.0)


__all__ = ["SOLOv2Head", "resize_level_features", "grid_shapes", "head_strides", "init_head_weights"]


def init_head_weights(convs: Sequence[nn.Conv2d], cate_out: nn.Conv2d, kernel_out: nn.Conv2d, *,
                      prior_prob: float, position_prior: bool) -> None:
    """SOLOv2's head initialisation: every conv N(0, 0.01) with zero bias, the category bias at the focal-loss
    prior ``prior_prob``, and, with the position prior, its kernel terms at :data:`PRIOR_INIT`
    (logit 2 - dx^2 - dy^2: on within sqrt(2) strides of the centre)."""
    for conv in convs:
        nn.init.normal_(conv.weight, std=0.01)
        if conv.bias is not None:
            nn.init.zeros_(conv.bias)
    nn.init.constant_(cate_out.bias, -math.log((1 - prior_prob) / prior_prob))
    if position_prior:
        with torch.no_grad():
            kernel_out.bias[-PRIOR_TERMS:] = torch.tensor(PRIOR_INIT)


def resize_level_features(feats: Sequence[Tensor]) -> List[Tensor]:
    """SOLOv2's level resizing: the finest level is halved, the coarsest brought to the next one.

    With P2..P6 this makes the strides the heads see ``[8, 8, 16, 32, 32]``.
    """
    out = list(feats)
    if len(out) < 3:
        return out
    out[0] = F.interpolate(out[0], size=out[1].shape[-2:], mode="bilinear", align_corners=False)
    out[-1] = F.interpolate(out[-1], size=out[-2].shape[-2:], mode="bilinear", align_corners=False)
    return out


def grid_shapes(num_grids: Sequence[int], grid_reference: Optional[int],
                input_size: Optional[Tuple[int, int]] = None) -> List[Tuple[int, int]]:
    """(rows, cols) of each level's grid: ``(S, S)`` without a ``grid_reference``; else the grid
    scaled with the padded input ``(H, W)``: ``(round(S * H / ref), round(S * W / ref))``, at least 1."""
    if grid_reference is None:
        return [(int(s), int(s)) for s in num_grids]
    if input_size is None:
        raise ModelError("a head whose grids follow the input size (grid_reference) needs the input size")
    height, width = (int(v) for v in input_size)
    ref = float(grid_reference)
    return [(max(1, int(round(s * height / ref))), max(1, int(round(s * width / ref)))) for s in num_grids]


def head_strides(level_strides: Sequence[int]) -> List[int]:
    """The strides the heads see after :func:`resize_level_features`."""
    strides = list(level_strides)
    if len(strides) >= 3:
        strides[0], strides[-1] = strides[1], strides[-2]
    return strides


class SOLOv2Head(nn.Module):
    """Category and dynamic-kernel predictions per level on ``S_i x S_i`` grids.

    Args:
        in_channels: channels of the level features (FPN width).
        num_classes: foreground categories (sigmoid outputs, no background channel).
        kernel_channels: E, the length of each dynamic 1x1 kernel (= mask-feature channels).
        num_grids: S per level.
        feat_channels: width of both towers (512).
        num_convs: stacked 3x3 blocks per tower (4).
        attention: the paper's Att-Block (regular conv + strip attention) in the kernel tower.
        attention_kernel_size: K of the strip attention (default: whole column/row at max(S)).
        prior_prob: initial foreground probability of the category output.
        grid_reference: None (SOLOv2): every level is an S x S grid whatever the input, so a cell is a
            fixed fraction of the image. An input side in pixels: ``num_grids`` hold at a
            ``grid_reference`` x ``grid_reference`` input and grids follow the input size
            (``round(S * H / ref) x round(S * W / ref)`` cells), so a cell keeps its size in pixels
            -- a model trained on tiles then separates fruit the same way on a wide camera frame.
        position_prior: predict 6 more kernel entries per cell, the weights of a quadratic in the
            offset from the cell centre that is added to the mask logits
            (:func:`~pomona.models.solov2.losses.dynamic_masks`); they start as a disc of radius
            ``sqrt(2)`` strides of the level, so masks are local from the first iteration.

    ``forward(level feats) -> (cate_logits: list [B, C, S, S], kernels: list [B, E, S, S])``.
    """

    def __init__(
        self,
        in_channels: int,
        num_classes: int,
        kernel_channels: int,
        num_grids: Sequence[int],
        *,
        feat_channels: int = 512,
        num_convs: int = 4,
        attention: bool = False,
        attention_kernel_size: int | None = None,
        attention_mid_channels: int = 1,
        num_groups: int = 32,
        prior_prob: float = 0.01,
        position_prior: bool = False,
        grid_reference: Optional[int] = None,
    ):
        super().__init__()
        if num_classes < 1:
            raise ModelError(f"num_classes must be at least 1, got {num_classes}")
        self.num_classes = num_classes
        self.num_grids = tuple(int(s) for s in num_grids)
        if grid_reference is not None and int(grid_reference) < 1:
            raise ModelError(f"grid_reference must be an input side in pixels (>= 1), got {grid_reference}")
        self.grid_reference = None if grid_reference is None else int(grid_reference)
        k = attention_kernel_size if attention_kernel_size is not None else 2 * max(self.num_grids) - 1
        kernel_tower, cate_tower = [], []
        for index in range(num_convs):
            cin = feat_channels if index > 0 else in_channels
            kernel_tower.append(
                conv_block(cin + (2 if index == 0 else 0), feat_channels, attention=attention, separable=False,
                           kernel_size=k, mid_channels=attention_mid_channels, num_groups=num_groups)
            )
            cate_tower.append(ConvGNReLU(cin, feat_channels, 3, num_groups))
        self.kernel_tower = nn.Sequential(*kernel_tower)
        self.cate_tower = nn.Sequential(*cate_tower)
        self.position_prior = bool(position_prior)
        self.kernel_out = nn.Conv2d(feat_channels, kernel_channels + (PRIOR_TERMS if position_prior else 0), 3,
                                    padding=1)
        self.cate_out = nn.Conv2d(feat_channels, num_classes, 3, padding=1)
        self._init_weights(prior_prob)

    def _init_weights(self, prior_prob: float) -> None:
        init_head_weights([m for m in self.modules() if isinstance(m, nn.Conv2d)], self.cate_out, self.kernel_out,
                          prior_prob=prior_prob, position_prior=self.position_prior)

    def grid_shapes(self, input_size: Optional[Tuple[int, int]] = None) -> List[Tuple[int, int]]:
        """(rows, cols) of every level's grid for a padded input of ``input_size`` (H, W)."""
        return grid_shapes(self.num_grids, self.grid_reference, input_size)

    def forward(self, feats: Sequence[Tensor], input_size: Optional[Tuple[int, int]] = None
                ) -> Tuple[List[Tensor], List[Tensor]]:
        if len(feats) != len(self.num_grids):
            raise ModelError(f"the head has {len(self.num_grids)} grids but got {len(feats)} levels")
        cate_logits, kernels = [], []
        for x, grid in zip(resize_level_features(feats), self.grid_shapes(input_size)):
            x = torch.cat([x, coordinate_channels(x)], 1)
            x = F.interpolate(x, size=grid, mode="bilinear", align_corners=False)
            kernels.append(self.kernel_out(self.kernel_tower(x)))
            cate_logits.append(self.cate_out(self.cate_tower(x[:, :-2])))
        return cate_logits, kernels
