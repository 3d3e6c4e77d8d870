"""Fold inference-mode BatchNorm into the convolution before it."""

from __future__ import annotations

import torch.nn as nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

__all__ = ["fuse_conv_bn"]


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
