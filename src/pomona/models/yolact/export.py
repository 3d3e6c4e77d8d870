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
import time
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
from pomona.ops.letterbox import letterbox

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
    transform = model.transform
    return {
        "family": "yolact",
        "input_size": [height, width],
        "image_mean": [float(v) for v in transform.image_mean],
        "image_std": [float(v) for v in transform.image_std],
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


class YOLACTRunner:
    """Pre-process, run a network function, post-process: the deployable YOLACT pipeline
    (the interface of :class:`pomona.models.export.SOLOv2Runner`).

    Args:
        network_fn: ``float32[1, 3, H, W]`` normalised padded image -> the four outputs in
            :data:`OUTPUT_NAMES` order (arrays or tensors).
        meta: :func:`export_metadata`.
        description: the path, for :meth:`describe` (default: PyTorch fp32).

    ``runner(images: list of Tensor[3, h, w] in 0..1) -> list of dicts`` (the model contract).
    ``runner.last_network_outputs`` keeps the raw outputs of the last image, ``last_timing`` the
    stage times of the last call.
    """

    def __init__(self, network_fn: Callable[[np.ndarray], Sequence], meta: dict,
                 description: Optional[dict] = None):
        self.network_fn = network_fn
        self.meta = meta
        self.input_size = tuple(meta["input_size"])
        self.test_cfg = PostprocessConfig(**meta["test_cfg"])
        anchors = YOLACTAnchors(meta["strides"], meta["anchor_sizes"], meta["aspect_ratios"])
        self.anchors = anchors([tuple(g) for g in meta["grid_sizes"]])
        self.box_coder = BoxCoder(BOX_CODER_WEIGHTS)
        self.pomona_name = meta.get("model_name") or "yolact"
        self.last_network_outputs: List[Tensor] = []
        self.last_timing: Dict[str, float] = {}
        self._description = dict(description or {"backend": "pytorch", "precision": "fp32"})

    def describe(self) -> dict:
        """The path this runner takes (backend, precision, the ONNX file), for result files."""
        return {**self._description, "input_size": list(self.input_size)}

    @classmethod
    def from_model(cls, model: nn.Module, input_size: Tuple[int, int]) -> "YOLACTRunner":
        """The same pipeline with the PyTorch network (the reference for parity)."""
        network = NetworkForExport(model.network).eval()

        def run(x: np.ndarray):
            with torch.no_grad():
                return [t.numpy() for t in network(torch.from_numpy(x))]

        return cls(run, export_metadata(model, input_size))

    def __call__(self, images: Sequence[Tensor]) -> List[Dict[str, Tensor]]:
        results = []
        timing = {"preprocess_s": 0.0, "model_s": 0.0, "postprocess_s": 0.0}
        for image in images:
            if not isinstance(image, Tensor) or image.dim() != 3 or image.shape[0] != 3:
                raise ModelError(f"expected image tensors [3, H, W], got {getattr(image, 'shape', type(image))}")
            t0 = time.perf_counter()
            x, resized = letterbox(image, self.input_size, self.meta["image_mean"], self.meta["image_std"])
            t1 = time.perf_counter()
            outs = [torch.as_tensor(np.asarray(o)) for o in self.network_fn(x)]
            t2 = time.perf_counter()
            self.last_network_outputs = outs
            results += predict_batch(*outs, self.anchors, box_coder=self.box_coder,
                                     proto_stride=self.meta["proto_stride"], image_sizes=[resized],
                                     original_sizes=[tuple(image.shape[-2:])], cfg=self.test_cfg)
            for key, value in zip(timing, (t1 - t0, t2 - t1, time.perf_counter() - t2)):
                timing[key] += value
        self.last_timing = timing
        return results
