"""FPN neck and SOLOv2's unified mask-feature branch."""

from __future__ import annotations

import math
from collections import OrderedDict
from typing import List, Mapping, Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor
from torchvision.ops.feature_pyramid_network import FeaturePyramidNetwork, LastLevelMaxPool

from pomona.errors import ModelError
from pomona.models.attention import conv_block
from pomona.models.backbones import FeatureSpec

__all__ = ["FPNNeck", "MaskFeatureBranch", "coordinate_channels"]


def coordinate_channels(x: Tensor) -> Tensor:
    """Normalised (x, y) coordinates in [-1, 1] for every position of ``x``: ``[B, 2, H, W]``.

    Built from the (static, at export) spatial size with ``linspace``, so a traced graph holds
    them as constants instead of data-dependent ops.
    """
    batch, _, height, width = x.shape
    xs = torch.linspace(-1.0, 1.0, int(width), device=x.device, dtype=x.dtype)
    ys = torch.linspace(-1.0, 1.0, int(height), device=x.device, dtype=x.dtype)
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([grid_x, grid_y])[None].expand(int(batch), 2, int(height), int(width))


class FPNNeck(nn.Module):
    """torchvision's FPN over the backbone features plus a max-pool P6 (SOLOv2's ``num_outs=5``).

    Args:
        input_shape: the backbone's ``output_shape()`` (fine to coarse).
        out_channels: FPN width (256 in SOLOv2).

    ``forward(feats) -> OrderedDict{"p2": ..., "p6": ...}``; names follow the input strides
    (``p{log2(stride)}``), the extra level is one stride coarser.
    """

    def __init__(self, input_shape: Mapping[str, FeatureSpec], out_channels: int = 256):
        super().__init__()
        self.in_features = list(input_shape)
        self.fpn = FeaturePyramidNetwork(
            [spec.channels for spec in input_shape.values()], out_channels, extra_blocks=LastLevelMaxPool()
        )
        strides = [spec.stride for spec in input_shape.values()] + [2 * list(input_shape.values())[-1].stride]
        self._output_shape = OrderedDict(
            (f"p{int(math.log2(s))}", FeatureSpec(out_channels, s)) for s in strides
        )

    def output_shape(self) -> "OrderedDict[str, FeatureSpec]":
        return OrderedDict(self._output_shape)

    def forward(self, feats: Mapping[str, Tensor]) -> "OrderedDict[str, Tensor]":
        outs = self.fpn(OrderedDict((name, feats[name]) for name in self.in_features))
        return OrderedDict(zip(self._output_shape, outs.values()))


class MaskFeatureBranch(nn.Module):
    """Unified mask features at the finest level's scale (1/4), shared by all levels.

    Level ``i`` (stride ``s_i``) goes through ``log2(s_i / s_0)`` blocks of (3x3 conv + 2x
    bilinear upsampling), the finest through one conv; the coarsest used level gets the two
    coordinate channels first. The sum goes through a 1x1 conv + GN + ReLU to ``out_channels``
    (the dynamic-kernel length E).

    Args:
        input_shape: the neck's levels used, fine to coarse (SOLOv2: P2..P5).
        feat_channels: width of the per-level towers (128).
        out_channels: E (256).
        attention: use the paper's Att-Block (depthwise separable conv + strip attention).
        attention_kernel_size: K of the strip attention.
        attention_mid_channels: channels of the attention's squeezed map.

    Shape: ``forward(list of [B, C, H/s_i, W/s_i]) -> [B, E, H/s_0, W/s_0]``.
    """

    def __init__(
        self,
        input_shape: Mapping[str, FeatureSpec],
        *,
        feat_channels: int = 128,
        out_channels: int = 256,
        attention: bool = False,
        attention_kernel_size: int = 31,
        attention_mid_channels: int = 1,
        num_groups: int = 32,
    ):
        super().__init__()
        specs = list(input_shape.values())
        self.in_features = list(input_shape)
        finest = specs[0].stride
        self.out_stride = finest
        self.out_channels = out_channels
        self.levels = nn.ModuleList()
        for index, spec in enumerate(specs):
            num_up = int(round(math.log2(spec.stride / finest)))
            if 2**num_up * finest != spec.stride:
                raise ModelError(f"mask-feature levels must have power-of-two strides, got {spec.stride}")
            coords = index == len(specs) - 1 and index > 0
            self.levels.append(
                self._tower(spec.channels + (2 if coords else 0), feat_channels, max(num_up, 1), num_up > 0,
                            attention, attention_kernel_size, attention_mid_channels, num_groups)
            )
        self.with_coords = len(specs) > 1
        self.fuse = nn.Sequential(
            nn.Conv2d(feat_channels, out_channels, 1, bias=False),
            nn.GroupNorm(num_groups, out_channels),
            nn.ReLU(inplace=True),
        )

    @staticmethod
    def _tower(in_ch, feat_ch, num_blocks, upsample, attention, kernel_size, mid_channels, num_groups) -> nn.Sequential:
        layers: List[nn.Module] = []
        for block in range(num_blocks):
            layers.append(
                conv_block(in_ch if block == 0 else feat_ch, feat_ch, attention=attention, separable=True,
                           kernel_size=kernel_size, mid_channels=mid_channels, num_groups=num_groups)
            )
            if upsample:
                layers.append(nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False))
        return nn.Sequential(*layers)

    def forward(self, feats: Sequence[Tensor]) -> Tensor:
        fused = self.levels[0](feats[0])
        for index in range(1, len(self.levels)):
            x = feats[index]
            if self.with_coords and index == len(self.levels) - 1:
                x = torch.cat([x, coordinate_channels(x)], 1)
            up = self.levels[index](x)
            # Odd input sizes make 2x upsampling overshoot by a pixel; inputs padded to the
            # backbone's size divisibility never do, so this is a no-op there.
            if up.shape[-2:] != fused.shape[-2:]:
                up = F.interpolate(up, size=fused.shape[-2:], mode="bilinear", align_corners=False)
            fused = fused + up
        return self.fuse(fused)
