"""Wide inverted-residual blocks computed a few channels at a time, for inference.

An MBConv block widens its input six times (1x1 expand), filters every channel on its own (kxk
depthwise) and narrows it again (1x1 project). Near the input that wide tensor is the largest of
the whole network: EfficientNet-Lite0's first stage-2 block holds 96 channels at half resolution,
86 MB in fp32 at 1280x720, where YOLOv8n-seg's largest tensor is 14 MB. Expand, ReLU6 and
depthwise act on each channel separately, and the projection is a sum over channels, so

    project(dw(expand(x))) = bias + sum_g W_project[:, g] @ dw_g(expand_g(x))

for any split of the wide channels into groups ``g``: the same numbers up to float summation
order, with only one group's slice of the wide tensor alive at a time. Exported runtimes
(OpenVINO, onnxruntime) then plan a smaller activation arena, and eager PyTorch allocates less.

The FLOPs are the same, in a few more, smaller convs, and what that does to the time depends on
the size and, in eager PyTorch, on the allocator. Measured on the slim edge model (2-core AVX-512
CPU, ``benchmarks/bench_inference_paths.py``): eager bf16 in a fresh process at 640x480 29 instead
of 42 ms and at 1280x720 58 instead of 119, but at 320x240 13.4 instead of 11.2; OpenVINO at
1280x720 about 4 % faster, at 640x480 and 320x240 3-6 % slower. The eager gain is glibc's: it
serves a tensor of many MB with a fresh mmap, which the kernel faults in and zeroes again on
every forward, while the groups' slices are reused from the heap. With glibc's mmap threshold
raised (``MALLOC_MMAP_THRESHOLD_``), or in a process whose threshold has already grown, the two
are within a few per cent at 640x480. So a grouped block computes in groups only
where its wide tensor reaches ``min_bytes`` and otherwise runs its original convs, which it
keeps; a traced or exported graph holds the branch its input size takes.
:data:`EAGER_MIN_BYTES` (8 MB) and :data:`EXPORTED_MIN_BYTES` (32 MB, the fp32 size an export
sees) are the thresholds pomona's runner uses.

:func:`group_wide_blocks` applies this in place to the blocks whose wide tensor is at 1/4 of the
input resolution or finer, where it matters. It is an inference rewrite: BatchNorm is folded
(running statistics), so the module must be in eval mode and is not meant for training.
"""

from __future__ import annotations

from typing import List, Optional, Sequence, Tuple

import torch
import torch.nn as nn
from torch import Tensor
from torch.nn.utils.fusion import fuse_conv_bn_eval

from pomona.models.efficientnet_lite import Conv2dSame, MBConvLite

__all__ = ["ChannelGroupedMBConv", "group_wide_blocks", "DEFAULT_GROUPS", "DEFAULT_MAX_STRIDE", "EAGER_MIN_BYTES",
           "EXPORTED_MIN_BYTES"]

#: channel groups of a rewritten block (Lite0: 96 -> 4 x 24 and 144 -> 4 x 36 wide channels)
DEFAULT_GROUPS = 4
#: blocks whose input is at this stride of the network input or finer are rewritten
DEFAULT_MAX_STRIDE = 4
#: wide-tensor size from which eager PyTorch on a CPU computes a grouped block in groups
EAGER_MIN_BYTES = 8 * 2**20
#: the same for exported graphs (OpenVINO, onnxruntime), in the fp32 bytes the export sees
EXPORTED_MIN_BYTES = 32 * 2**20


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
    block it replaces, up to float summation order. Inputs whose wide tensor would take fewer than
    ``min_bytes`` run the block's own convs (kept as ``whole``): the same numbers, in fewer ops."""

    def __init__(self, block: MBConvLite, groups: int = DEFAULT_GROUPS, min_bytes: int = 0):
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
        # conv -> ReLU6 pairs in nn.Sequential, as the block has them: eager inference fuses them again
        # (pomona.inference.fusion.fuse_conv_activation)
        self.expand = nn.ModuleList(nn.Sequential(_sliced(expand, p), nn.ReLU6(inplace=True)) for p in parts)
        self.depthwise = nn.ModuleList(nn.Sequential(_sliced(depthwise, p, depthwise=True), nn.ReLU6(inplace=True))
                                       for p in parts)
        # the projection's bias once (first group), every group adds its channels' share
        self.project = nn.ModuleList(_sliced(project, slice(None), p, bias=g == 0) for g, p in enumerate(parts))
        self.use_residual = block.use_residual
        self.groups = groups
        self.hidden = hidden
        self.min_bytes = min_bytes
        self.whole = block

    def wide_bytes(self, x: Tensor) -> int:
        """The size of the wide tensor (the 1x1 expand conv's output) for input ``x``."""
        return x.shape[0] * self.hidden * x.shape[-2] * x.shape[-1] * x.element_size()

    def forward(self, x: Tensor) -> Tensor:
        if self.min_bytes and self.wide_bytes(x) < self.min_bytes:
            return self.whole(x)
        out: Optional[Tensor] = None
        for expand, depthwise, project in zip(self.expand, self.depthwise, self.project):
            part = project(depthwise(expand(x))).float()  # (the partial sums add up in fp32: a bf16 sum
            out = part if out is None else out.add_(part)  # of 4 rounded parts loses too much)
        assert out is not None
        out = out.to(x.dtype)
        return out + x if self.use_residual else out


def _input_strides(module: nn.Module, probe: int = 64) -> List[Tuple[str, MBConvLite, int]]:
    """``(name, block, input stride)`` of every :class:`MBConvLite` that runs when ``module``
    sees a ``probe x probe`` image (found with forward pre-hooks on one small forward)."""
    found: List[Tuple[str, MBConvLite, int]] = []
    names = {id(m): n for n, m in module.named_modules()}
    hooks = []

    def record(block, args):
        found.append((names[id(block)], block, max(1, round(probe / args[0].shape[-1]))))

    inside = {id(m) for g in module.modules() if isinstance(g, ChannelGroupedMBConv) for m in g.whole.modules()}
    for sub in module.modules():
        if isinstance(sub, MBConvLite) and id(sub) not in inside:  # (not the blocks grouped ones keep)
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
                      probe: int = 64, min_bytes: int = EXPORTED_MIN_BYTES) -> Sequence[str]:
    """Replace, in place, every expanding :class:`MBConvLite` of ``module`` (an eval-mode network
    that takes ``[1, 3, H, W]`` images) whose input is at ``max_stride`` or finer by a
    :class:`ChannelGroupedMBConv` that computes in groups where its wide tensor reaches
    ``min_bytes``; returns the names of the blocks replaced. Blocks already fused for eager
    inference (no plain conv left) are not replaced."""
    if module.training:
        raise ValueError("group_wide_blocks is an inference rewrite: call .eval() first")
    done = []
    for name, block, stride in _input_strides(module, probe):
        plain = len(block.block) == 3 and all(isinstance(stage[0], nn.Conv2d) for stage in block.block)
        if stride > max_stride or not plain or block.block[1][0].out_channels % groups:
            continue
        parent_name, _, child = name.rpartition(".")
        parent = module.get_submodule(parent_name) if parent_name else module
        grouped = ChannelGroupedMBConv(block, groups, min_bytes)
        param = next(block.parameters())
        grouped.to(device=param.device, dtype=param.dtype)
        setattr(parent, child, grouped)
        done.append(name)
    return done
