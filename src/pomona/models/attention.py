"""The segmentation paper's lightweight spatial attention and its Att-Block.

How the paper's description is read (sections 2.1.3-2.1.4; the paper gives neither K, the channels
of the attention convs, nor where exactly the gate sits):

* **Channels.** The stated cost, ``H^2 W + H W^2``, has no channel factor, so the strip convs run on
  a single-channel map: a 1x1 conv first squeezes the ``C`` feature channels to ``mid_channels``
  (default 1), a ``K x 1`` conv aggregates along each column, a ``1 x K`` conv over its output
  aggregates along each row (``mid_channels -> 1``), and a sigmoid turns the result into a spatial
  map ``[B, 1, H, W]`` that multiplies every channel of the features.
* **K.** ``H^2 W`` means every output sees a whole column. With zero padding ``K // 2``, a kernel of
  ``K = 2 L - 1`` lets every position of a map of side ``L`` see the whole column/row. The kernel
  branch runs on S x S grids with S <= 40, so its default K = 2 * max(S) - 1 = 79 is exactly
  whole-column then whole-row aggregation at every level (the convs are shared across levels, so
  one K must serve all S). The mask-feature branch runs on maps of 1/4..1/32 of the input (about
  200 x 334 at 800 x 1333), whose size changes with the input; there a fixed, configurable K is
  used (default 31: ~124 input pixels at 1/4 scale, two to three apple diameters, and the whole
  column at 1/32). Both K are builder arguments, so whole-axis K can be chosen for a fixed size.
* **Gate.** Att-Block = conv (regular or depthwise separable) -> GroupNorm -> ReLU -> attention;
  the gate multiplies the block's output, so the block replaces a plain conv one to one.

The class is called :class:`StripSpatialAttention` because timm's ``LightSpatialAttn`` is a
different operation (channel-pooled 3x3 conv, no strips).
"""

from __future__ import annotations

import torch.nn as nn
from torch import Tensor

from pomona.errors import ModelError

__all__ = ["StripSpatialAttention", "AttBlock", "ConvGNReLU", "conv_block"]


class StripSpatialAttention(nn.Module):
    """``x * sigmoid(conv_1xK(conv_Kx1(conv_1x1(x))))`` — the paper's lightweight spatial attention.

    Args:
        channels: channels C of the features to gate.
        kernel_size: K of the ``K x 1`` and ``1 x K`` strip convs (odd; zero padding ``K // 2``).
        mid_channels: channels of the squeezed map the strips run on (1 = the paper's stated cost).

    Shape: ``[B, C, H, W] -> [B, C, H, W]``. Cost: ``H W (C m + K m^2 + K m)`` multiply-adds.
    """

    def __init__(self, channels: int, kernel_size: int = 31, mid_channels: int = 1):
        super().__init__()
        if kernel_size < 1 or kernel_size % 2 == 0:
            raise ModelError(f"attention kernel_size must be a positive odd number, got {kernel_size}")
        pad = kernel_size // 2
        self.kernel_size = kernel_size
        self.squeeze = nn.Conv2d(channels, mid_channels, 1)
        self.vertical = nn.Conv2d(mid_channels, mid_channels, (kernel_size, 1), padding=(pad, 0))
        self.horizontal = nn.Conv2d(mid_channels, 1, (1, kernel_size), padding=(0, pad))

    def attention_map(self, x: Tensor) -> Tensor:
        """The spatial attention map ``[B, 1, H, W]`` in 0..1."""
        return self.horizontal(self.vertical(self.squeeze(x))).sigmoid()

    def forward(self, x: Tensor) -> Tensor:
        return x * self.attention_map(x)


class ConvGNReLU(nn.Sequential):
    """3x3 (or ``kernel_size``) conv without bias -> GroupNorm -> ReLU: SOLOv2's plain block."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, num_groups: int = 32):
        super().__init__(
            nn.Conv2d(in_channels, out_channels, kernel_size, padding=kernel_size // 2, bias=False),
            nn.GroupNorm(num_groups, out_channels),
            nn.ReLU(inplace=True),
        )


class AttBlock(nn.Module):
    """Att-Block: conv -> GroupNorm -> ReLU -> :class:`StripSpatialAttention`.

    Args:
        in_channels, out_channels: of the conv.
        separable: depthwise 3x3 + pointwise 1x1 (mask-feature branch) instead of a regular 3x3
            conv (kernel branch).
        kernel_size: K of the attention's strip convs.
        mid_channels: channels of the attention's squeezed map.
        num_groups: GroupNorm groups.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        *,
        separable: bool,
        kernel_size: int = 31,
        mid_channels: int = 1,
        num_groups: int = 32,
    ):
        super().__init__()
        if separable:
            conv: nn.Module = nn.Sequential(
                nn.Conv2d(in_channels, in_channels, 3, padding=1, groups=in_channels, bias=False),
                nn.Conv2d(in_channels, out_channels, 1, bias=False),
            )
        else:
            conv = nn.Conv2d(in_channels, out_channels, 3, padding=1, bias=False)
        self.conv = conv
        self.norm = nn.GroupNorm(num_groups, out_channels)
        self.act = nn.ReLU(inplace=True)
        self.attention = StripSpatialAttention(out_channels, kernel_size, mid_channels)

    def forward(self, x: Tensor) -> Tensor:
        return self.attention(self.act(self.norm(self.conv(x))))


def conv_block(
    in_channels: int,
    out_channels: int,
    *,
    attention: bool,
    separable: bool,
    kernel_size: int,
    mid_channels: int = 1,
    num_groups: int = 32,
) -> nn.Module:
    """A 3x3 block of a SOLOv2 branch: the paper's Att-Block when ``attention``, else the plain one."""
    if attention:
        return AttBlock(
            in_channels,
            out_channels,
            separable=separable,
            kernel_size=kernel_size,
            mid_channels=mid_channels,
            num_groups=num_groups,
        )
    return ConvGNReLU(in_channels, out_channels, 3, num_groups)
