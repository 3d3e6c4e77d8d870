"""The deployable pipeline around a fixed-size exported network, shared by every exported family.

``runner(images: list of Tensor[3, h, w] in 0..1) -> list of dicts`` (the model contract):
:meth:`ExportedRunner.preprocess` (:func:`pomona.ops.letterbox.letterbox`: the model transform's
normalisation and resize, padded to the graph's input), the network function (onnxruntime,
OpenVINO or the PyTorch network for parity), then the family's post-processing
(:meth:`ExportedRunner.postprocess`). :class:`pomona.models.export.SOLOv2Runner` and
:class:`pomona.models.yolact.export.YOLACTRunner` are its two families.
"""

from __future__ import annotations

import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn as nn
from torch import Tensor

from pomona.errors import ModelError
from pomona.models.input_size import check_image_fits
from pomona.ops.letterbox import letterbox

__all__ = ["ExportedRunner", "transform_metadata"]


def transform_metadata(model: nn.Module) -> Dict[str, Any]:
    """The model transform's settings an exported file carries: normalisation and resize rule."""
    transform = model.transform
    return {
        "image_mean": [float(v) for v in transform.image_mean],
        "image_std": [float(v) for v in transform.image_std],
        "min_size": int(transform.min_size[-1]),  # the evaluation size (the last of a multi-scale tuple)
        "max_size": int(transform.max_size),
    }


class ExportedRunner:
    """Pre-process, run a network function, post-process (see the module docstring).

    Args:
        network_fn: ``float32[1, 3, H, W]`` normalised padded image -> the graph's outputs in its
            order (arrays or tensors).
        meta: the export metadata (input size, normalisation and resize rule, the family's own).
        description: the path, for :meth:`describe` (default: PyTorch fp32).

    ``last_network_outputs`` keeps the raw outputs of the last image, ``last_timing`` the stage
    times of the last call (``preprocess_s``, ``model_s``, ``postprocess_s``; the predictor reads them).
    Subclasses set :attr:`family` and implement :meth:`export_wrapper`, :meth:`export_metadata`
    and :meth:`postprocess`.
    """

    family = "model"

    def __init__(self, network_fn: Callable[[np.ndarray], Sequence], meta: dict, description: Optional[dict] = None):
        self.network_fn = network_fn
        self.meta = meta
        self.input_size = tuple(meta["input_size"])
        self.pomona_name = meta.get("model_name") or self.family
        self.last_network_outputs: List[Tensor] = []
        self.last_timing: Dict[str, float] = {}
        self._description = dict(description or {"backend": "pytorch", "precision": "fp32"})

    # ------------------------------------------------------------------ the family's parts
    @staticmethod
    def export_wrapper(network: nn.Module) -> nn.Module:
        """The module the graph is traced from (the network's outputs as a flat tuple)."""
        raise NotImplementedError

    @staticmethod
    def export_metadata(model: nn.Module, input_size: Tuple[int, int]) -> dict:
        """The metadata an export of ``model`` at ``input_size`` stores."""
        raise NotImplementedError

    def postprocess(self, outputs: List[Tensor], resized: Tuple[int, int],
                    original_size: Tuple[int, int]) -> List[Dict[str, Tensor]]:
        """The graph's outputs for one image -> ``[one contract dict]``."""
        raise NotImplementedError

    # ------------------------------------------------------------------ shared
    def describe(self) -> dict:
        """The path this runner takes (backend, precision, the ONNX file), for result files."""
        return {**self._description, "input_size": list(self.input_size)}

    @classmethod
    def from_model(cls, model: nn.Module, input_size: Tuple[int, int]) -> "ExportedRunner":
        """The same pipeline with the PyTorch network (the reference for parity)."""
        network = cls.export_wrapper(model.network).eval()

        def run(x: np.ndarray):
            with torch.no_grad():
                return [t.numpy() for t in network(torch.from_numpy(x))]

        return cls(run, cls.export_metadata(model, input_size))

    def preprocess(self, image: Tensor) -> Tuple[np.ndarray, Tuple[int, int]]:
        """:func:`~pomona.ops.letterbox.letterbox` at the export's input size, normalisation and
        resize rule (files without a stored rule: scaled to fit)."""
        return letterbox(image, self.input_size, self.meta["image_mean"], self.meta["image_std"],
                         self.meta.get("min_size"), self.meta.get("max_size"))

    def __call__(self, images: Sequence[Tensor]) -> List[Dict[str, Tensor]]:
        results: List[Dict[str, Tensor]] = []
        timing = {"preprocess_s": 0.0, "model_s": 0.0, "postprocess_s": 0.0}
        for image in images:
            if not isinstance(image, Tensor) or image.dim() != 3 or image.shape[0] != 3:
                raise ModelError(f"expected image tensors [3, H, W], got {getattr(image, 'shape', type(image))}")
            # too thin for the resize (a 10000 x 10 image): a ModelError, not an interpolate traceback
            check_image_fits(image.shape[-2], image.shape[-1], self.meta.get("min_size", min(self.input_size)),
                             self.meta.get("max_size", max(self.input_size)))
            t0 = time.perf_counter()
            x, resized = self.preprocess(image)
            t1 = time.perf_counter()
            outs = [torch.as_tensor(np.asarray(o)) for o in self.network_fn(x)]
            t2 = time.perf_counter()
            self.last_network_outputs = outs
            results += self.postprocess(outs, resized, (int(image.shape[-2]), int(image.shape[-1])))
            for key, value in zip(timing, (t1 - t0, t2 - t1, time.perf_counter() - t2)):
                timing[key] += value
        self.last_timing = timing
        return results
