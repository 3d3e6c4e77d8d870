"""The peers: torchvision's Mask R-CNN R50-FPN, pomona's YOLACT (the segmentation paper's fastest
comparison row) and Ultralytics YOLO segmenters (benchmark-only)."""

from __future__ import annotations

import contextlib
import os
import tempfile
from typing import Any, Callable

import numpy as np
import torch

from pomona.engine.flops import count_flops
from pomona.errors import ConfigError
from pomona.bench.common import (
    CANDIDATES_PER_DETECTION, BenchConfig, _bf16_fast, _eager_paths, _has_openvino, _masks_to_numpy, _median_ms,
    ModelRow, parse_spec, _to_tensor, _transformed,
)


def _peer_mask_rcnn(spec: str, cfg: BenchConfig, frame, localize_ms: float) -> ModelRow:
    """torchvision's Mask R-CNN R50-FPN on eager, onnxruntime and OpenVINO paths (:mod:`pomona.bench.mask_rcnn`)."""
    from pomona.bench.mask_rcnn import peer_mask_rcnn

    return peer_mask_rcnn(spec, cfg, frame, localize_ms)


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


def _peer_yolo(spec: str, cfg: BenchConfig, frame, localize_ms: float,
               log: Callable[[str], None] = lambda s: None) -> ModelRow:
    row = ModelRow(spec, "peer")
    name, (in_w, in_h) = parse_spec(spec, cfg.size)
    modules = _ultralytics()
    if modules is None:
        row.skipped = ("ultralytics is not installed (benchmark-only: pip install --no-deps ultralytics && "
                       "pip install polars psutil ultralytics-thop requests)")
        return row
    SegmentationModel = modules[0]
    with contextlib.redirect_stdout(open(os.devnull, "w")):
        model = SegmentationModel(f"{name}.yaml", nc=1, verbose=False).eval()
    if cfg.weights == "trained":  # else the seeded random init
        from pomona.bench.peer_weights import load_trained_yolo

        row.weights, row.weights_file = load_trained_yolo(model, name, cfg.peer_recipe, cfg.peer_cache, log)
    row.params = sum(p.numel() for p in model.parameters())
    pre, post = yolo_pipeline(frame.rgb, in_w, in_h, cfg.detections, modules)

    def network(x, bf16: bool):
        with torch.inference_mode():
            out = model(x)
        pred, protos = out[0]
        return pred.float(), protos.float()

    paths = _eager_paths(cfg, "bf16+cl/eager")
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
    row.gflops = count_flops(lambda: model(pre(False, False))) / 1e9
    pre_ms, _ = _median_ms(lambda: pre(channels_last, bf16), cfg.repeats, cfg.warmup)
    post_ms, masks = _median_ms(lambda: post(pred, protos), cfg.repeats, cfg.warmup)
    row.detections = len(masks)
    row.stages_ms = {"preprocess": pre_ms, "model": row.forward_ms[best], "postprocess": post_ms, "localize": localize_ms}
    return row


def yolo_pipeline(rgb: np.ndarray, in_w: int, in_h: int, detections: int, modules=None):
    """A YOLO segmenter's stages around its network for an ``rgb`` frame (uint8 [H, W, 3]) and a
    ``in_w x in_h`` network input: ``pre(channels_last, bf16)`` -> the letterboxed input (Ultralytics'
    letterbox: fit, then pad to a stride multiple) and ``post(pred, protos)`` -> bool masks
    [N, H, W] at the frame's size, as ``Results.masks`` are scaled for use. NMS gets the candidate
    budget SOLOv2 gets (``nms_pre``): the top ``CANDIDATES_PER_DETECTION x detections`` boxes."""
    _, nms, ops = modules or _ultralytics()
    frame_h, frame_w = rgb.shape[:2]
    scale = min(in_w / frame_w, in_h / frame_h)
    height, width = int(round(frame_h * scale)), int(round(frame_w * scale))
    pad_h, pad_w = -(-height // 32) * 32, -(-width // 32) * 32

    def pre(channels_last: bool = False, bf16: bool = False) -> torch.Tensor:
        x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float().div_(255.0)[None]
        if (height, width) != (frame_h, frame_w):
            x = torch.nn.functional.interpolate(x, size=(height, width), mode="bilinear", align_corners=False)
        if (pad_h, pad_w) != (height, width):
            x = torch.nn.functional.pad(x, (0, pad_w - width, 0, pad_h - height), value=114 / 255)
        if channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return x.to(torch.bfloat16) if bf16 else x

    def post(pred: torch.Tensor, protos: torch.Tensor) -> np.ndarray:
        det = nms.non_max_suppression(pred, 0.0, 0.7, max_det=detections, nc=1,
                                      max_nms=CANDIDATES_PER_DETECTION * detections)[0]
        if len(det) == 0:
            return np.zeros((0, frame_h, frame_w), bool)
        masks = ops.process_mask(protos[0], det[:, 6:], det[:, :4], (pad_h, pad_w), upsample=True)[:, :height, :width]
        if (height, width) != (frame_h, frame_w):
            masks = torch.nn.functional.interpolate(masks[None].float(), size=(frame_h, frame_w), mode="bilinear",
                                                    align_corners=False)[0]
        return (masks > 0.5).cpu().numpy()

    return pre, post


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


def _peer_yolact(spec: str, cfg: BenchConfig, frame, localize_ms: float) -> ModelRow:
    """A pomona YOLACT model (random weights), timed like Mask R-CNN: its transform, the network
    forward, then box decoding, Fast NMS and mask assembly / paste-back to numpy masks."""
    from pomona.models import build_model
    from pomona.models.yolact.postprocess import PostprocessConfig, predict_batch

    name, (width, height) = parse_spec(spec, cfg.size)
    model = build_model(name, min_size=min(width, height), max_size=max(width, height),
                        test_cfg=PostprocessConfig(score_thr=0.0, max_per_img=cfg.detections)).eval()
    row = ModelRow(spec, "peer", params=sum(p.numel() for p in model.parameters()))
    image = _to_tensor(frame.rgb)
    original = [tuple(image.shape[-2:])]

    def pre(channels_last: bool):
        return _transformed(model, image, channels_last)

    def network(x: torch.Tensor, bf16: bool):
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = model.network(x)
        return [t.float() for t in out[:4]]  # the semantic logits are a training output

    results = {}
    for label, (bf16, channels_last) in _eager_paths(cfg, "bf16+cl/eager (autocast)").items():
        model.to(memory_format=torch.channels_last if channels_last else torch.contiguous_format)
        images = pre(channels_last)
        ms, out = _median_ms(lambda: network(images.tensors, bf16), cfg.repeats, cfg.warmup)
        row.forward_ms[label] = ms
        results[label] = (images, out, bf16, channels_last)
    best = min(results, key=lambda k: row.forward_ms[k])
    images, out, bf16, channels_last = results[best]
    row.path, row.dtype = best, "bf16" if bf16 else "fp32"
    model.to(memory_format=torch.contiguous_format)
    x_fp32 = images.tensors.float().contiguous()
    row.gflops = count_flops(lambda: model.network(x_fp32)) / 1e9
    model.to(memory_format=torch.channels_last if channels_last else torch.contiguous_format)
    pre_ms, _ = _median_ms(lambda: pre(channels_last), cfg.repeats, cfg.warmup)
    anchors = model.anchors_for(tuple(images.tensors.shape[-2:]))

    def post():
        with torch.inference_mode():
            result = predict_batch(*out, anchors, box_coder=model.box_coder, proto_stride=model.network.proto_stride,
                                   image_sizes=images.image_sizes, original_sizes=original, cfg=model.test_cfg)[0]
        return _masks_to_numpy(result["masks"])

    post_ms, masks = _median_ms(post, cfg.repeats, cfg.warmup)
    row.detections = len(masks)
    row.stages_ms = {"preprocess": pre_ms, "model": row.forward_ms[best], "postprocess": post_ms, "localize": localize_ms}
    return row


def is_peer(name: str) -> bool:
    """Whether ``name`` (without ``@WxH``) is a peer :func:`bench_peer` can time."""
    return name == "mask_rcnn_r50_fpn" or name.startswith(("yolact_", "yolo"))


PEER_NAMES = "mask_rcnn_r50_fpn, yolact_r50_fpn, yolov8n-seg, yolov8s-seg, yolo11n-seg, ... (any Ultralytics *-seg.yaml)"


def bench_peer(spec: str, cfg: BenchConfig, frame, localize_ms: float,
               log: Callable[[str], None] = lambda s: None) -> ModelRow:
    name, _ = parse_spec(spec, cfg.size)
    if name == "mask_rcnn_r50_fpn":
        return _peer_mask_rcnn(spec, cfg, frame, localize_ms)
    if name.startswith("yolact_"):
        return _peer_yolact(spec, cfg, frame, localize_ms)
    if name.startswith("yolo"):
        return _peer_yolo(spec, cfg, frame, localize_ms, log)
    raise ConfigError(f"unknown peer {name!r}; peers: {PEER_NAMES}")
