"""End-to-end CPU latency of RGB-D frame -> picking points, against the peers users would pick instead.

Used by ``pomona bench`` and ``benchmarks/latency.py``. For every model, in one process and run:

* **stages**, each the median of ``repeats`` runs after ``warmup`` runs: ``preprocess`` (uint8
  frame -> normalised padded tensor), ``model`` (the network forward; for Mask R-CNN everything
  up to its mask head, RPN and box NMS included), ``postprocess`` (SOLOv2: Matrix NMS, mask
  paste-back, boxes; Mask R-CNN: pasting masks into the image; YOLO: NMS and prototype masks; all
  ending in numpy bool masks) and ``localize`` (:func:`pomona.localize.localize`, model-independent,
  timed on the frame's ground-truth apple masks and added to every row);
* **equal work**: every model is made to return its top ``detections`` instances (score
  thresholds 0), so post-processing does the same amount of work whatever the weights (the
  benchmark needs no trained weights: models are built from their definitions). SOLOv2 sends
  ``4 x detections`` grid cells to Matrix NMS, as the trained demo model does per apple; Mask
  R-CNN and YOLO run their own NMS over all their proposals / anchors. Random weights make
  masks far larger than apples (SOLOv2: about a third of the frame, against ~1-2k pixels for a
  trained model's apple), so paste-back time is an upper bound for those rows; the edge model
  rows therefore use the built-in demo weights (the same architecture, trained), and the demo
  model is also timed as deployed, with its own thresholds (``trained_edge``). The peers' random
  weights give degenerate boxes too (YOLO's are nearly all full-frame), so their NMS time
  depends on the initialisation; weights are seeded (``seed``) so a run is reproducible, and
  every target is also given as a forward-only ratio, which no weights affect;
* **paths**: each model is timed fp32 eager and on its fast path (bf16 + channels_last + fused
  BatchNorm when the CPU has bf16 units), and its best is used for the end-to-end figure;
* **efficiency**: network FLOPs (``torch.utils.flop_counter``, 2 x multiply-adds) over the
  forward time, against this machine's matmul peak measured in the same run for the same dtype;
* **profile**: for pomona's models, the forward split into backbone / neck / mask branch / head
  with the FLOPs of each, so a missed target shows where the time goes;
* **memory**: peak resident memory of a fresh process running the model at each size (optional).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from pomona.errors import ConfigError, ModelError

__all__ = ["BenchConfig", "ModelRow", "run_benchmark", "format_report", "matmul_peak", "PAPER_MODEL", "EDGE_MODEL",
           "DEFAULT_MODELS", "DEFAULT_PEERS", "TARGETS"]

PAPER_MODEL = "solov2_effv2s_att"
EDGE_MODEL = "solov2_lite0_att"
#: the edge model as shipped (the built-in demo model): trained and run at 320x240 network input
EDGE_SHIPPED = EDGE_MODEL + "@320x240"
DEFAULT_MODELS = (PAPER_MODEL, "solov2_r50", EDGE_MODEL, EDGE_SHIPPED)
DEFAULT_PEERS = ("mask_rcnn_r50_fpn", "yolov8n-seg", "yolov8s-seg", "yolov8n-seg@320x240")
#: (ours, peer, required ratio peer_total / ours_total): "at least this many times faster"
TARGETS = (
    (PAPER_MODEL, "mask_rcnn_r50_fpn", 3.0),
    (PAPER_MODEL, "yolov8s-seg", 1.0),
    (EDGE_MODEL, "yolov8n-seg", 1.0),
    (EDGE_SHIPPED, "yolov8n-seg", 1.0),
    (EDGE_SHIPPED, "yolov8n-seg@320x240", 1.0),
)
PEAK_FRACTION_TARGET = 0.5
STAGES = ("preprocess", "model", "postprocess", "localize")
#: SOLOv2 grid cells that reach Matrix NMS per returned instance. Measured with the trained demo
#: model on synthetic frames: 80-146 cells score above the 0.1 threshold for 29-58 apples (3-4 each).
CANDIDATES_PER_DETECTION = 4


@dataclasses.dataclass
class BenchConfig:
    """What to measure (see the module docstring)."""

    models: Sequence[str] = DEFAULT_MODELS
    peers: Sequence[str] = DEFAULT_PEERS
    size: Tuple[int, int] = (640, 480)  # width, height of the frame and of every network input
    repeats: int = 10
    warmup: int = 2
    threads: Optional[int] = None  # None: torch's default (the machine's cores)
    detections: int = 30
    fast_only: bool = False  # skip the fp32 eager reference timing
    compile: bool = False  # also time torch.compile (slow to compile on small CPUs)
    memory_sizes: Sequence[Tuple[int, int]] = ((640, 480), (1280, 720))
    seed: int = 0


@dataclasses.dataclass
class ModelRow:
    name: str
    family: str  # "pomona" or "peer"
    path: str = ""
    stages_ms: Dict[str, float] = dataclasses.field(default_factory=dict)
    forward_ms: Dict[str, float] = dataclasses.field(default_factory=dict)  # per path tried
    detections: int = 0
    params: int = 0
    gflops: Optional[float] = None
    dtype: str = "fp32"
    profile: List[Dict[str, Any]] = dataclasses.field(default_factory=list)
    memory_mb: Dict[str, Dict[str, float]] = dataclasses.field(default_factory=dict)
    skipped: Optional[str] = None
    weights: str = "random"  # "random" or "built-in demo" (trained)

    @property
    def total_ms(self) -> float:
        return float(sum(self.stages_ms.get(s, 0.0) for s in STAGES))


# ----------------------------------------------------------------------------- helpers
def parse_spec(spec: str, frame_size: Tuple[int, int]) -> Tuple[str, Tuple[int, int]]:
    """``"name"`` or ``"name@WxH"`` -> (name, network input (width, height)); without ``@`` the
    network takes the frame at its native size, with it the frame is resized to fit WxH."""
    name, _, size = spec.partition("@")
    if not size:
        return name, (int(frame_size[0]), int(frame_size[1]))
    try:
        width, height = (int(v) for v in size.lower().split("x"))
    except ValueError:
        raise ConfigError(f"model spec {spec!r}: the input size after @ must look like 320x240") from None
    if width < 32 or height < 32:
        raise ConfigError(f"model spec {spec!r}: input size must be at least 32x32")
    return name, (width, height)


def _median_ms(fn: Callable[[], Any], repeats: int, warmup: int) -> Tuple[float, Any]:
    out = None
    for _ in range(max(warmup, 0)):
        out = fn()
    times = []
    for _ in range(max(repeats, 1)):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1e3, out


def matmul_peak(dtype: torch.dtype, n: int = 2048, repeats: int = 5) -> float:
    """Median GFLOP/s of an ``n x n`` by ``n x n`` matmul in ``dtype`` with the current threads."""
    a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
    ms, _ = _median_ms(lambda: torch.mm(a, b), repeats, 2)
    return 2 * n**3 / (ms * 1e-3) / 1e9


def _flops(fn: Callable[[], Any]) -> int:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter, torch.inference_mode():
        fn()
    return int(counter.get_total_flops())


def _bench_frame(size: Tuple[int, int], seed: int):
    """A synthetic RGB-D frame and its ground-truth visible apple masks."""
    from pomona.data.frame import RGBDFrame
    from pomona.data.synthetic import SyntheticDataset

    sample = SyntheticDataset(1, seed=seed, size=size)[0]
    masks = sample.instances.masks if sample.instances.masks is not None else np.zeros((0,) + size[::-1], bool)
    return RGBDFrame(sample.image, sample.depth, sample.intrinsics, frame_id="bench"), masks.astype(bool)


def _to_tensor(rgb: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float().div_(255.0)


def _masks_to_numpy(masks: torch.Tensor) -> np.ndarray:
    if masks.ndim == 4:
        masks = masks[:, 0]
    return (masks if masks.dtype == torch.bool else masks > 0.5).cpu().numpy()


def _fast_config(precision: str = "auto", backend: str = "eager"):
    from pomona.inference.config import InferenceConfig

    return InferenceConfig(precision=precision, backend=backend)


# ----------------------------------------------------------------------------- pomona models
def build_pomona_model(spec: str, size: Tuple[int, int], detections: int):
    """Model ``spec`` (``name[@WxH]``; random init, no weights needed for timing) for ``size``
    frames, made to return its top ``detections`` instances."""
    from pomona.models import build_model
    from pomona.models.solov2 import SOLOv2
    from pomona.models.solov2.postprocess import PostprocessConfig

    name, (width, height) = parse_spec(spec, size)
    kwargs: Dict[str, Any] = {"min_size": min(width, height), "max_size": max(width, height)}
    if "lite" in name:
        kwargs["pretrained"] = False
    model = build_model(name, **kwargs).eval()
    if not isinstance(model, SOLOv2):
        raise ConfigError(f"{name} is not a SOLOv2 model; pass R-CNN baselines as peers")
    model.pomona_weights = "random"
    if name == EDGE_MODEL:
        # The built-in demo model is this architecture trained: its masks are apple-sized, so
        # post-processing does realistic work (random weights give masks of a third of the frame).
        from pomona.demo import demo_checkpoint_path
        from pomona.engine.checkpoint import load_checkpoint

        try:
            data = load_checkpoint(demo_checkpoint_path())
        except ModelError:
            data = None
        if data is not None and data.get("model_name") == EDGE_MODEL:
            model.load_state_dict(data["model"])
            model.pomona_weights = "built-in demo"
    model.test_cfg = PostprocessConfig(score_thr=0.0, update_thr=0.0, nms_pre=CANDIDATES_PER_DETECTION * detections,
                                       max_per_img=detections)
    return model


def _profile_solov2(runner, x: torch.Tensor, repeats: int, reference: torch.nn.Module,
                    x_reference: torch.Tensor) -> List[Dict[str, Any]]:
    """Forward time per part of a prepared SOLOv2 network, FLOPs per part counted on the unprepared
    ``reference`` network (the flop counter does not see oneDNN's fused kernels)."""
    from torch.utils.flop_counter import FlopCounterMode

    net = runner.network
    parts = {"backbone": net.backbone, "neck": net.neck, "mask_branch": net.mask_branch, "head": net.head}
    times: Dict[str, List[float]] = {k: [] for k in parts}
    starts: Dict[str, float] = {}
    hooks = []
    for key, module in parts.items():
        hooks.append(module.register_forward_pre_hook(lambda m, i, key=key: starts.__setitem__(key, time.perf_counter())))
        hooks.append(module.register_forward_hook(
            lambda m, i, o, key=key: times[key].append(time.perf_counter() - starts[key])))
    try:
        with torch.inference_mode():
            for _ in range(max(3, repeats // 2)):
                net(x)
    finally:
        for h in hooks:
            h.remove()
    with FlopCounterMode(display=False, depth=2) as counter, torch.inference_mode():
        reference(x_reference)
    per_module = counter.get_flop_counts()
    flops = {}
    for key in parts:
        names = [n for n in per_module if n.split(".")[-1] == key and n.count(".") == 1]
        flops[key] = int(sum(per_module[names[0]].values())) if names else 0
    return [{"part": k, "ms": statistics.median(times[k]) * 1e3, "gflops": flops[k] / 1e9} for k in parts]


def bench_pomona(name: str, cfg: BenchConfig, frame, gt_masks: np.ndarray, localize_ms: float) -> ModelRow:
    from pomona.inference import REFERENCE, prepare_inference

    model = build_pomona_model(name, cfg.size, cfg.detections)
    row = ModelRow(name, "pomona", params=sum(p.numel() for p in model.parameters()), weights=model.pomona_weights)
    image = _to_tensor(frame.rgb)
    candidates = {"fp32 eager": REFERENCE}
    fast = _fast_config()
    candidates[fast.label()] = fast
    if cfg.compile:
        compiled = _fast_config(backend="compile")
        candidates[compiled.label()] = compiled
    if _has_openvino():
        openvino = _fast_config(backend="openvino")
        candidates[openvino.label()] = openvino
    if cfg.fast_only:
        candidates.pop("fp32 eager")
    runners = {}
    x_fp32 = None
    for label, path in candidates.items():
        runner = prepare_inference(model, path)
        x, image_sizes, original_sizes = runner.preprocess([image])
        if path.backend == "compile":
            t = time.perf_counter()
            runner.run_network(x)
            row.forward_ms[label + " (first call, compiling)"] = (time.perf_counter() - t) * 1e3
        ms, _ = _median_ms(lambda: runner.run_network(x), cfg.repeats, cfg.warmup)
        row.forward_ms[label] = ms
        runners[label] = (runner, x)
        if path.precision == "fp32" and not path.channels_last:
            x_fp32 = x
    best = min(runners, key=lambda k: row.forward_ms[k])
    runner, x = runners[best]
    row.path, row.dtype = best, runner.precision
    reference_net = model.network.eval()
    x_reference = x_fp32 if x_fp32 is not None else x.float().contiguous()
    row.gflops = _flops(lambda: reference_net(x_reference)) / 1e9

    pre_ms, (x, image_sizes, original_sizes) = _median_ms(lambda: runner.preprocess([image]), cfg.repeats, cfg.warmup)
    outputs = runner.run_network(x)

    def post():
        out = runner.postprocess(outputs, tuple(x.shape[-2:]), image_sizes, original_sizes)[0]
        return _masks_to_numpy(out["masks"]), out["scores"].numpy()

    post_ms, (masks, _) = _median_ms(post, cfg.repeats, cfg.warmup)
    row.detections = len(masks)
    row.stages_ms = {"preprocess": pre_ms, "model": row.forward_ms[best], "postprocess": post_ms,
                     "localize": localize_ms}
    eager = runner if runner.config.backend == "eager" else runners.get(fast.label(), (None,))[0]
    if eager is not None:  # (hooks cannot time the parts of a compiled graph: profile the eager fast path)
        row.profile = _profile_solov2(eager, runners[fast.label()][1], cfg.repeats, reference_net, x_reference)
    return row


# ----------------------------------------------------------------------------- peers
def _peer_mask_rcnn(spec: str, cfg: BenchConfig, frame, localize_ms: float) -> ModelRow:
    import torchvision

    _, (width, height) = parse_spec(spec, cfg.size)
    model = torchvision.models.detection.maskrcnn_resnet50_fpn(
        weights=None, weights_backbone=None, num_classes=2, min_size=min(width, height), max_size=max(width, height),
        box_score_thresh=0.0, box_detections_per_img=cfg.detections,
    ).eval()
    row = ModelRow(spec, "peer", params=sum(p.numel() for p in model.parameters()))
    image = _to_tensor(frame.rgb)
    original = [tuple(image.shape[-2:])]

    def network(images, bf16: bool):
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            features = model.backbone(images.tensors)
            proposals, _ = model.rpn(images, features)
            detections, _ = model.roi_heads(features, proposals, images.image_sizes)
        return [{k: (v.float() if v.is_floating_point() else v) for k, v in d.items()} for d in detections]

    paths = {"fp32 eager": (False, False), "bf16+cl/eager (autocast)": (True, True)}
    if not _bf16_fast():
        paths.pop("bf16+cl/eager (autocast)")
    if cfg.fast_only and len(paths) > 1:
        paths.pop("fp32 eager")
    results = {}
    for label, (bf16, channels_last) in paths.items():
        model.to(memory_format=torch.channels_last if channels_last else torch.contiguous_format)
        with torch.inference_mode():
            images, _ = model.transform([image])
        if channels_last:
            images.tensors = images.tensors.contiguous(memory_format=torch.channels_last)
        ms, dets = _median_ms(lambda: network(images, bf16), cfg.repeats, cfg.warmup)
        row.forward_ms[label] = ms
        results[label] = (images, dets, bf16, channels_last)
    best = min(results, key=lambda k: row.forward_ms[k])
    images, dets, bf16, channels_last = results[best]
    model.to(memory_format=torch.channels_last if channels_last else torch.contiguous_format)
    row.path, row.dtype = best, "bf16" if bf16 else "fp32"
    model.to(memory_format=torch.contiguous_format)
    row.gflops = _flops(lambda: model([image])) / 1e9
    model.to(memory_format=torch.channels_last if channels_last else torch.contiguous_format)

    def pre():
        with torch.inference_mode():
            out, _ = model.transform([image])
        if channels_last:
            out.tensors = out.tensors.contiguous(memory_format=torch.channels_last)
        return out

    pre_ms, _ = _median_ms(pre, cfg.repeats, cfg.warmup)

    def post():
        with torch.inference_mode():
            out = model.transform.postprocess([dict(d) for d in dets], images.image_sizes, original)[0]
        return _masks_to_numpy(out["masks"])

    post_ms, masks = _median_ms(post, cfg.repeats, cfg.warmup)
    row.detections = len(masks)
    row.stages_ms = {"preprocess": pre_ms, "model": row.forward_ms[best], "postprocess": post_ms, "localize": localize_ms}
    return row


def _ultralytics():
    os.environ.setdefault("YOLO_OFFLINE", "1")
    os.environ.setdefault("YOLO_VERBOSE", "False")
    os.environ.setdefault("YOLO_CONFIG_DIR", os.path.join(tempfile.gettempdir(), "pomona-ultralytics"))
    try:
        from ultralytics.nn.tasks import SegmentationModel
        from ultralytics.utils import nms, ops
    except ImportError:
        return None
    return SegmentationModel, nms, ops


def _peer_yolo(spec: str, cfg: BenchConfig, frame, localize_ms: float) -> ModelRow:
    row = ModelRow(spec, "peer")
    name, (in_w, in_h) = parse_spec(spec, cfg.size)
    modules = _ultralytics()
    if modules is None:
        row.skipped = ("ultralytics is not installed (benchmark-only: pip install --no-deps ultralytics && "
                       "pip install polars psutil ultralytics-thop requests)")
        return row
    SegmentationModel, nms, ops = modules
    with contextlib.redirect_stdout(open(os.devnull, "w")):
        model = SegmentationModel(f"{name}.yaml", nc=1, verbose=False).eval()
    row.params = sum(p.numel() for p in model.parameters())
    frame_h, frame_w = frame.rgb.shape[:2]
    scale = min(in_w / frame_w, in_h / frame_h)  # ultralytics' letterbox: fit, then pad to a stride multiple
    height, width = int(round(frame_h * scale)), int(round(frame_w * scale))
    pad_h, pad_w = -(-height // 32) * 32, -(-width // 32) * 32

    def pre(channels_last: bool, bf16: bool):
        x = torch.from_numpy(np.ascontiguousarray(frame.rgb)).permute(2, 0, 1).float().div_(255.0)[None]
        if (height, width) != (frame_h, frame_w):
            x = torch.nn.functional.interpolate(x, size=(height, width), mode="bilinear", align_corners=False)
        if (pad_h, pad_w) != (height, width):
            x = torch.nn.functional.pad(x, (0, pad_w - width, 0, pad_h - height), value=114 / 255)
        if channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return x.to(torch.bfloat16) if bf16 else x

    def network(x, bf16: bool):
        with torch.inference_mode():
            out = model(x)
        pred, protos = out[0]
        return pred.float(), protos.float()

    paths = {"fp32 eager": (False, False), "bf16+cl/eager": (True, True)}
    if not _bf16_fast():
        paths.pop("bf16+cl/eager")
    if cfg.fast_only and len(paths) > 1:
        paths.pop("fp32 eager")
    results = {}
    for label, (bf16, channels_last) in paths.items():
        model.to(dtype=torch.bfloat16 if bf16 else torch.float32,
                 memory_format=torch.channels_last if channels_last else torch.contiguous_format)
        x = pre(channels_last, bf16)
        ms, out = _median_ms(lambda: network(x, bf16), cfg.repeats, cfg.warmup)
        row.forward_ms[label] = ms
        results[label] = (out, bf16, channels_last)
    if _has_openvino():  # Ultralytics' own recommendation for Intel CPUs (its `export(format="openvino")`)
        model.to(dtype=torch.float32, memory_format=torch.contiguous_format)
        bf16 = _bf16_fast()
        label = f"{'bf16' if bf16 else 'fp32'}/openvino"
        run = _openvino_network(_YoloOutputs(model).eval(), pre(False, False), bf16)
        x = pre(False, False)
        ms, out = _median_ms(lambda: run(x), cfg.repeats, cfg.warmup)
        row.forward_ms[label] = ms
        results[label] = (out, False, False)
        pre_for = {label: (False, False)}
    else:
        pre_for = {}
    best = min(results, key=lambda k: row.forward_ms[k])
    (pred, protos), bf16, channels_last = results[best]
    row.path, row.dtype = best, "bf16" if (bf16 or best.startswith("bf16")) else "fp32"
    if best in pre_for:  # the exported graph takes fp32 NCHW input
        bf16, channels_last = pre_for[best]
    model.to(dtype=torch.float32, memory_format=torch.contiguous_format)
    row.gflops = _flops(lambda: model(pre(False, False))) / 1e9
    pre_ms, _ = _median_ms(lambda: pre(channels_last, bf16), cfg.repeats, cfg.warmup)

    def post():
        det = nms.non_max_suppression(pred, 0.0, 0.7, max_det=cfg.detections, nc=1)[0]
        if len(det) == 0:
            return np.zeros((0, height, width), bool)
        masks = ops.process_mask(protos[0], det[:, 6:], det[:, :4], (pad_h, pad_w), upsample=True)[:, :height, :width]
        if (height, width) != (frame_h, frame_w):  # back to the frame, as Results.masks are scaled for use
            masks = torch.nn.functional.interpolate(masks[None].float(), size=(frame_h, frame_w), mode="bilinear",
                                                    align_corners=False)[0]
        return (masks > 0.5).cpu().numpy()

    post_ms, masks = _median_ms(post, cfg.repeats, cfg.warmup)
    row.detections = len(masks)
    row.stages_ms = {"preprocess": pre_ms, "model": row.forward_ms[best], "postprocess": post_ms, "localize": localize_ms}
    return row


def _has_openvino() -> bool:
    import importlib.util

    return importlib.util.find_spec("openvino") is not None


def _openvino_network(module: torch.nn.Module, example: torch.Tensor, bf16: bool) -> Callable[[torch.Tensor], Any]:
    """``module`` (tensor -> tuple of tensors) exported to ONNX and compiled by OpenVINO for the CPU."""
    import io
    import warnings

    import openvino as ov

    buffer = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module, (example,), buffer, input_names=["images"], opset_version=17, dynamo=False)
    core = ov.Core()
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "network.onnx")
        with open(path, "wb") as fh:
            fh.write(buffer.getvalue())
        compiled = core.compile_model(core.read_model(path), "CPU", {
            "INFERENCE_PRECISION_HINT": "bf16" if bf16 else "f32", "INFERENCE_NUM_THREADS": torch.get_num_threads(),
            "PERFORMANCE_HINT": "LATENCY"})
    request = compiled.create_infer_request()
    outputs = list(compiled.outputs)

    def run(x: torch.Tensor):
        result = request.infer({"images": x.detach().float().contiguous().numpy()})
        return tuple(torch.from_numpy(result[o]) for o in outputs)

    return run


class _YoloOutputs(torch.nn.Module):
    """A YOLO segmenter's eval outputs as ``(predictions, prototypes)`` for export."""

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor):
        pred, protos = self.model(x)[0]
        return pred, protos


def _bf16_fast() -> bool:
    from pomona.inference.config import cpu_bf16_support

    return any(cpu_bf16_support().values())


def bench_peer(spec: str, cfg: BenchConfig, frame, localize_ms: float) -> ModelRow:
    name, _ = parse_spec(spec, cfg.size)
    if name == "mask_rcnn_r50_fpn":
        return _peer_mask_rcnn(spec, cfg, frame, localize_ms)
    if name.startswith("yolo"):
        return _peer_yolo(spec, cfg, frame, localize_ms)
    raise ConfigError(f"unknown peer {name!r}; peers: mask_rcnn_r50_fpn, yolov8n-seg, yolov8s-seg, yolo11n-seg, ...")


# ----------------------------------------------------------------------------- memory
def _memory_child(spec: str, width: int, height: int, detections: int, backend: str = "eager") -> Dict[str, float]:
    """Run in a fresh process: build ``spec`` on its best path, infer 3 frames of ``width x height``;
    resident memory (MB) after import, after building, and the peak."""
    def rss_mb() -> float:
        try:
            with open("/proc/self/statm") as fh:
                return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
        except OSError:  # not Linux: the high-water mark is the best there is
            return _peak_rss_mb()

    after_import = rss_mb()
    torch.manual_seed(0)
    cfg = BenchConfig(size=(width, height), detections=detections, repeats=1, warmup=0)
    image = torch.rand(3, height, width)
    name, (in_w, in_h) = parse_spec(spec, (width, height))
    if name == "mask_rcnn_r50_fpn":
        import torchvision

        model = torchvision.models.detection.maskrcnn_resnet50_fpn(
            weights=None, weights_backbone=None, num_classes=2, min_size=min(in_w, in_h),
            max_size=max(in_w, in_h), box_score_thresh=0.0, box_detections_per_img=detections).eval()
        model.to(memory_format=torch.channels_last)
        bf16 = _bf16_fast()

        def infer():
            with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                model([image])
    elif name.startswith("yolo"):
        modules = _ultralytics()
        if modules is None:
            raise ModelError("ultralytics is not installed")
        with contextlib.redirect_stdout(open(os.devnull, "w")):
            model = modules[0](f"{name}.yaml", nc=1, verbose=False).eval()
        bf16 = _bf16_fast()
        scale = min(in_w / width, in_h / height)
        h, w = int(round(height * scale)), int(round(width * scale))
        x = torch.nn.functional.interpolate(image[None], size=(h, w), mode="bilinear", align_corners=False)
        x = torch.nn.functional.pad(x, (0, -(-w // 32) * 32 - w, 0, -(-h // 32) * 32 - h))
        if backend == "openvino":
            run = _openvino_network(_YoloOutputs(model).eval(), x, bf16)

            def infer():
                run(x)
        else:
            model.to(dtype=torch.bfloat16 if bf16 else torch.float32, memory_format=torch.channels_last)
            x = x.to(torch.bfloat16 if bf16 else torch.float32).contiguous(memory_format=torch.channels_last)

            def infer():
                with torch.inference_mode():
                    model(x)
    else:
        from pomona.inference import prepare_inference

        runner = prepare_inference(build_pomona_model(spec, cfg.size, detections), _fast_config(backend=backend))

        def infer():
            runner([image])
    after_build = rss_mb()
    for _ in range(3):
        infer()
    return {"after_import_mb": after_import, "after_build_mb": after_build, "peak_mb": _peak_rss_mb()}


def _peak_rss_mb() -> float:
    """This process's resident high-water mark. ``/proc/self/status`` VmHWM where there is one:
    ``getrusage``'s ``ru_maxrss`` survives ``exec`` on Linux, so a child started from a big
    process would report its parent's peak."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def measure_memory(spec: str, size: Tuple[int, int], detections: int, threads: Optional[int],
                   backend: str = "eager") -> Dict[str, float]:
    """Peak resident memory of ``spec`` inferring ``size`` frames on ``backend`` (``eager`` = the
    PyTorch fast path, or ``openvino``), in a fresh Python process."""
    code = ("import json, sys, torch; from pomona.inference.bench import _memory_child; "
            f"torch.set_num_threads({threads or torch.get_num_threads()}); "
            f"print(json.dumps(_memory_child({spec!r}, {size[0]}, {size[1]}, {detections}, {backend!r})))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=900)
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        return {"error": tail[0]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ----------------------------------------------------------------------------- driver
def run_benchmark(cfg: BenchConfig, log: Callable[[str], None] = lambda s: None) -> Dict[str, Any]:
    """Measure everything :class:`BenchConfig` asks for; a JSON-ready dict (see :func:`format_report`)."""
    from pomona.localize import localize

    for name in (parse_spec(p, cfg.size)[0] for p in cfg.peers):
        if name != "mask_rcnn_r50_fpn" and not name.startswith("yolo"):
            raise ConfigError(f"unknown peer {name!r}; peers: mask_rcnn_r50_fpn, yolov8n-seg, yolov8s-seg, "
                              "yolo11n-seg, ... (any Ultralytics *-seg.yaml)", "--peers")
    from pomona.models import list_models

    for name in (parse_spec(m, cfg.size)[0] for m in cfg.models):
        if name not in list_models():
            raise ConfigError(f"unknown model {name!r}; see `pomona model list`", "--models")
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    threads = torch.get_num_threads()
    frame, gt_masks = _bench_frame(tuple(cfg.size), cfg.seed)
    localize_ms, apples = _median_ms(lambda: localize(gt_masks, frame), cfg.repeats, cfg.warmup)
    log(f"localization of {len(gt_masks)} ground-truth apples: {localize_ms:.1f} ms")
    peaks = {"fp32": matmul_peak(torch.float32)}
    if _bf16_fast():
        peaks["bf16"] = matmul_peak(torch.bfloat16)
    log("matmul peak GFLOP/s: " + ", ".join(f"{k} {v:.0f}" for k, v in peaks.items()))
    rows: List[ModelRow] = []
    for name in cfg.models:
        log(f"timing {name} ...")
        torch.manual_seed(cfg.seed)  # random weights decide how many proposals survive: same for every run
        rows.append(bench_pomona(name, cfg, frame, gt_masks, localize_ms))
    for name in cfg.peers:
        log(f"timing peer {name} ...")
        torch.manual_seed(cfg.seed)
        rows.append(bench_peer(name, cfg, frame, localize_ms))
    for row in rows:
        if row.skipped:
            continue
        for size in cfg.memory_sizes:
            log(f"memory of {row.name} at {size[0]}x{size[1]} ...")
            backend = "openvino" if "openvino" in row.path else "eager"
            row.memory_mb[f"{size[0]}x{size[1]}"] = measure_memory(row.name, tuple(size), cfg.detections, cfg.threads,
                                                                   backend)
    # The peak is measured again after the models (clock and memory state drift on shared machines);
    # the higher of the two is the peak.
    for dtype, value in list(peaks.items()):
        again = matmul_peak(torch.float32 if dtype == "fp32" else torch.bfloat16)
        peaks[dtype] = max(value, again)
    result = {
        "frame": {"width": cfg.size[0], "height": cfg.size[1], "apples": int(len(gt_masks))},
        "threads": threads,
        "torch": torch.__version__,
        "cpu_bf16": _cpu_flags(),
        "repeats": cfg.repeats,
        "warmup": cfg.warmup,
        "detections": cfg.detections,
        "matmul_peak_gflops": peaks,
        "rows": [dataclasses.asdict(r) | {"total_ms": r.total_ms} for r in rows],
    }
    log("timing the edge model with the built-in trained weights ...")
    result["trained_edge"] = bench_trained_edge(cfg, frame, localize_ms)
    result["targets"] = evaluate_targets(result)
    return result


def bench_trained_edge(cfg: BenchConfig, frame, localize_ms: float) -> Optional[Dict[str, Any]]:
    """The built-in demo checkpoint (the edge model, trained) on the frame as deployed: its own
    input size (320x240), thresholds and stored score threshold, on the fastest path installed
    (openvino, else the eager fast path)."""
    from pomona.demo import demo_checkpoint_path
    from pomona.engine.checkpoint import load_checkpoint, model_from_checkpoint
    from pomona.inference import InferenceConfig, prepare_inference

    try:
        path = demo_checkpoint_path()
    except ModelError:
        return None
    data = load_checkpoint(path)
    model = model_from_checkpoint(data, path)
    floor = float(data.get("score_threshold", 0.5))
    backend = "openvino" if _has_openvino() else "eager"  # the fastest path measured, when installed
    runner = prepare_inference(model, InferenceConfig(score_floor=floor, backend=backend))
    image = _to_tensor(frame.rgb)
    x, image_sizes, original_sizes = runner.preprocess([image])
    model_ms, outputs = _median_ms(lambda: runner.run_network(x), cfg.repeats, cfg.warmup)

    def post():
        out = runner.postprocess(outputs, tuple(x.shape[-2:]), image_sizes, original_sizes)[0]
        return _masks_to_numpy(out["masks"])

    post_ms, masks = _median_ms(post, cfg.repeats, cfg.warmup)
    return {"name": f"{EDGE_MODEL} (built-in demo weights, input {x.shape[-1]}x{x.shape[-2]})", "path": runner.config.label(), "score_threshold": floor,
            "detections": int(len(masks)), "median_mask_px": float(np.median(masks.reshape(len(masks), -1).sum(1)))
            if len(masks) else 0.0, "stages_ms": {"model": model_ms, "postprocess": post_ms, "localize": localize_ms}}


def _cpu_flags() -> Dict[str, bool]:
    from pomona.inference.config import cpu_bf16_support

    return cpu_bf16_support()


def evaluate_targets(result: Dict[str, Any]) -> List[Dict[str, Any]]:
    """The issue's targets against the measured rows: ratios, met or not, and by how much."""
    rows = {r["name"]: r for r in result["rows"] if not r.get("skipped")}
    out = []
    for ours, peer, required in TARGETS:
        if ours in rows and peer in rows:
            ratio = rows[peer]["total_ms"] / rows[ours]["total_ms"]
            forward = rows[peer]["stages_ms"]["model"] / rows[ours]["stages_ms"]["model"]
            out.append({"target": f"{ours} at least {required:g}x faster than {peer} (end to end)",
                        "ratio": ratio, "required": required, "met": ratio >= required,
                        "shortfall": None if ratio >= required else required / ratio,
                        # weight-independent: the peers' post-processing depends on their random weights
                        "forward_ratio": forward})
    for name, row in rows.items():
        if row["family"] != "pomona" or not row.get("gflops"):
            continue
        peak = result["matmul_peak_gflops"].get(row["dtype"])
        achieved = row["gflops"] / (row["stages_ms"]["model"] / 1e3)
        fraction = achieved / peak if peak else None
        out.append({"target": f"{name} forward at >= {PEAK_FRACTION_TARGET:.0%} of the {row['dtype']} matmul peak",
                    "ratio": fraction, "required": PEAK_FRACTION_TARGET,
                    "met": fraction is not None and fraction >= PEAK_FRACTION_TARGET,
                    "shortfall": None if fraction is None or fraction >= PEAK_FRACTION_TARGET
                    else PEAK_FRACTION_TARGET / fraction, "achieved_gflops": achieved})
    return out


def format_report(result: Dict[str, Any]) -> str:
    """The benchmark as plain-text tables."""
    frame = result["frame"]
    peaks = result["matmul_peak_gflops"]
    lines = [
        f"frame {frame['width']}x{frame['height']} RGB-D (synthetic, {frame['apples']} apples); networks take it at "
        f"that native size unless the name says @WxH; torch {result['torch']}, {result['threads']} threads; medians of {result['repeats']} "
        f"runs after {result['warmup']} warm-up; every model returns its top {result['detections']} instances",
        "matmul peak (2048^3): " + ", ".join(f"{k} {v:.0f} GFLOP/s" for k, v in peaks.items()),
        "",
        f"{'model':<26} {'path':<26} {'pre':>6} {'model':>8} {'post':>7} {'local':>6} {'total':>8} "
        f"{'dets':>4} {'params':>7} {'GFLOP':>6} {'GFLOP/s':>8} {'%peak':>6}",
    ]
    rows = result["rows"]
    for r in rows:
        if r.get("skipped"):
            lines.append(f"{r['name']:<26} skipped: {r['skipped']}")
            continue
        s = r["stages_ms"]
        achieved = r["gflops"] / (s["model"] / 1e3) if r.get("gflops") else None
        peak = peaks.get(r["dtype"])
        lines.append(
            f"{r['name'] + (' *' if r.get('weights') != 'random' else ''):<26} {r['path']:<26} {s['preprocess']:6.1f} {s['model']:8.1f} {s['postprocess']:7.1f} "
            f"{s['localize']:6.1f} {r['total_ms']:8.1f} {r['detections']:4d} {r['params'] / 1e6:6.2f}M "
            f"{r['gflops']:6.1f} {achieved:8.0f} {100 * achieved / peak if peak else float('nan'):5.0f}%")
    if any(r.get("weights", "random") != "random" for r in rows):
        lines.append("  * trained weights (the built-in demo model); every other row has random weights")
    lines += ["", "forward (ms) per path tried:"]
    for r in rows:
        if not r.get("skipped"):
            lines.append(f"  {r['name']:<26} " + ", ".join(f"{k} {v:.1f}" for k, v in r["forward_ms"].items()))
    done = [r for r in rows if not r.get("skipped")]
    if done:
        lines += ["", "end-to-end latency ratios (column / row; > 1: the row is faster):"]
        lines.append(f"  {'':<26} " + " ".join(f"{'#' + str(i + 1):>6}" for i in range(len(done))))
        for i, a in enumerate(done):
            lines.append(f"  {'#' + str(i + 1) + ' ' + a['name']:<26} "
                         + " ".join(f"{b['total_ms'] / a['total_ms']:6.2f}" for b in done))
    lines += ["", "targets:"]
    for t in result["targets"]:
        verdict = "met" if t["met"] else (f"MISSED by {t['shortfall']:.3f}x" if t.get("shortfall") else "MISSED")
        extra = f"; forward alone {t['forward_ratio']:.3f}" if "forward_ratio" in t else ""
        lines.append(f"  {t['target']}: {t['ratio']:.3f} (need {t['required']:g}) -> {verdict}{extra}")
    profiled = [r for r in done if r.get("profile")]
    if profiled:
        lines += ["", "where the forward time goes (pomona models, PyTorch eager fast path; FLOPs of the unprepared network):"]
        for r in profiled:
            lines.append(f"  {r['name']}: " + ", ".join(
                f"{p['part']} {p['ms']:.1f} ms / {p['gflops']:.1f} GFLOP" for p in r["profile"]))
    trained = result.get("trained_edge")
    if trained:
        st = trained["stages_ms"]
        lines += ["", f"{trained['name']}, as deployed (score >= {trained['score_threshold']:.3f}, {trained['path']}): "
                      f"model {st['model']:.1f} ms, post-processing {st['postprocess']:.1f} ms for "
                      f"{trained['detections']} apples (median mask {trained['median_mask_px']:.0f} px)"]
    mem = [r for r in done if r.get("memory_mb")]
    if mem:
        lines += ["", "peak resident memory of a fresh process inferring on the row's path (openvino or PyTorch; "
                      "MB; after import / after build / peak):"]
        for r in mem:
            cells = []
            for size, m in r["memory_mb"].items():
                cells.append(f"{size}: " + (m["error"] if "error" in m else
                                            f"{m['after_import_mb']:.0f} / {m['after_build_mb']:.0f} / {m['peak_mb']:.0f}"))
            lines.append(f"  {r['name']:<26} " + "; ".join(cells))
    return "\n".join(lines)
