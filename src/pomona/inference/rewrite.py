"""Inference-only rewrites of a SOLOv2 network that keep its function (up to float rounding).

* :class:`FoldedSOLOv2Head`: the kernel branch's first conv sees the features plus two coordinate
  channels. Convolution is linear, so ``conv(cat(f, c)) = conv_f(f) + conv_c(c)``, and ``conv_c(c)``
  depends only on the level's size: it is computed once per size and cached. This removes the
  130/258-channel convolution (odd channel counts fall off oneDNN's fast bf16 path), the
  concatenation, and the channel slice the category branch needed (a copy in channels_last).
* :class:`GroupNormSmallMaps`: oneDNN-less GroupNorm in channels_last is several times slower
  than in NCHW on small maps (the S x S grids); below a size it runs on an NCHW copy.
"""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from pomona.models.attention import AttBlock
from pomona.models.solov2.head import SOLOv2Head, grid_shapes, resize_level_features
from pomona.models.solov2.neck import coordinate_channels

__all__ = ["FoldedSOLOv2Head", "GroupNormSmallMaps", "rewrite_solov2_network"]


def _split_first(block: nn.Module) -> Tuple[nn.Conv2d, List[nn.Module]]:
    """The conv of a head block and the modules that follow it, in order."""
    if isinstance(block, AttBlock):
        if not isinstance(block.conv, nn.Conv2d):
            raise TypeError("a separable Att-Block in the kernel branch cannot be folded")
        return block.conv, [block.norm, block.act, block.attention]
    modules = list(block.children())  # ConvGNReLU: conv, norm, act
    return modules[0], modules[1:]


class FoldedSOLOv2Head(nn.Module):
    """:class:`~pomona.models.solov2.head.SOLOv2Head` with the coordinate channels folded into
    cached constants (see the module docstring); same inputs and outputs."""

    def __init__(self, head: SOLOv2Head):
        super().__init__()
        self.num_classes = head.num_classes
        self.num_grids = head.num_grids
        self.grid_reference = head.grid_reference
        conv, rest = _split_first(head.kernel_tower[0])
        features = conv.in_channels - 2
        self.first_conv = nn.Conv2d(features, conv.out_channels, conv.kernel_size, conv.stride, conv.padding,
                                    conv.dilation, conv.groups, bias=conv.bias is not None)
        with torch.no_grad():
            self.first_conv.weight.copy_(conv.weight[:, :features])
            if conv.bias is not None:
                self.first_conv.bias.copy_(conv.bias)
        self.first_conv.to(conv.weight.device, conv.weight.dtype)
        self.register_buffer("coord_weight", conv.weight.detach()[:, features:].clone())
        self.coord_padding = conv.padding
        self.first_rest = nn.Sequential(*rest)
        self.kernel_rest = nn.Sequential(*list(head.kernel_tower.children())[1:])
        self.cate_tower = head.cate_tower
        self.kernel_out = head.kernel_out
        self.cate_out = head.cate_out
        self._coord_terms: Dict[tuple, Tensor] = {}

    def _coord_term(self, x: Tensor, grid: Tuple[int, int]) -> Tensor:
        """``conv_c`` of the level's coordinate channels resized to the grid: ``[1, O, S_rows, S_cols]``."""
        key = (tuple(x.shape[-2:]), grid, x.dtype, x.device, self.coord_weight._version)
        term = self._coord_terms.get(key)
        if term is None:
            with torch.inference_mode(False), torch.no_grad():
                coords = coordinate_channels(torch.zeros((1,) + tuple(x.shape[1:]), dtype=x.dtype, device=x.device))
                coords = F.interpolate(coords, size=grid, mode="bilinear", align_corners=False)
                term = F.conv2d(coords, self.coord_weight.to(x.dtype), padding=self.coord_padding)
            if len(self._coord_terms) > 32:
                self._coord_terms.clear()
            self._coord_terms[key] = term
        return term

    def forward(self, feats: Sequence[Tensor], input_size: Optional[Tuple[int, int]] = None
                ) -> Tuple[List[Tensor], List[Tensor]]:
        cate_logits, kernels = [], []
        for x, grid in zip(resize_level_features(feats), grid_shapes(self.num_grids, self.grid_reference, input_size)):
            feat = F.interpolate(x, size=grid, mode="bilinear", align_corners=False)
            k = self.first_rest(self.first_conv(feat) + self._coord_term(x, grid))
            kernels.append(self.kernel_out(self.kernel_rest(k)))
            cate_logits.append(self.cate_out(self.cate_tower(feat)))
        return cate_logits, kernels


class GroupNormSmallMaps(nn.Module):
    """``nn.GroupNorm`` that runs small channels_last maps on an NCHW copy and gives the result back
    in the input's layout. Measured in bf16 on this project's CPU (torch 2.14.1): channels_last
    GroupNorm takes 270 us for 128 x 24 x 24 against 21 us in NCHW, and 318 vs ~150 us for
    256 x 24 x 24, while 512-channel maps and maps of 36 x 36 and more are faster left as they are;
    hence the rule: at most ``max_channels`` channels and ``max_pixels`` pixels."""

    def __init__(self, norm: nn.GroupNorm, max_channels: int = 256, max_pixels: int = 24 * 24):
        super().__init__()
        self.norm = norm
        self.max_channels = max_channels
        self.max_pixels = max_pixels

    def forward(self, x: Tensor) -> Tensor:
        if (x.dim() == 4 and x.shape[1] <= self.max_channels and x.shape[-1] * x.shape[-2] <= self.max_pixels
                and x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous()):
            return self.norm(x.contiguous()).contiguous(memory_format=torch.channels_last)
        return self.norm(x)


def rewrite_solov2_network(network: nn.Module) -> List[str]:
    """Apply the rewrites to a SOLOv2 network in place (eval mode); returns what was rewritten."""
    done = []
    if isinstance(network.head, SOLOv2Head):
        try:
            network.head = FoldedSOLOv2Head(network.head)
            done.append("head coordinate channels folded")
        except TypeError:
            pass
    count = 0
    for parent in list(network.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, nn.GroupNorm):
                setattr(parent, name, GroupNormSmallMaps(child))
                count += 1
    if count:
        done.append(f"{count} GroupNorms on NCHW for small maps")
    return done
