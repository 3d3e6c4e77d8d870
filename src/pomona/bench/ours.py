"""Timing pomona's own SOLOv2 models, stage by stage, on every inference path."""

from __future__ import annotations

import statistics
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import torch

from pomona.engine.flops import count_flops, count_flops_by_module
from pomona.engine.checkpoint import inference_state, load_checkpoint, load_state_into
from pomona.errors import CheckpointError, ConfigError, ModelError
from pomona.bench.common import (
    CANDIDATES_PER_DETECTION, EDGE_MODEL, BenchConfig, _fast_config, _has_openvino, _masks_to_numpy,
    _median_ms, ModelRow, parse_spec, _to_tensor
)


def build_pomona_model(spec: str, size: Tuple[int, int], detections: int, weights: str = "trained",
                       checkpoint: Optional[str] = None):
    """Model ``spec`` (``name[@WxH]``) for ``size`` frames, made to return its top ``detections`` instances.

    ``checkpoint`` (a ``pomona train`` checkpoint or exported weights of model ``name``) gives the
    model those trained weights, built with the settings the checkpoint stores (scale ranges, grid
    reference, position prior), whatever ``weights`` says. Otherwise, with ``weights="trained"`` a
    model of the built-in model's architecture (its checkpoint's ``model_name``) is built as that
    checkpoint stores it and gets its weights: its masks are apple-sized, so post-processing does
    realistic work (random weights give masks of a third of the frame). Every other model, and
    every model with ``weights="random"``, has random weights (no weights are needed for timing).
    ``model.pomona_weights`` says which it got.
    """
    from pomona.models import build_model
    from pomona.models.solov2 import SOLOv2
    from pomona.models.solov2.postprocess import PostprocessConfig

    name, (width, height) = parse_spec(spec, size)
    kwargs: Dict[str, Any] = {"min_size": min(width, height), "max_size": max(width, height)}
    if "lite" in name or "edge" in name:  # (EfficientNet-Lite trunks: no ImageNet weights needed for timing)
        kwargs["pretrained"] = False
    source = None  # (checkpoint dict, path, what the row says)
    if checkpoint is not None:
        path = Path(checkpoint)
        source = (checked_checkpoint(name, path), path, f"trained checkpoint ({path})")
    elif weights == "trained":
        builtin = _builtin_weights(name)
        if builtin is not None:
            source = (*builtin, f"built-in weights ({builtin[1].name})")
    model, random_because = None, ""
    if source is not None:
        data, path, label = source
        model = build_model(name, **{**_stored_kwargs(data), **kwargs}).eval()
        try:
            load_state_into(model, inference_state(data), path)
            model.pomona_weights = label
        except CheckpointError as exc:
            if checkpoint is not None:  # the user's checkpoint must fit; the built-in one may not
                raise
            model, random_because = None, f" (the built-in weights do not load: {exc})"
    if model is None:
        model = build_model(name, **kwargs).eval()
        model.pomona_weights = "random" + random_because
    if not isinstance(model, SOLOv2):
        raise ConfigError(f"{name} is not a SOLOv2 model; pass R-CNN and YOLACT baselines as peers")
    model.test_cfg = PostprocessConfig(score_thr=0.0, update_thr=0.0, nms_pre=CANDIDATES_PER_DETECTION * detections,
                                       max_per_img=detections)
    return model


def checked_checkpoint(name: str, path: Path) -> Dict[str, Any]:
    """The checkpoint at ``path``, read safely; a :class:`CheckpointError` naming the file unless it
    holds weights of model ``name``."""
    data = load_checkpoint(path)
    if data.get("model_name") != name:
        raise CheckpointError(f"holds weights of {data.get('model_name')!r}, not of {name!r}", path)
    return data


def _stored_kwargs(data: Dict[str, Any]) -> Dict[str, Any]:
    """A checkpoint's model settings, less the input size and test settings the benchmark sets."""
    return {k: v for k, v in (data.get("model_kwargs") or {}).items() if k not in ("min_size", "max_size", "test_cfg")}


def _builtin_weights(name: str):
    """``(checkpoint dict, path)`` of the built-in model when its architecture is ``name``, else None."""
    from pomona.resources import builtin_model_path

    try:
        path = builtin_model_path()
        data = load_checkpoint(path)
    except (ModelError, CheckpointError):
        return None
    return (data, path) if data.get("model_name") == name else None


def _profile_solov2(runner, x: torch.Tensor, repeats: int, reference: torch.nn.Module,
                    x_reference: torch.Tensor) -> List[Dict[str, Any]]:
    """Forward time per part of a prepared SOLOv2 network, FLOPs per part counted on the unprepared
    ``reference`` network (the flop counter does not see oneDNN's fused kernels)."""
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
    per_module = count_flops_by_module(lambda: reference(x_reference), depth=2)
    flops = {}
    for key in parts:
        names = [n for n in per_module if n.split(".")[-1] == key and n.count(".") == 1]
        flops[key] = per_module[names[0]] if names else 0
    return [{"part": k, "ms": statistics.median(times[k]) * 1e3, "gflops": flops[k] / 1e9} for k in parts]


def bench_pomona(name: str, cfg: BenchConfig, frame, gt_masks: np.ndarray, localize_ms: float) -> ModelRow:
    from pomona.inference import REFERENCE, prepare_inference

    checkpoint = (cfg.checkpoints or {}).get(parse_spec(name, cfg.size)[0])
    model = build_pomona_model(name, cfg.size, cfg.detections, cfg.weights, checkpoint)
    row = ModelRow(name, "pomona", params=sum(p.numel() for p in model.parameters()), weights=model.pomona_weights,
                   weights_file=checkpoint)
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
    row.gflops = count_flops(lambda: reference_net(x_reference)) / 1e9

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


def bench_trained_edge(cfg: BenchConfig, frame, localize_ms: float) -> Optional[Dict[str, Any]]:
    """The built-in demo checkpoint (the edge model, trained) on the frame as deployed: its own
    input size (320x240), thresholds and stored score threshold, on the fastest path installed
    (openvino, else the eager fast path)."""
    from pomona.resources import builtin_model_path as demo_checkpoint_path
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
