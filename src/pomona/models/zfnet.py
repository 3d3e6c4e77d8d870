"""ZFNet (Zeiler & Fergus, 2014) convolutional trunk as used by py-faster-rcnn.

Five conv layers, two max-pools and two Caffe "within channel" LRN layers::

    conv1 96 7x7/2 pad 3 -> ReLU -> LRN -> max 3x3/2 pad 1
    conv2 256 5x5/2 pad 2 -> ReLU -> LRN -> max 3x3/2 pad 1
    conv3 384 3x3 -> ReLU, conv4 384 3x3 -> ReLU, conv5 256 3x3 -> ReLU

giving one feature map with 256 channels at stride 16 (the network's own pool5 and
fully connected layers are replaced by RoI pooling and the detector's box head).

Caffe rounds pooling output sizes up; here PyTorch's floor rounding is kept so that the
stride is exactly 16 for inputs padded to a multiple of 32 (torchvision's transform pads to
32), which is what RoI pooling's fixed ``spatial_scale = 1/16`` assumes.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = ["WithinChannelLRN", "ZFNetFeatures"]


class WithinChannelLRN(nn.Module):
    """Caffe's LRN with ``norm_region: WITHIN_CHANNEL``.

    ``y = x / (1 + alpha * mean_{n x n}(x^2)) ** beta``, where the mean runs over the
    ``n x n`` spatial window of the same channel, zero padded and divided by ``n^2`` (Caffe
    computes it as average pooling of the squares). ``torch.nn.LocalResponseNorm``
    normalises across channels instead, which is a different layer.

    Args:
        size: window side ``n`` (odd).
        alpha: scale of the local mean of squares.
        beta: exponent.
    """

    def __init__(self, size: int = 3, alpha: float = 5e-5, beta: float = 0.75):
        super().__init__()
        if size < 1 or size % 2 == 0:
            raise ValueError(f"LRN window size must be a positive odd number, got {size}")
        self.size = size
        self.alpha = alpha
        self.beta = beta

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: [B, C, H, W] -> [B, C, H, W]."""
        mean_sq = F.avg_pool2d(x * x, self.size, stride=1, padding=self.size // 2, count_include_pad=True)
        return x / (1.0 + self.alpha * mean_sq).pow(self.beta)

    def extra_repr(self) -> str:
        return f"size={self.size}, alpha={self.alpha}, beta={self.beta}"


class ZFNetFeatures(nn.Module):
    """The five ZFNet conv layers; ``forward`` maps [B, 3, H, W] -> [B, 256, H/16, W/16].

    Parameter names follow the Caffe layer names (``conv1.weight`` ... ``conv5.bias``), so a
    converted ``ZF.v2.caffemodel`` state dict loads directly.
    """

    out_channels: int = 256
    stride: int = 16

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 96, kernel_size=7, stride=2, padding=3)
        self.norm1 = WithinChannelLRN(3, 5e-5, 0.75)
        self.pool1 = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.conv2 = nn.Conv2d(96, 256, kernel_size=5, stride=2, padding=2)
        self.norm2 = WithinChannelLRN(3, 5e-5, 0.75)
        self.pool2 = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.conv3 = nn.Conv2d(256, 384, kernel_size=3, padding=1)
        self.conv4 = nn.Conv2d(384, 384, kernel_size=3, padding=1)
        self.conv5 = nn.Conv2d(384, 256, kernel_size=3, padding=1)
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                # Same initialisation torchvision uses for VGG (no BatchNorm here either).
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
                nn.init.zeros_(module.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.pool1(self.norm1(F.relu(self.conv1(x))))
        x = self.pool2(self.norm2(F.relu(self.conv2(x))))
        x = F.relu(self.conv3(x))
        x = F.relu(self.conv4(x))
        return F.relu(self.conv5(x))
