"""Fold inference-mode BatchNorm into the convolution before it."""

from __future__ import annotations

import torch
import torch.nn as nn
from torch import Tensor
from torch.nn.utils.fusion import fuse_conv_bn_eval

__all__ = ["fuse_conv_bn", "fuse_conv_activation", "FusedConvAct"]


def _fusable(conv: nn.Module, bn: nn.Module) -> bool:
    return (isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d) and bn.track_running_stats
            and conv.out_channels == bn.num_features)


def fuse_conv_bn(module: nn.Module) -> int:
    """Fuse every ``Conv2d`` directly followed by a ``BatchNorm2d``, in place; returns how many.

    Finds the pairs torchvision's trunks use: consecutive children of an ``nn.Sequential``
    (``Conv2dNormActivation``, MobileNet / EfficientNet blocks, ResNet downsample) and
    ``convN`` / ``bnN`` attribute pairs (ResNet blocks, whose forward calls them in order). The
    BatchNorm becomes ``nn.Identity``. ``module`` must be in eval mode (running statistics are
    folded); GroupNorm, which normalises with per-image statistics, cannot be folded and is left.
    """
    if module.training:
        raise ValueError("fuse_conv_bn needs a module in eval mode (call .eval() first)")
    fused = 0
    for child in module.modules():
        if isinstance(child, nn.Sequential):
            names = list(child._modules)
            for first, second in zip(names, names[1:]):
                conv, bn = child._modules[first], child._modules[second]
                if _fusable(conv, bn):
                    child._modules[first] = fuse_conv_bn_eval(conv, bn)
                    child._modules[second] = nn.Identity()
                    fused += 1
        for index in range(1, 10):
            conv, bn = getattr(child, f"conv{index}", None), getattr(child, f"bn{index}", None)
            if conv is None and bn is None:
                if index > 1:
                    break
                continue
            if _fusable(conv, bn):
                setattr(child, f"conv{index}", fuse_conv_bn_eval(conv, bn))
                setattr(child, f"bn{index}", nn.Identity())
                fused += 1
    return fused


# ---------------------------------------------------------------------------- conv + activation
#: activation module -> (oneDNN post-op name, scalars) of torch.ops.mkldnn._convolution_pointwise
_ONEDNN_UNARY = {nn.ReLU: ("relu", []), nn.ReLU6: ("hardtanh", [0.0, 6.0]), nn.SiLU: ("swish", []),
                 nn.Hardswish: ("hardswish", [])}


def _onednn_pointwise():
    if not torch.backends.mkldnn.is_available():
        return None
    try:
        return torch.ops.mkldnn._convolution_pointwise
    except (AttributeError, RuntimeError):
        return None


class FusedConvAct(nn.Module):
    """``act(conv(x))`` as one oneDNN convolution with the activation as a post-op.

    Uses ``torch.ops.mkldnn._convolution_pointwise`` (the kernel inductor emits for the same
    fusion; private, so its absence or a failure falls back to the two modules, once and for
    good). Only CPU tensors whose dtype matches the weight take the fused kernel. Exact for
    ReLU / ReLU6; SiLU / Hardswish are computed before rounding to bf16 (within 1 bf16 ulp).
    ``Conv2dSame`` (TF "SAME" padding) keeps its per-input padding.
    """

    def __init__(self, conv: nn.Conv2d, act: nn.Module):
        super().__init__()
        self.conv = conv
        self.act = act
        self.attr, self.scalars = _ONEDNN_UNARY[type(act)]
        self._kernel = _onednn_pointwise()

    def forward(self, x: Tensor) -> Tensor:
        conv = self.conv
        if self._kernel is None or x.device.type != "cpu" or x.dtype != conv.weight.dtype or x.dim() != 4:
            return self.act(conv(x))
        padding, inp = list(conv.padding), x
        if type(conv).forward is not nn.Conv2d.forward:  # e.g. Conv2dSame: pads in its forward
            pad = getattr(conv, "pad_input", None)
            if pad is None:
                return self.act(conv(x))
            inp, padding = pad(x), [0, 0]
        try:
            return self._kernel(inp, conv.weight, conv.bias, padding, list(conv.stride), list(conv.dilation),
                                conv.groups, self.attr, self.scalars, "")
        except RuntimeError:
            self._kernel = None  # the fallback gets the unpadded input: Conv2dSame pads it itself
            return self.act(conv(x))


def fuse_conv_activation(module: nn.Module) -> int:
    """Replace every ``Conv2d`` followed in an ``nn.Sequential`` by ReLU / ReLU6 / SiLU / Hardswish
    (``nn.Identity`` in between, as :func:`fuse_conv_bn` leaves it) with :class:`FusedConvAct`, in place.

    Returns how many; 0 where oneDNN's fused kernel is not available.
    """
    if _onednn_pointwise() is None:
        return 0
    fused = 0
    for child in list(module.modules()):
        if not isinstance(child, nn.Sequential):
            continue
        names = list(child._modules)
        for i, name in enumerate(names):
            conv = child._modules[name]
            if not isinstance(conv, nn.Conv2d) or conv.padding_mode != "zeros" or isinstance(conv.padding, str):
                continue
            j = i + 1
            while j < len(names) and isinstance(child._modules[names[j]], nn.Identity):
                j += 1
            if j < len(names) and type(child._modules[names[j]]) in _ONEDNN_UNARY:
                act = child._modules[names[j]]
                child._modules[name] = FusedConvAct(conv, act)
                child._modules[names[j]] = nn.Identity()
                fused += 1
    return fused
