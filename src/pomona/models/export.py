"""ONNX export of SOLOv2 at a fixed input size, and a runner that finishes the job after the graph.

The graph holds only the network: a normalised, padded image ``[1, 3, H, W]`` in, and per level
category logits ``cate_logits_i [1, C, S_i, S_i]`` and kernels ``kernels_i [1, E, S_i, S_i]``
plus ``mask_feats [1, H/4, W/4, E]`` out. The mask features leave the graph channels last
(metadata ``mask_feats_layout: "nhwc"``; files written before have ``[1, E, H/4, W/4]`` and no
such key, and are read as before): that is the layout OpenVINO computes them in, and turning
them into NCHW fp32 was its slowest single node for the edge model (a reorder of 2.1-2.3 ms,
a quarter of its 320x240 forward on a 2-core AVX-512 CPU). The readers view them as
``[1, E, H/4, W/4]`` again without a copy (:func:`mask_feats_nchw`).

Resize, normalisation and padding before the graph and score filtering, maskness, Matrix NMS and
pasting back after it run in :class:`SOLOv2Runner`, identically for onnxruntime and for PyTorch (so
parity can be checked end to end). The resize is the model transform's own (``min_size`` /
``max_size`` travel in the metadata, :func:`pomona.ops.letterbox.letterbox`): a frame whose padded
eager input equals the export size reaches the graph as the very tensor the eager model sees.

The export settings the runner needs (input size, mean/std, grids, strides, thresholds) travel
inside the ONNX file as metadata (key ``pomona``).
"""

from __future__ import annotations

import copy
import dataclasses
import io
import json
import os
from typing import Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
import torch.nn as nn
from torch import Tensor

from pomona.errors import CheckpointError, ModelError
from pomona.models.channel_groups import group_wide_blocks
from pomona.models.solov2.postprocess import PostprocessConfig, predict_batch
from pomona.models.runner import ExportedRunner, transform_metadata
from pomona.utils.io import atomic_write_bytes

__all__ = ["export_onnx", "SOLOv2Runner", "load_onnx_runner", "open_session", "read_metadata", "METADATA_KEY",
           "ONNX_BACKENDS", "MASK_FEATS_LAYOUT", "mask_feats_nchw"]

PathLike = Union[str, "os.PathLike[str]"]
METADATA_KEY = "pomona"
#: runtimes that run an ONNX graph
ONNX_BACKENDS = ("onnxruntime", "openvino")
#: the layout of the graph's ``mask_feats`` output (metadata ``mask_feats_layout``; absent: ``nchw``)
MASK_FEATS_LAYOUT = "nhwc"


class _NetworkOutputs(nn.Module):
    """Flattens the network's (list, list, tensor) outputs into a tuple of tensors for export, the
    mask features channels last (:data:`MASK_FEATS_LAYOUT`)."""

    def __init__(self, network: nn.Module):
        super().__init__()
        self.network = network

    def forward(self, images: Tensor) -> Tuple[Tensor, ...]:
        cate_logits, kernels, mask_feats = self.network(images)
        return (*cate_logits, *kernels, mask_feats.permute(0, 2, 3, 1))


def mask_feats_nchw(mask_feats: Tensor, layout: str = MASK_FEATS_LAYOUT) -> Tensor:
    """A graph's ``mask_feats`` output as ``[B, E, h, w]``: for ``nhwc`` a view (channels-last
    strides, no copy), for ``nchw`` (files written before the layout was stored) itself."""
    if layout == "nhwc":
        return mask_feats.permute(0, 3, 1, 2)
    if layout != "nchw":
        raise ModelError(f"unknown mask_feats_layout {layout!r} in the export metadata (nhwc or nchw)")
    return mask_feats


def _output_names(num_levels: int) -> List[str]:
    return ([f"cate_logits_{i}" for i in range(num_levels)] + [f"kernels_{i}" for i in range(num_levels)]
            + ["mask_feats"])


def _require(module: str, path: Optional[PathLike] = None):
    try:
        return __import__(module)
    except ImportError as exc:
        raise ModelError(f"{module} is not installed; install pomona[deploy] (pip install onnx onnxruntime)",
                         path) from exc


def _metadata(model: nn.Module, input_size: Tuple[int, int]) -> dict:
    return {
        "input_size": list(input_size),
        **transform_metadata(model),
        "num_grids": list(model.network.head.num_grids),
        "strides": list(model.strides),
        "num_classes": int(model.num_classes),
        "test_cfg": dataclasses.asdict(model.test_cfg),
        "model_name": getattr(model, "pomona_name", None),
        "mask_feats_layout": MASK_FEATS_LAYOUT,
    }


def export_onnx(model: nn.Module, path: PathLike, input_size: Tuple[int, int] = (480, 640), *,
                opset_version: int = 17) -> dict:
    """Export ``model.network`` (a :class:`~pomona.models.solov2.SOLOv2`) to ONNX at ``input_size``.

    Args:
        model: a SOLOv2 model.
        path: the ``.onnx`` file to write (atomically).
        input_size: (H, W) of the network input; both must be multiples of the backbone's
            size divisibility (32). Images are resized by the model's transform (its
            ``min_size`` / ``max_size``, stored in the file) and padded to it; one whose resize
            does not fit is scaled to fit instead. At the padded size the model's transform gives
            the camera's frames (e.g. 480 x 640 for 640 x 480 frames and min/max 480/640) the
            graph sees the very input of the eager model.
        opset_version: ONNX opset.

    Returns:
        The metadata stored in the file.

    A :class:`~pomona.models.yolact.YOLACT` model is exported the same way by
    :mod:`pomona.models.yolact.export` (its network's four outputs; metadata ``family: yolact``).
    """
    onnx = _require("onnx", path)
    if _is_yolact(model):
        from pomona.models.yolact import export as yolact_export

        try:
            meta = yolact_export.export_metadata(model, tuple(input_size))
        except ModelError as exc:
            raise ModelError(exc.problem, path) from None
        return _write_onnx(onnx, yolact_export.onnx_bytes(model, tuple(meta["input_size"]), opset_version), meta, path)
    height, width = (int(v) for v in input_size)
    divisor = model.network.backbone.size_divisibility
    if height % divisor or width % divisor:
        raise ModelError(f"export input size {height}x{width} must be a multiple of {divisor}", path)
    meta = _metadata(model, (height, width))
    network = copy.deepcopy(model.network).eval()
    group_wide_blocks(network)  # a smaller activation arena for the runtime, the same numbers
    wrapper = _NetworkOutputs(network).eval()
    num_levels = len(model.network.head.num_grids)
    buffer = io.BytesIO()
    with torch.no_grad():
        # The TorchScript-based exporter: a plain trace at a fixed size, no dynamic shapes needed.
        torch.onnx.export(wrapper, (torch.zeros(1, 3, height, width),), buffer, input_names=["images"],
                          output_names=_output_names(num_levels), opset_version=opset_version, dynamo=False)
    return _write_onnx(onnx, buffer.getvalue(), meta, path)


def _is_yolact(model: nn.Module) -> bool:
    from pomona.models.yolact import YOLACT

    return isinstance(model, YOLACT)


def _write_onnx(onnx, model_bytes: bytes, meta: dict, path: PathLike) -> dict:
    """Store ``meta`` in the graph's metadata (key :data:`METADATA_KEY`) and write the file atomically."""
    proto = onnx.load_from_string(model_bytes)
    entry = proto.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, json.dumps(meta)
    atomic_write_bytes(path, proto.SerializeToString())
    return meta


class SOLOv2Runner(ExportedRunner):
    """The deployable SOLOv2 pipeline (:class:`~pomona.models.runner.ExportedRunner`): the model
    transform's resize padded to the export size, the network function, then score filtering,
    maskness, Matrix NMS and pasting back, the eager model's post-processing code.

    Args:
        network_fn: ``float32[1, 3, H, W]`` normalised padded image -> list of output arrays/tensors
            in :func:`export_onnx`'s order.
        meta: the export metadata (input size, normalisation and resize rule, grids, strides, thresholds).
    """

    family = "solov2"

    def __init__(self, network_fn: Callable[[np.ndarray], Sequence], meta: dict, description: Optional[dict] = None):
        super().__init__(network_fn, meta, description)
        self.test_cfg = PostprocessConfig(**meta["test_cfg"])
        self.num_levels = len(meta["num_grids"])

    export_wrapper = staticmethod(_NetworkOutputs)

    @staticmethod
    def export_metadata(model: nn.Module, input_size: Tuple[int, int]) -> dict:
        return _metadata(model, input_size)

    def postprocess(self, outputs: List[Tensor], resized: Tuple[int, int],
                    original_size: Tuple[int, int]) -> List[Dict[str, Tensor]]:
        n = self.num_levels
        feats = mask_feats_nchw(outputs[2 * n], self.meta.get("mask_feats_layout", "nchw"))
        return predict_batch(outputs[:n], outputs[n : 2 * n], feats, strides=self.meta["strides"],
                             input_size=self.input_size, image_sizes=[resized], original_sizes=[original_size],
                             cfg=self.test_cfg)


def read_metadata(path: PathLike) -> dict:
    """The export settings stored in a file written by :func:`export_onnx` (key :data:`METADATA_KEY`).

    Raises:
        CheckpointError: naming the file, when it does not exist, is no ONNX file, or has no
            pomona metadata (an ONNX graph written by something else).
    """
    onnx = _require("onnx", path)
    if not os.path.isfile(path):
        raise CheckpointError("ONNX file does not exist", path)
    try:
        proto = onnx.load(os.fspath(path), load_external_data=False)
        return json.loads({p.key: p.value for p in proto.metadata_props}[METADATA_KEY])
    except KeyError as exc:
        raise CheckpointError("ONNX file has no pomona metadata (not written by export_onnx)", path) from exc
    except Exception as exc:
        raise CheckpointError(f"cannot read ONNX file ({type(exc).__name__}: {exc})", path) from exc


def open_session(model: Union[bytes, PathLike], backend: str = "onnxruntime", precision: str = "fp32",
                 threads: Optional[int] = None, output_names: Optional[Sequence[str]] = None,
                 providers: Optional[Sequence[str]] = None) -> Callable[[np.ndarray], List[np.ndarray]]:
    """One reader for ONNX graphs: ``model`` (the bytes or a file) on onnxruntime or OpenVINO
    -> ``run(float32[1, 3, H, W]) -> [output arrays]`` with the graph's input named ``images``.

    Serves both the files :func:`export_onnx` writes (:func:`load_onnx_runner`) and the graphs the
    exported inference paths build in memory (:class:`pomona.inference.SOLOv2Inference`).

    Args:
        backend: ``onnxruntime`` (fp32) or ``openvino`` (``precision`` ``fp32`` or ``bf16``, its
            inference precision hint).
        threads: intra-op threads (default: ``torch.get_num_threads()``).
        output_names: the outputs to return, in this order (default: the graph's own order).
        providers: onnxruntime execution providers (default: the CPU).
    """
    if backend not in ONNX_BACKENDS:
        raise ModelError(f"ONNX backend must be one of {', '.join(ONNX_BACKENDS)}, got {backend!r}")
    threads = int(threads or torch.get_num_threads())
    if backend == "openvino":
        return _openvino_session(model, precision, threads, output_names)
    ort = _require("onnxruntime", None if isinstance(model, bytes) else model)
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # Idle onnxruntime threads spin by default and steal the cores post-processing needs.
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    source = model if isinstance(model, bytes) else os.fspath(model)
    session = ort.InferenceSession(source, options, providers=list(providers or ["CPUExecutionProvider"]))
    names = list(output_names) if output_names else None
    return lambda x: session.run(names, {"images": x})


def _openvino_session(model: Union[bytes, PathLike], precision: str, threads: int,
                      output_names: Optional[Sequence[str]]):
    import tempfile

    try:
        import openvino as ov
    except ImportError as exc:
        raise ModelError("the openvino path needs pomona[deploy] (pip install openvino)") from exc
    core = ov.Core()
    config = {"INFERENCE_PRECISION_HINT": "bf16" if precision == "bf16" else "f32",
              "INFERENCE_NUM_THREADS": threads, "PERFORMANCE_HINT": "LATENCY"}
    if isinstance(model, bytes):  # OpenVINO reads ONNX from a file; the compiled model is in memory
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "network.onnx")
            with open(path, "wb") as fh:
                fh.write(model)
            compiled = core.compile_model(core.read_model(path), "CPU", config)
    else:
        compiled = core.compile_model(core.read_model(os.fspath(model)), "CPU", config)
    request = compiled.create_infer_request()
    outputs = list(compiled.outputs)
    if output_names:
        by_name = {name: o for o in outputs for name in o.get_names()}
        outputs = [by_name[name] for name in output_names]

    def run(x: np.ndarray) -> List[np.ndarray]:
        result = request.infer({"images": x})
        return [result[o] for o in outputs]

    return run


def load_onnx_runner(path: PathLike, providers: Optional[Sequence[str]] = None, backend: str = "onnxruntime",
                     precision: str = "fp32"):
    """A :class:`SOLOv2Runner` (a ``YOLACTRunner`` for a YOLACT file) for a file written by
    :func:`export_onnx`, on onnxruntime (default) or OpenVINO (``backend="openvino"``, ``precision``
    ``fp32`` or ``bf16``)."""
    meta = read_metadata(path)
    if backend == "onnxruntime":
        _require("onnxruntime", path)
    description = {"backend": backend, "precision": precision if backend == "openvino" else "fp32",
                   "onnx": os.fspath(path)}
    if meta.get("family") == "yolact":
        from pomona.models.yolact.export import OUTPUT_NAMES, YOLACTRunner

        run = open_session(path, backend, precision, output_names=OUTPUT_NAMES, providers=providers)
        return YOLACTRunner(run, meta, description)
    run = open_session(path, backend, precision, output_names=_output_names(len(meta["num_grids"])),
                       providers=providers)
    return SOLOv2Runner(run, meta, description)
