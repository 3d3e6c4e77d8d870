"""A model as a mask source: ``uint8[H, W, 3]`` -> thresholded ``bool[N, H, W]`` masks, scores, boxes.

:func:`load_predictor` is the one place models load for prediction: a checkpoint written by
``pomona train`` (on any inference path of :mod:`pomona.inference`), ``"builtin"`` for the shipped
weights (:mod:`pomona.resources`), or an ONNX file written by
:func:`~pomona.models.export.export_onnx` (run by onnxruntime or OpenVINO).
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Any, Dict, List, Optional, Tuple, Union

import numpy as np

from pomona.data.frame import RGBDFrame
from pomona.errors import ModelError
from pomona.localize import Apple, LocalizeConfig
from pomona.pipeline.record import FrameMasks, InputFrame, make_record

__all__ = ["Predictor", "load_predictor", "BUILTIN"]

PathLike = Union[str, "os.PathLike[str]"]
#: the ``--model`` value that selects the built-in weights (also the default)
BUILTIN = "builtin"


def load_predictor(checkpoint: PathLike = BUILTIN, device: str = "cpu", input_size: Optional[Tuple[int, int]] = None,
                   **kwargs: Any) -> "Predictor":
    """A :class:`Predictor` for ``checkpoint``: a ``pomona train`` checkpoint, :data:`BUILTIN`
    (the shipped weights, see :func:`pomona.resources.builtin_model_path`) or a ``.onnx`` file
    written by :func:`~pomona.models.export.export_onnx`.

    ``score_threshold=None`` (or absent) takes the threshold stored with the weights (chosen on
    validation data, e.g. by ``scripts/make_demo_model.py``), else 0.5. ``inference`` (an
    :class:`~pomona.inference.InferenceConfig`; default: the fast CPU path) says how the model
    runs; pass :data:`pomona.inference.REFERENCE` for plain fp32 eager; for an ONNX file only
    its ``backend`` (``onnxruntime``, the default for ONNX, or ``openvino``) and ``precision``
    count. ``input_size`` ``(min_size, max_size)`` runs the model at another input size than the
    one it was trained at (see :mod:`pomona.engine.input_size`); ``predictor.input_size`` says
    which size it runs at. An ONNX graph has its input size fixed at export.
    """
    if os.fspath(checkpoint) == BUILTIN:
        from pomona.resources import builtin_model_path

        checkpoint = builtin_model_path()
    if os.fspath(checkpoint).lower().endswith(".onnx"):
        return _onnx_predictor(checkpoint, device, input_size, kwargs)
    from pomona.engine.checkpoint import load_checkpoint, model_from_checkpoint
    from pomona.engine.input_size import set_input_size

    data = load_checkpoint(checkpoint)
    if kwargs.get("score_threshold") is None:
        kwargs["score_threshold"] = float(data.get("score_threshold", 0.5))
    model = model_from_checkpoint(data, checkpoint, device=device, eval_mode=True)
    if input_size is not None:
        set_input_size(model, *input_size)
    if kwargs.get("input_size_source") is None:
        kwargs["input_size_source"] = "input_size" if input_size is not None else "the checkpoint"
    kwargs.setdefault("model_name", getattr(model, "pomona_name", None) or type(model).__name__)
    if "inference" not in kwargs:
        from pomona.inference import InferenceConfig

        kwargs["inference"] = InferenceConfig()
    return Predictor(model, device=device, **kwargs)


def _onnx_predictor(path: PathLike, device: str, input_size: Optional[Tuple[int, int]], kwargs: Dict[str, Any]):
    from pomona.errors import ConfigError
    from pomona.models.export import ONNX_BACKENDS, load_onnx_runner

    if input_size is not None:
        raise ConfigError("an ONNX graph runs at the input size it was exported at; drop --input-size", path)
    inference = kwargs.pop("inference", None)
    backend = getattr(inference, "backend", "eager")
    backend = "onnxruntime" if backend == "eager" else backend
    if backend not in ONNX_BACKENDS:
        raise ConfigError(f"an ONNX file runs on {' or '.join(ONNX_BACKENDS)}, not {backend}", "--backend")
    precision = inference.resolved_precision("cpu") if inference is not None else "fp32"
    model = load_onnx_runner(path, backend=backend, precision="fp32" if backend == "onnxruntime" else precision)
    if kwargs.get("score_threshold") is None:
        kwargs["score_threshold"] = float(model.meta.get("score_threshold", 0.5))
    kwargs.setdefault("model_name", model.pomona_name)
    kwargs["input_size_source"] = "the ONNX export"
    predictor = Predictor(model, device="cpu", **kwargs)
    predictor.inference = model.describe()
    return predictor


class Predictor:
    """Runs a model that follows the detection contract; the model mask source of the pipeline.

    Args:
        model: ``model(list[Tensor[3, H, W]]) -> list[dict]`` in eval mode, each dict with
            ``scores float[N]`` and ``masks float[N, 1, H, W]`` in 0..1 (an ``nn.Module`` or any callable).
        device: where images are sent.
        score_threshold: detections below it are dropped before localization.
        mask_threshold: soft masks are binarised above it (as :func:`pomona.engine.evaluate.evaluate` does).
        localize_config: :class:`LocalizeConfig` (default: robust) of :meth:`predict_frame`.
        model_name: written into the JSON.
        input_size_source: where the model's input size came from, for :attr:`input_size`.
        inference: an :class:`~pomona.inference.InferenceConfig`: run the model on that path
            (:func:`~pomona.inference.prepare_inference`, with ``score_floor`` = ``score_threshold``
            so discarded detections are never pasted back); None: call ``model`` as given.

    The model's ``boxes`` (when it gives them) are passed to :func:`localize` to narrow the
    search for each mask; mask models' boxes contain their masks.
    """

    def __init__(
        self,
        model: Any,
        device: str = "cpu",
        score_threshold: float = 0.5,
        mask_threshold: float = 0.5,
        localize_config: Optional[LocalizeConfig] = None,
        model_name: Optional[str] = None,
        inference: Optional[Any] = None,
        input_size_source: Optional[str] = None,
    ):
        from pomona.engine.input_size import input_size_of

        self.device = device
        self.score_threshold = float(score_threshold)
        self.inference: Optional[Dict[str, Any]] = None
        if inference is not None:
            from pomona.inference import prepare_inference

            model_name = model_name or getattr(model, "pomona_name", None)
            model = prepare_inference(model, dataclasses.replace(inference, score_floor=self.score_threshold), device)
            self.inference = model.describe()
        self.model = model
        size = input_size_of(model)  # of the model that runs (a prepared copy has its own transform)
        self.input_size: Optional[Dict[str, Any]] = None if size is None else {**size, "source": input_size_source}
        self.mask_threshold = float(mask_threshold)
        self.localize_config = localize_config or LocalizeConfig()
        self.model_name = model_name or getattr(model, "pomona_name", None) or type(model).__name__

    @property
    def name(self) -> str:
        """The ``model`` entry of the records (the registry name)."""
        return self.model_name

    def segment(self, rgb: np.ndarray, source: Any = None) -> Tuple[np.ndarray, np.ndarray, Dict[str, float]]:
        """``uint8[H, W, 3]`` -> (``bool[N, H, W]`` masks, ``float32[N]`` scores, timings in ms).

        Model time is measured around the forward pass alone (synchronised on CUDA);
        post-processing covers thresholding and the copy back to numpy.

        Raises:
            ModelError: naming ``source`` (the image file or frame), for an image the model cannot
                take: not ``H x W x 3``, or so thin that a side would keep fewer than
                :data:`~pomona.engine.input_size.MIN_RESIZED_SIDE` px at the model's input size.
        """
        found = self.frame_masks(rgb, source)
        return found.masks, found.scores, found.timings_ms

    def frame_masks(self, rgb: np.ndarray, source: Any = None) -> FrameMasks:
        """``uint8[H, W, 3]`` -> :class:`~pomona.pipeline.FrameMasks` (masks, scores, boxes, labels, timings)."""
        import torch

        self._check_image(rgb, source)
        image = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).to(self.device).float().div_(255.0)
        if hasattr(self.model, "eval"):
            self.model.eval()
        start = time.perf_counter()
        with torch.inference_mode():
            outputs = self.model([image])
        if str(self.device).startswith("cuda"):
            torch.cuda.synchronize()
        model_ms = (time.perf_counter() - start) * 1e3
        start = time.perf_counter()
        found = self._postprocess(outputs, rgb.shape[:2])
        post_ms = (time.perf_counter() - start) * 1e3
        inner = getattr(self.model, "last_timing", None)
        if inner:  # a prepared model times its own stages
            pre_ms = inner.get("preprocess_s", 0.0) * 1e3
            inner_post = inner.get("postprocess_s", 0.0) * 1e3
            found.timings_ms = {"preprocess": pre_ms, "model": max(model_ms - pre_ms - inner_post, 0.0),
                                "postprocess": post_ms + inner_post}
        else:
            found.timings_ms = {"preprocess": 0.0, "model": model_ms, "postprocess": post_ms}
        return found

    def masks_of(self, item: InputFrame) -> FrameMasks:
        """The :class:`~pomona.pipeline.MaskSource` interface: the model on ``item.frame``."""
        return self.frame_masks(item.frame.rgb, item.source or item.frame.frame_id)

    def _check_image(self, rgb: Any, source: Any) -> None:
        shape = getattr(rgb, "shape", None)
        if shape is None or len(shape) != 3 or shape[2] != 3:
            raise ModelError(f"expected an RGB image of shape (H, W, 3), got {shape}", source)
        if self.input_size is not None:
            from pomona.engine.input_size import check_image_fits

            check_image_fits(shape[0], shape[1], self.input_size["min_size"], self.input_size["max_size"], source)
        elif shape[0] < 1 or shape[1] < 1:
            raise ModelError(f"the image is {shape[1]}x{shape[0]} px: it has no pixels", source)

    def _postprocess(self, outputs: Any, size: Tuple[int, int]) -> FrameMasks:
        if not isinstance(outputs, (list, tuple)) or len(outputs) != 1 or not isinstance(outputs[0], dict):
            raise ModelError(f"model {self.model_name} must return a list with one dict per image in eval mode")
        out = outputs[0]
        if "masks" not in out:
            raise ModelError(f"model {self.model_name} gives no masks; localization needs an instance-mask model")
        scores = out["scores"].detach().float().cpu().numpy().reshape(-1)
        keep = np.flatnonzero(scores >= self.score_threshold)
        soft = out["masks"]
        if soft.ndim == 4:
            soft = soft[:, 0]
        found = FrameMasks(np.zeros((0,) + tuple(size), bool), np.zeros((0,), np.float32), None,
                           np.zeros((0,), np.int64), name=self.model_name, inference=self.inference)
        if len(keep) == 0:
            return found
        kept = soft[keep]
        # binarised as evaluation does (strictly above the threshold), so predict's COCO output
        # scores what `pomona val` scores
        found.masks = (kept if kept.dtype == bool else kept.float() > self.mask_threshold).cpu().numpy()
        found.scores = scores[keep].astype(np.float32)
        # boxes of mask models contain their masks (SOLOv2: computed from them; Mask R-CNN: masks
        # pasted inside); localize uses them to skip scanning each full-frame mask
        if "boxes" in out:
            found.boxes = out["boxes"].detach().float().cpu().numpy().reshape(-1, 4)[keep]
        if "labels" in out:
            found.labels = out["labels"].detach().cpu().numpy().astype(np.int64).reshape(-1)[keep]
        else:
            found.labels = np.ones(len(keep), np.int64)
        return found

    def predict_frame(self, frame: RGBDFrame, source: Any = None) -> Tuple[Dict[str, Any], List[Apple], np.ndarray]:
        """One frame -> (JSON-ready record in schema ``pomona.picking/1``, apples, ``bool[N, H, W]`` masks).

        The same step as :meth:`Pipeline.process <pomona.pipeline.Pipeline.process>` with this
        predictor and its ``localize_config``. ``source`` (default: the frame id) names the frame
        in errors, e.g. an image the model cannot take (see :meth:`segment`)."""
        item = InputFrame(frame, "" if source is None else os.fspath(source))
        found = self.frame_masks(frame.rgb, frame.frame_id if source is None else source)
        record = make_record(item, found, self.localize_config)
        return record.data, record.apples, record.masks
