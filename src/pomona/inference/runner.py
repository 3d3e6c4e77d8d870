"""Models prepared for inference along an :class:`InferenceConfig` path, timing each stage.

``prepare_inference(model, config)`` returns a module with the detection contract
(``forward(list[Tensor[3, H, W]] in 0..1) -> list[dict]``) that leaves ``model`` untouched:

* SOLOv2 (:class:`SOLOv2Inference`): the network is copied, BatchNorm and activations fused into
  convs, rewritten (:mod:`pomona.inference.rewrite`), cast to bf16 and/or channels_last, or
  compiled, or exported to onnxruntime / OpenVINO; pre-processing is the
  model's own transform and post-processing the same code as the reference, in fp32, with masks
  pasted back only inside their boxes and detections under ``score_floor`` never pasted.
* other contract models (:class:`GenericInference`, e.g. the R-CNN baselines): fused and
  channels_last, bf16 through autocast.

Both set ``last_timing = {"preprocess_s", "model_s", "postprocess_s"}`` after each call (read by
:func:`pomona.engine.evaluate.iter_predictions` and the predictor).
"""

from __future__ import annotations

import copy
import io
import logging
import math
import os
import time
import warnings
from typing import Any, Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor
from torchvision.models.detection.transform import GeneralizedRCNNTransform

from pomona.models.input_size import check_images_fit, find_transform
from pomona.errors import ModelError
from pomona.inference.config import InferenceConfig
from pomona.inference.fusion import fuse_conv_activation, fuse_conv_bn
from pomona.inference.rewrite import rewrite_solov2_network
from pomona.models.channel_groups import DEFAULT_GROUPS, EAGER_MIN_BYTES, EXPORTED_MIN_BYTES, group_wide_blocks
from pomona.models.export import _NetworkOutputs, mask_feats_nchw
from pomona.utils.memory import release_free_heap

__all__ = ["SOLOv2Inference", "GenericInference", "prepare_inference"]

logger = logging.getLogger("pomona.inference")

_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}
#: backends that run an exported graph (the network stays fp32 in PyTorch; the runtime picks precision)
_EXPORTED = ("onnxruntime", "openvino")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class SOLOv2Inference(nn.Module):
    """A :class:`~pomona.models.solov2.SOLOv2` on an inference path (see the module docstring).

    Args:
        model: the SOLOv2 model (not modified).
        config: the path.
        device: where it runs.

    Stages, usable on their own (the benchmark times them separately):
    :meth:`preprocess` -> :meth:`run_network` -> :meth:`postprocess`.
    """

    def __init__(self, model: nn.Module, config: Optional[InferenceConfig] = None, device: Any = "cpu"):
        super().__init__()
        self.config = config or InferenceConfig()
        self.device = torch.device(device)
        self.precision = self.config.resolved_precision(self.device)
        self.dtype = _DTYPES[self.precision] if self.config.backend not in _EXPORTED else torch.float32
        self.transform = copy.deepcopy(model.transform)
        self.strides = list(model.strides)
        self.test_cfg = copy.deepcopy(model.test_cfg)
        self.num_levels = len(model.network.head.num_grids)
        self.pomona_name = getattr(model, "pomona_name", None)
        self.pomona_kwargs = dict(getattr(model, "pomona_kwargs", {}) or {})
        network = copy.deepcopy(model.network).eval()
        self.num_fused = fuse_conv_bn(network) if self.config.fuse_bn else 0
        grouped: Sequence[str] = []
        if self.config.rewrite and (self.config.backend in _EXPORTED
                                    or (self.config.backend == "eager" and self.device.type == "cpu")):
            # exported graphs and CPU eager: less activation memory near the input, the same numbers, and
            # in eager faster where the wide tensor is large (before the activations are fused, so the
            # grouped convs are fused too)
            min_bytes = EAGER_MIN_BYTES if self.config.backend == "eager" else EXPORTED_MIN_BYTES
            grouped = group_wide_blocks(network, min_bytes=min_bytes)
        network.to(device=self.device, dtype=self.dtype)
        if self.config.fuse_bn and self.device.type == "cpu" and self.config.backend == "eager":
            self.num_fused += fuse_conv_activation(network)
        # The rewrites' shape-dependent branches and caches would break a compiled graph into
        # pieces; inductor does its own folding, so the compile backend runs without them.
        self.rewrites = (rewrite_solov2_network(network) if self.config.rewrite and self.config.backend != "compile"
                         else [])
        if grouped:
            self.rewrites.append(f"{len(grouped)} wide MBConv blocks in {DEFAULT_GROUPS} channel groups where "
                                 f"the wide tensor reaches {min_bytes >> 20} MB")
        if self.config.channels_last:
            network.to(memory_format=torch.channels_last)
        self.network = network
        self.transform.to(self.device)
        self._compiled: Optional[Any] = None
        self._sessions: Dict[Tuple[int, ...], Any] = {}
        self.last_timing: Dict[str, float] = {}
        self.eval()

    @property
    def num_classes(self) -> int:
        return self.network.head.num_classes

    def describe(self) -> Dict[str, Any]:
        out = self.config.describe(self.device)
        out["bn_fused"] = self.num_fused
        out["rewrites"] = list(self.rewrites)
        return out

    # ------------------------------------------------------------------ stages
    def preprocess(self, images: Sequence[Tensor]) -> Tuple[Tensor, List[Tuple[int, int]], List[Tuple[int, int]]]:
        """Images in 0..1 -> (normalised padded batch in the path's dtype and layout, resized sizes,
        original sizes): the model's own transform."""
        for img in images:
            if not isinstance(img, Tensor) or img.dim() != 3 or img.shape[0] != 3:
                raise ModelError(f"SOLOv2 expects image tensors [3, H, W], got {getattr(img, 'shape', type(img))}")
        check_images_fit(images, self.transform)
        original_sizes = [tuple(int(v) for v in img.shape[-2:]) for img in images]
        with torch.inference_mode():
            batch = _direct_batch(self.transform, images, self.device)
            if batch is None:
                image_list, _ = self.transform([img.to(self.device, torch.float32) for img in images])
                batch = image_list.tensors, [tuple(s) for s in image_list.image_sizes]
            x, image_sizes = batch
            if self.config.backend not in _EXPORTED:
                x = x.to(self.dtype)
                if self.config.channels_last:
                    x = x.contiguous(memory_format=torch.channels_last)
        return x, image_sizes, original_sizes

    def run_network(self, x: Tensor) -> Tuple[List[Tensor], List[Tensor], Tensor]:
        """The network forward on a pre-processed batch -> (cate logits, kernels, mask features)."""
        if self.config.backend in _EXPORTED:
            return self._run_exported(x)
        fn: Any = self.network
        if self.config.backend == "compile":
            if self._compiled is None:
                # freezing: weights become constants (prepacked for oneDNN, conv + pointwise fused)
                self._compiled = torch.compile(self.network, dynamic=False, options={"freezing": True})
            fn = self._compiled
        with torch.inference_mode():
            return fn(x)

    def postprocess(self, outputs, input_size: Tuple[int, int], image_sizes, original_sizes) -> List[Dict[str, Tensor]]:
        """Raw network outputs -> the contract's per-image dicts (always computed in fp32)."""
        from pomona.models.solov2.postprocess import predict_batch

        cate_logits, kernels, mask_feats = outputs
        with torch.inference_mode():
            return predict_batch(
                cate_logits, kernels, mask_feats, strides=self.strides, input_size=input_size,
                image_sizes=image_sizes, original_sizes=original_sizes, cfg=self.test_cfg,
                paste="box" if self.config.fast_postprocess else "full", score_floor=self.config.score_floor,
            )

    def forward(self, images: Sequence[Tensor]) -> List[Dict[str, Tensor]]:
        if not isinstance(images, (list, tuple)) or not images:
            raise ModelError("SOLOv2 expects a non-empty list of image tensors [3, H, W]")
        t0 = time.perf_counter()
        x, image_sizes, original_sizes = self.preprocess(images)
        _sync(self.device)
        t1 = time.perf_counter()
        input_size = tuple(x.shape[-2:])
        outputs = self.run_network(x)
        del x  # the padded batch (11 MB at 1280x720) is not needed by post-processing
        _sync(self.device)
        t2 = time.perf_counter()
        results = self.postprocess(outputs, input_size, image_sizes, original_sizes)
        _sync(self.device)
        t3 = time.perf_counter()
        self.last_timing = {"preprocess_s": t1 - t0, "model_s": t2 - t1, "postprocess_s": t3 - t2}
        return results

    # ------------------------------------------------------------------ onnxruntime / openvino
    def _run_exported(self, x: Tensor):
        key = tuple(x.shape)
        run = self._sessions.get(key)
        if run is None:
            run = self._sessions[key] = self._export_session(key)
            release_free_heap()  # the export's garbage: a robot process should not carry it
        outs = [torch.from_numpy(o) for o in run(x.detach().cpu().float().contiguous().numpy())]
        n = self.num_levels
        return outs[:n], outs[n : 2 * n], mask_feats_nchw(outs[2 * n])

    def _onnx_bytes(self, shape: Tuple[int, ...]) -> bytes:
        wrapper = _NetworkOutputs(self.network).eval()
        buffer = io.BytesIO()
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # tracer notes on shapes that are constant at a fixed size
            torch.onnx.export(wrapper, (torch.zeros(*shape),), buffer, input_names=["images"], opset_version=17,
                              dynamo=False)
        if self.config.onnx_dir:
            os.makedirs(self.config.onnx_dir, exist_ok=True)
            path = os.path.join(self.config.onnx_dir, f"{self.pomona_name or 'solov2'}_{'x'.join(map(str, shape))}.onnx")
            from pomona.utils.io import atomic_write_bytes

            atomic_write_bytes(path, buffer.getvalue())
        logger.info("exported %s to ONNX at %s for %s", self.pomona_name or "SOLOv2", shape, self.config.backend)
        return buffer.getvalue()

    def _export_session(self, shape: Tuple[int, ...]):
        from pomona.models.export import open_session

        if self.config.backend == "onnxruntime":
            try:
                import onnxruntime  # noqa: F401
            except ImportError as exc:
                raise ModelError("the onnxruntime path needs pomona[deploy] (pip install onnx onnxruntime)") from exc
        # the same reader that serves files written by export_onnx (pomona predict --model x.onnx)
        return open_session(self._onnx_bytes(shape), self.config.backend, self.precision, torch.get_num_threads())


def _direct_batch(transform: nn.Module, images: Sequence[Tensor], device: torch.device
                  ) -> Optional[Tuple[Tensor, List[Tuple[int, int]]]]:
    """torchvision's ``GeneralizedRCNNTransform`` at evaluation for images it keeps or shrinks,
    normalised straight into the zero-padded batch, without its two intermediate copies of every
    image (22 MB at 1280x720). An image it would shrink is resized first (the same interpolation
    call), then normalised: the per-channel affine normalisation commutes with bilinear resizing
    (its weights sum to one), so the numbers are the transform's to float rounding, and
    normalising the smaller image is cheaper (a 640x480 frame for a 320x240 input: a quarter of
    the pixels). Unresized images get exactly the transform's numbers. None where it would enlarge
    an image (the transform then runs)."""
    if type(transform) is not GeneralizedRCNNTransform or transform.training or transform.fixed_size is not None:
        return None
    size, max_size = float(transform.min_size[-1]), float(transform.max_size)
    scales = []
    for img in images:
        h, w = (int(v) for v in img.shape[-2:])
        scale = min(size / min(h, w), max_size / max(h, w))
        if scale > 1.0:
            return None
        scales.append(scale)
    resized = [img.to(device, torch.float32) if scale == 1.0 else F.interpolate(
        img.to(device, torch.float32)[None], scale_factor=scale, mode="bilinear", recompute_scale_factor=True,
        align_corners=False)[0] for img, scale in zip(images, scales)]
    stride = float(transform.size_divisible)
    height = int(math.ceil(max(int(img.shape[-2]) for img in resized) / stride) * stride)
    width = int(math.ceil(max(int(img.shape[-1]) for img in resized) / stride) * stride)
    batch = torch.zeros((len(images), 3, height, width), dtype=torch.float32, device=device)
    mean = torch.as_tensor(transform.image_mean, dtype=torch.float32, device=device)[:, None, None]
    std = torch.as_tensor(transform.image_std, dtype=torch.float32, device=device)[:, None, None]
    sizes = []
    for i, img in enumerate(resized):
        h, w = (int(v) for v in img.shape[-2:])
        view = batch[i, :, :h, :w]
        view.copy_(img)
        view.sub_(mean).div_(std)
        sizes.append((h, w))
    return batch, sizes


class GenericInference(nn.Module):
    """Any detection-contract model on an inference path: BatchNorm folded, channels_last, bf16
    by autocast (weights stay fp32, so detection heads' box arithmetic keeps its precision).

    The model's own pre- and post-processing run inside its forward; ``last_timing`` reports the
    whole call as ``model_s`` (the R-CNN baselines are benchmarked stage by stage separately).
    """

    def __init__(self, model: nn.Module, config: Optional[InferenceConfig] = None, device: Any = "cpu"):
        super().__init__()
        self.config = config or InferenceConfig()
        if self.config.backend != "eager":
            raise ModelError(f"backend {self.config.backend!r} is only available for SOLOv2 models; use eager")
        self.device = torch.device(device)
        self.precision = self.config.resolved_precision(self.device)
        model = copy.deepcopy(model).eval()
        self.num_fused = fuse_conv_bn(model) if self.config.fuse_bn else 0
        model.to(self.device)
        if self.config.channels_last:
            model.to(memory_format=torch.channels_last)
        self.model = model
        self.pomona_name = getattr(model, "pomona_name", None)
        self.pomona_kwargs = dict(getattr(model, "pomona_kwargs", {}) or {})
        self.last_timing: Dict[str, float] = {}
        self.eval()

    def describe(self) -> Dict[str, Any]:
        out = self.config.describe(self.device)
        out["bn_fused"] = self.num_fused
        return out

    def forward(self, images: Sequence[Tensor]) -> List[Dict[str, Tensor]]:
        check_images_fit(images, find_transform(self.model))
        t0 = time.perf_counter()
        with torch.inference_mode(), torch.autocast(self.device.type, dtype=torch.bfloat16,
                                                    enabled=self.precision == "bf16"):
            outputs = self.model([img.to(self.device) for img in images])
        outputs = [{k: (v.float() if v.is_floating_point() else v) for k, v in out.items()} for out in outputs]
        _sync(self.device)
        self.last_timing = {"preprocess_s": 0.0, "model_s": time.perf_counter() - t0, "postprocess_s": 0.0}
        return outputs


def prepare_inference(model: nn.Module, config: Optional[InferenceConfig] = None, device: Any = "cpu") -> nn.Module:
    """``model`` on the inference path ``config`` (default: the fast CPU path), as a new module."""
    from pomona.models.solov2 import SOLOv2

    if isinstance(model, (SOLOv2Inference, GenericInference)):
        raise ModelError("this model is already prepared for inference")
    if isinstance(model, SOLOv2):
        return SOLOv2Inference(model, config, device)
    return GenericInference(model, config, device)
