"""Letterbox pre-processing for fixed-size exported networks: normalise, fit, pad."""

from __future__ import annotations

from typing import Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["letterbox"]


def letterbox(image: Tensor, input_size: Tuple[int, int], mean: Sequence[float], std: Sequence[float]
              ) -> Tuple[np.ndarray, Tuple[int, int]]:
    """Normalise, resize to fit ``input_size`` (H, W) keeping the aspect ratio, pad with zeros at the
    bottom/right: ``float[3, h, w]`` in 0..1 -> ``(float32[1, 3, H, W], (resized h, resized w))``."""
    height, width = input_size
    mean_t = torch.tensor(mean, dtype=torch.float32)[:, None, None]
    std_t = torch.tensor(std, dtype=torch.float32)[:, None, None]
    image = (image.float() - mean_t) / std_t
    scale = min(height / image.shape[-2], width / image.shape[-1])
    size = (min(height, int(round(image.shape[-2] * scale))), min(width, int(round(image.shape[-1] * scale))))
    resized = F.interpolate(image[None], size=size, mode="bilinear", align_corners=False)
    padded = torch.zeros(1, 3, height, width)
    padded[:, :, : size[0], : size[1]] = resized
    return padded.numpy(), size
