"""ONNX export of YOLACT's network at a fixed input size, and the runner that finishes the job.

The graph holds only :class:`~.network.YOLACTNetwork` (the semantic head, a training-only
output, is left out): a normalised, padded image ``[1, 3, H, W]`` in, ``cls_logits [1, A, C + 1]``,
``box_deltas [1, A, 4]``, ``coefficients [1, A, K]`` and ``prototypes [1, K, H/4, W/4]`` out.
Anchors depend only on the input size and are rebuilt from the metadata; box decoding, Fast NMS,
mask assembly and pasting back run in :class:`YOLACTRunner`, identically for onnxruntime and
PyTorch. :func:`pomona.models.export.export_onnx` and ``load_onnx_runner`` call these for YOLACT
models and files (metadata ``family: yolact``).
"""

from __future__ import annotations

import dataclasses
import io
import os
import warnings
from typing import Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
import torch.nn as nn
from torch import Tensor
from torchvision.models.detection._utils import BoxCoder

from pomona.errors import ModelError
from pomona.models.yolact.anchors import YOLACTAnchors
from pomona.models.yolact.model import BOX_CODER_WEIGHTS
from pomona.models.yolact.postprocess import PostprocessConfig, predict_batch
from pomona.models.runner import ExportedRunner, transform_metadata

__all__ = ["OUTPUT_NAMES", "NetworkForExport", "export_metadata", "onnx_bytes", "YOLACTRunner"]

PathLike = Union[str, "os.PathLike[str]"]
OUTPUT_NAMES = ["cls_logits", "box_deltas", "coefficients", "prototypes"]


class NetworkForExport(nn.Module):
    """The network's inference outputs as a tuple of four tensors (no semantic logits)."""

    def __init__(self, network: nn.Module):
        super().__init__()
        self.network = network

    def forward(self, images: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        out = self.network(images)
        return out.cls_logits, out.box_deltas, out.coefficients, out.prototypes


def export_metadata(model: nn.Module, input_size: Tuple[int, int]) -> dict:
    """What :class:`YOLACTRunner` needs besides the graph: sizes, normalisation, anchors, thresholds."""
    height, width = (int(v) for v in input_size)
    divisor = model.network.size_divisibility
    if height % divisor or width % divisor:
        raise ModelError(f"export input size {height}x{width} must be a multiple of {divisor}")
    return {
        "family": "yolact",
        "input_size": [height, width],
        **transform_metadata(model),
        "strides": list(model.anchors.strides),
        "anchor_sizes": list(model.anchors.sizes),
        "aspect_ratios": list(model.anchors.aspect_ratios),
        "grid_sizes": [list(g) for g in model.network.neck.grid_sizes((height, width))],
        "proto_stride": int(model.network.proto_stride),
        "num_classes": int(model.num_classes),
        "test_cfg": dataclasses.asdict(model.test_cfg),
        "model_name": getattr(model, "pomona_name", None),
    }


def onnx_bytes(model: nn.Module, input_size: Tuple[int, int], opset_version: int = 17) -> bytes:
    """The network traced at ``input_size`` (H, W) as ONNX bytes (TorchScript-based exporter)."""
    wrapper = NetworkForExport(model.network).eval()
    buffer = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer notes on shapes that are constant at a fixed size
        torch.onnx.export(wrapper, (torch.zeros(1, 3, *input_size),), buffer, input_names=["images"],
                          output_names=OUTPUT_NAMES, opset_version=opset_version, dynamo=False)
    return buffer.getvalue()


class YOLACTRunner(ExportedRunner):
    """The deployable YOLACT pipeline (:class:`~pomona.models.runner.ExportedRunner`, as
    :class:`pomona.models.export.SOLOv2Runner`): box decoding, Fast NMS, mask assembly and pasting
    back after the graph.

    Args:
        network_fn: ``float32[1, 3, H, W]`` normalised padded image -> the four outputs in
            :data:`OUTPUT_NAMES` order (arrays or tensors).
        meta: :func:`export_metadata`.
        description: the path, for :meth:`describe` (default: PyTorch fp32).
    """

    family = "yolact"

    def __init__(self, network_fn: Callable[[np.ndarray], Sequence], meta: dict,
                 description: Optional[dict] = None):
        super().__init__(network_fn, meta, description)
        self.test_cfg = PostprocessConfig(**meta["test_cfg"])
        anchors = YOLACTAnchors(meta["strides"], meta["anchor_sizes"], meta["aspect_ratios"])
        self.anchors = anchors([tuple(g) for g in meta["grid_sizes"]])
        self.box_coder = BoxCoder(BOX_CODER_WEIGHTS)

    export_wrapper = staticmethod(NetworkForExport)

    @staticmethod
    def export_metadata(model: nn.Module, input_size: Tuple[int, int]) -> dict:
        return export_metadata(model, input_size)

    def postprocess(self, outputs: List[Tensor], resized: Tuple[int, int],
                    original_size: Tuple[int, int]) -> List[Dict[str, Tensor]]:
        return predict_batch(*outputs, self.anchors, box_coder=self.box_coder, proto_stride=self.meta["proto_stride"],
                             image_sizes=[resized], original_sizes=[original_size], cfg=self.test_cfg)
