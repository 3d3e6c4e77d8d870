"""Wide inverted-residual blocks computed a few channels at a time, for exported graphs.

An MBConv block widens its input six times (1x1 expand), filters every channel on its own (kxk
depthwise) and narrows it again (1x1 project). Near the input that wide tensor is the largest of
the whole network: EfficientNet-Lite0's first stage-2 block holds 96 channels at half resolution,
86 MB in fp32 at 1280x720, where YOLOv8n-seg's largest tensor is 14 MB. Expand, ReLU6 and
depthwise act on each channel separately, and the projection is a sum over channels, so

    project(dw(expand(x))) = bias + sum_g W_project[:, g] @ dw_g(expand_g(x))

for any split of the wide channels into groups ``g``: the same numbers up to float summation
order, with only one group's slice of the wide tensor alive at a time. Exported runtimes
(OpenVINO, onnxruntime) then plan a smaller activation arena; the time is unchanged (the same
FLOPs in a few more, smaller convs).

:func:`group_wide_blocks` applies this in place to the blocks whose wide tensor is at 1/4 of the
input resolution or finer, where it matters. It is an inference rewrite: BatchNorm is folded
(running statistics), so the module must be in eval mode and is not meant for training.
"""

from __future__ import annotations

from typing import List, Optional, Sequence, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor
from torch.nn.utils.fusion import fuse_conv_bn_eval

from pomona.models.efficientnet_lite import Conv2dSame, MBConvLite

__all__ = ["ChannelGroupedMBConv", "group_wide_blocks", "DEFAULT_GROUPS", "DEFAULT_MAX_STRIDE"]

#: channel groups of a rewritten block (Lite0: 96 -> 4 x 24 and 144 -> 4 x 36 wide channels)
DEFAULT_GROUPS = 4
#: blocks whose input is at this stride of the network input or finer are rewritten
DEFAULT_MAX_STRIDE = 4


def _folded(layer: nn.Module) -> nn.Conv2d:
    """The conv of a ``conv -> norm [-> act]`` stage with an inference BatchNorm folded into it
    (or already folded: the norm is ``nn.Identity``)."""
    conv, norm = layer[0], layer[1]
    if isinstance(norm, nn.BatchNorm2d):
        return fuse_conv_bn_eval(conv, norm)
    if not isinstance(norm, nn.Identity):
        raise TypeError(f"cannot fold {type(norm).__name__} into a convolution")
    return conv


def _sliced(conv: nn.Conv2d, rows: slice, cols: Optional[slice] = None, depthwise: bool = False,
            bias: bool = True) -> nn.Conv2d:
    """A new conv holding ``conv``'s output channels ``rows`` (and input channels ``cols``)."""
    weight = conv.weight[rows] if cols is None else conv.weight[rows, cols]
    out_ch = weight.shape[0]
    in_ch = out_ch if depthwise else weight.shape[1]
    groups = out_ch if depthwise else 1
    kernel, stride = conv.kernel_size[0], conv.stride[0]
    if isinstance(conv, Conv2dSame):
        new: nn.Conv2d = Conv2dSame(in_ch, out_ch, kernel, stride, groups=groups, bias=bias)
    else:
        new = nn.Conv2d(in_ch, out_ch, kernel, stride, padding=conv.padding, dilation=conv.dilation, groups=groups,
                        bias=bias)
    with torch.no_grad():
        new.weight.copy_(weight)
        if bias:
            new.bias.copy_(conv.bias[rows] if conv.bias is not None else torch.zeros(out_ch))
    return new


class ChannelGroupedMBConv(nn.Module):
    """An eval-mode :class:`MBConvLite` with an expand conv, computed in ``groups`` slices of its
    wide channels (see the module docstring): ``[B, C_in, H, W] -> [B, C_out, H', W']`` as the
    block it replaces, up to float summation order."""

    def __init__(self, block: MBConvLite, groups: int = DEFAULT_GROUPS):
        super().__init__()
        if block.training:
            raise ValueError("ChannelGroupedMBConv folds BatchNorm: give it a block in eval mode")
        stages = list(block.block)
        if len(stages) != 3:
            raise TypeError("ChannelGroupedMBConv needs a block with a 1x1 expand conv (expand ratio > 1)")
        expand, depthwise, project = (_folded(s) for s in stages)
        hidden = depthwise.out_channels
        if groups < 1 or hidden % groups:
            raise ValueError(f"{hidden} wide channels do not split into {groups} equal groups")
        width = hidden // groups
        parts = [slice(g * width, (g + 1) * width) for g in range(groups)]
        self.expand = nn.ModuleList(_sliced(expand, p) for p in parts)
        self.depthwise = nn.ModuleList(_sliced(depthwise, p, depthwise=True) for p in parts)
        # the projection's bias once (first group), every group adds its channels' share
        self.project = nn.ModuleList(_sliced(project, slice(None), p, bias=g == 0) for g, p in enumerate(parts))
        self.use_residual = block.use_residual
        self.groups = groups

    def forward(self, x: Tensor) -> Tensor:
        out: Optional[Tensor] = None
        for expand, depthwise, project in zip(self.expand, self.depthwise, self.project):
            wide = F.relu6(depthwise(F.relu6(expand(x))))
            part = project(wide)
            out = part if out is None else out + part
        assert out is not None
        return out + x if self.use_residual else out


def _input_strides(module: nn.Module, probe: int = 64) -> List[Tuple[str, MBConvLite, int]]:
    """``(name, block, input stride)`` of every :class:`MBConvLite` that runs when ``module``
    sees a ``probe x probe`` image (found with forward pre-hooks on one small forward)."""
    found: List[Tuple[str, MBConvLite, int]] = []
    names = {id(m): n for n, m in module.named_modules()}
    hooks = []

    def record(block, args):
        found.append((names[id(block)], block, max(1, round(probe / args[0].shape[-1]))))

    for sub in module.modules():
        if isinstance(sub, MBConvLite):
            hooks.append(sub.register_forward_pre_hook(record))
    try:
        with torch.no_grad():
            param = next(module.parameters(), None)
            dtype = param.dtype if param is not None else torch.float32
            device = param.device if param is not None else "cpu"
            module(torch.zeros(1, 3, probe, probe, dtype=dtype, device=device))
    finally:
        for hook in hooks:
            hook.remove()
    return found


def group_wide_blocks(module: nn.Module, groups: int = DEFAULT_GROUPS, max_stride: int = DEFAULT_MAX_STRIDE,
                      probe: int = 64) -> Sequence[str]:
    """Replace, in place, every expanding :class:`MBConvLite` of ``module`` (an eval-mode network
    that takes ``[1, 3, H, W]`` images) whose input is at ``max_stride`` or finer by a
    :class:`ChannelGroupedMBConv`; returns the names of the blocks replaced."""
    if module.training:
        raise ValueError("group_wide_blocks is an inference rewrite: call .eval() first")
    done = []
    for name, block, stride in _input_strides(module, probe):
        if stride > max_stride or len(block.block) != 3 or block.block[1][0].out_channels % groups:
            continue
        parent_name, _, child = name.rpartition(".")
        parent = module.get_submodule(parent_name) if parent_name else module
        grouped = ChannelGroupedMBConv(block, groups)
        param = next(block.parameters())
        grouped.to(device=param.device, dtype=param.dtype)
        setattr(parent, child, grouped)
        done.append(name)
    return done
