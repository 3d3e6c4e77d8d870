"""The pre-processing of fixed-size exported networks, on the resize rule of the models' transform.

The eager models resize with torchvision's ``GeneralizedRCNNTransform``: normalise, scale by
``min(min_size / shorter side, max_size / longer side)`` (output sides floored), pad the batch
with zeros at the bottom/right to a multiple of the stride. An exported graph has one fixed input
``(H, W)``; :func:`letterbox` normalises and resizes with that same transform class and pads to
that size, so a frame whose padded eager input is ``(H, W)`` reaches the graph as exactly the
tensor the eager model sees. Only a frame whose transform size does not fit inside ``(H, W)`` (e.g. a
portrait frame for a landscape export) is shrunk further to fit (:func:`fit_size`).
"""

from __future__ import annotations

import functools
from typing import Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["letterbox", "fit_size"]


def fit_size(height: int, width: int, box: Tuple[int, int]) -> Tuple[int, int]:
    """(h, w) of an ``height x width`` image scaled to fit inside ``box`` (H, W), aspect ratio kept."""
    scale = min(box[0] / height, box[1] / width)
    return min(box[0], int(round(height * scale))), min(box[1], int(round(width * scale)))


def letterbox(image: Tensor, input_size: Tuple[int, int], mean: Sequence[float], std: Sequence[float],
              min_size: Optional[float] = None, max_size: Optional[float] = None
              ) -> Tuple[np.ndarray, Tuple[int, int]]:
    """Normalise, resize, pad with zeros at the bottom/right to ``input_size`` (H, W):
    ``float[3, h, w]`` in 0..1 -> ``(float32[1, 3, H, W], (resized h, resized w))``.

    With ``min_size`` / ``max_size`` (the model transform's) normalisation and resize are that
    transform's, scaled to fit ``input_size`` instead only where its result does not; without them
    the image is scaled to fit ``input_size`` (:func:`fit_size`; files exported before the rule
    was stored).
    """
    height, width = (int(v) for v in input_size)
    resized: Optional[Tensor] = None
    if min_size is not None and max_size is not None:
        with torch.no_grad():
            image_list, _ = _model_transform(min_size, max_size, tuple(mean), tuple(std))([image.float()])
        resized = image_list.tensors[:, :, : image_list.image_sizes[0][0], : image_list.image_sizes[0][1]]
        if resized.shape[-2] > height or resized.shape[-1] > width:
            resized = None  # larger than the graph's input: scaled to fit below
    if resized is None:
        size = fit_size(int(image.shape[-2]), int(image.shape[-1]), (height, width))
        mean_t = torch.tensor(mean, dtype=torch.float32)[:, None, None]
        std_t = torch.tensor(std, dtype=torch.float32)[:, None, None]
        normalised = (image.float() - mean_t) / std_t
        resized = F.interpolate(normalised[None], size=size, mode="bilinear", align_corners=False)
    size = (int(resized.shape[-2]), int(resized.shape[-1]))
    padded = torch.zeros(1, 3, height, width)
    padded[:, :, : size[0], : size[1]] = resized
    return padded.numpy(), size


@functools.lru_cache(maxsize=8)
def _model_transform(min_size: float, max_size: float, mean: Tuple[float, ...], std: Tuple[float, ...]):
    """The models' own ``GeneralizedRCNNTransform`` at evaluation, without the stride padding."""
    from torchvision.models.detection.transform import GeneralizedRCNNTransform

    return GeneralizedRCNNTransform(min_size, max_size, list(mean), list(std), size_divisible=1).eval()
