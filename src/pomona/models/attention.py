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
* **Computation.** The strip convs are computed as dense band matrices (:class:`StripConv`), a
  matmul per axis with exactly the ``H^2 W`` / ``H W^2`` cost whatever K is (K only sets how far
  the band reaches); numerically equal to ``nn.Conv2d`` with a ``K x 1`` / ``1 x K`` kernel
  (tested), and safe where oneDNN's conv is not. Measured for the paper's model at 1333 x 800:
  7 mask-branch modules, 1351 params, 134 MFLOPs; 4 kernel-branch modules, 2692 params,
  18 MFLOPs (``benchmarks/bench_model.py``) — under 0.05 % of the model's FLOPs.
* **Gate.** Att-Block = conv (regular or depthwise separable) -> GroupNorm -> ReLU -> attention;
  the gate multiplies the block's output, so the block replaces a plain conv one to one.

The class is called :class:`StripSpatialAttention` because timm's ``LightSpatialAttn`` is a
different operation (channel mean + max pooled to one map, then one square 7x7 conv; no strips).
"""

from __future__ import annotations

import torch
import torch.nn as nn
from torch import Tensor

from pomona.errors import ModelError

__all__ = ["StripSpatialAttention", "StripConv", "AttBlock", "ConvGNReLU", "conv_block"]


def _band_matrix(weight: Tensor, length: int) -> Tensor:
    """Dense ``[O, L, C, L]`` matrix of a zero-padded 1-D conv with ``weight [O, C, K]`` on length L.

    ``M[o, i, c, j] = weight[o, c, j - i + K // 2]`` where that tap exists, else 0. The index
    pattern depends only on the (static) length, so a traced graph holds it as a constant.
    """
    out_ch, in_ch, k = weight.shape
    offsets = torch.arange(length, device=weight.device)
    taps = offsets[None, :] - offsets[:, None] + k // 2  # [L_out, L_in]
    valid = (taps >= 0) & (taps < k)
    band = weight[:, :, taps.clamp(0, k - 1)] * valid.to(weight.dtype)  # [O, C, L_out, L_in]
    return band.permute(0, 2, 1, 3)


class StripConv(nn.Module):
    """A ``K x 1`` (``axis="vertical"``) or ``1 x K`` conv with zero padding ``K // 2``, as a matmul.

    Equal to ``nn.Conv2d(C, O, (K, 1), padding=(K // 2, 0))`` (resp. ``1 x K``) but computed as one
    dense band matrix per axis: an ``[O L, C L]`` matrix times the features, i.e. exactly the
    paper's ``H^2 W`` (resp. ``H W^2``) cost per channel pair. It also avoids oneDNN's
    convolution, which corrupted memory for single-channel maps with kernels taller than the map on
    the 2-core Intel Xeon (AMX) development VM (torch 2.14.1 CPU; reproduced with a bare ``nn.Conv2d``).
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, axis: str):
        super().__init__()
        if axis not in ("vertical", "horizontal"):
            raise ModelError(f"strip conv axis must be 'vertical' or 'horizontal', got {axis!r}")
        self.axis = axis
        self.kernel_size = kernel_size
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels, kernel_size))
        self.bias = nn.Parameter(torch.zeros(out_channels))
        # Same default init as nn.Conv2d with this fan-in.
        nn.init.kaiming_uniform_(self.weight, a=5**0.5)
        bound = 1 / (in_channels * kernel_size) ** 0.5
        nn.init.uniform_(self.bias, -bound, bound)

    def band(self, length: int) -> Tensor:
        """The ``[O L, C L]`` band matrix for maps of ``length`` along the axis.

        Without autograd (inference) it is cached per (length, dtype, device) and rebuilt when the
        weight changes (its version counter moves on every in-place update, load_state_dict
        included); building it is most of the cost of a strip conv on small maps.
        """
        out_ch, in_ch, _ = self.weight.shape
        if (torch.is_grad_enabled() and self.weight.requires_grad) or torch.compiler.is_compiling():
            # (a compiled graph folds it into a constant itself; a dict cache would break the graph)
            return _band_matrix(self.weight, length).reshape(out_ch * length, in_ch * length)
        key = (length, self.weight.dtype, self.weight.device, self.weight._version, self.weight.data_ptr())
        cache = self.__dict__.setdefault("_band_cache", {})
        band = cache.get(key)
        if band is None:
            if len(cache) > 16:
                cache.clear()
            # A normal tensor (not an inference tensor), so the cache serves both modes.
            with torch.inference_mode(False), torch.no_grad():
                band = _band_matrix(self.weight, length).reshape(out_ch * length, in_ch * length)
            cache[key] = band
        return band

    def forward(self, x: Tensor) -> Tensor:
        batch, channels, height, width = x.shape
        out_ch = self.weight.shape[0]
        if self.axis == "vertical":
            y = self.band(int(height)) @ x.reshape(batch, channels * height, width)  # [B, O H, W]
            y = y.reshape(batch, out_ch, height, width)
        else:
            rows = x.permute(0, 2, 1, 3).reshape(batch, height, channels * width)
            y = (rows @ self.band(int(width)).t()).reshape(batch, height, out_ch, width).permute(0, 2, 1, 3)
        return y + self.bias[None, :, None, None]


class StripSpatialAttention(nn.Module):
    """``x * sigmoid(strip_1xK(strip_Kx1(conv_1x1(x))))`` — the paper's lightweight spatial attention.

    Args:
        channels: channels C of the features to gate.
        kernel_size: K of the ``K x 1`` and ``1 x K`` strip convs (odd; zero padding ``K // 2``).
        mid_channels: channels m of the squeezed map the strips run on (1 = the paper's stated cost).

    Shape: ``[B, C, H, W] -> [B, C, H, W]``. Params: ``C m + m + K m^2 + m + K m + 1``.
    """

    def __init__(self, channels: int, kernel_size: int = 31, mid_channels: int = 1):
        super().__init__()
        if kernel_size < 1 or kernel_size % 2 == 0:
            raise ModelError(f"attention kernel_size must be a positive odd number, got {kernel_size}")
        self.kernel_size = kernel_size
        self.squeeze = nn.Conv2d(channels, mid_channels, 1)
        self.vertical = StripConv(mid_channels, mid_channels, kernel_size, "vertical")
        self.horizontal = StripConv(mid_channels, 1, kernel_size, "horizontal")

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
