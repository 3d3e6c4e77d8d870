"""End-to-end CPU latency of RGB-D frame -> picking points, against the peers users would pick instead.

Used by ``pomona bench`` and ``benchmarks/latency.py``. For every model, in one process and run:

* **stages**, each the median of ``repeats`` runs after ``warmup`` runs: ``preprocess`` (uint8
  frame -> normalised padded tensor), ``model`` (the network forward; for Mask R-CNN everything
  up to its mask head, RPN and box NMS included), ``postprocess`` (SOLOv2: Matrix NMS, mask
  paste-back, boxes; Mask R-CNN: pasting masks into the image; YOLACT: box decoding, Fast NMS,
  mask assembly and paste-back; YOLO: NMS and prototype masks; all ending in numpy bool masks) and ``localize`` (:func:`pomona.localize.localize`, model-independent,
  timed on the frame's ground-truth apple masks and added to every row);
* **equal work**: every model is made to return its top ``detections`` instances (score
  thresholds 0), so post-processing does the same amount of work whatever the weights. SOLOv2 sends
  ``4 x detections`` grid cells to Matrix NMS, the upper end of what the trained demo model does per apple, and
  YOLO the same number of its highest-scoring boxes to its NMS (Ultralytics' ``max_nms``: at a score
  threshold of 0 its NMS would otherwise take every anchor, hundreds of ms at 640x480); Mask R-CNN and
  YOLACT run their own NMS over all their proposals / anchors;
* **weights** (``weights``, ``pomona bench --weights``; every row says which it used): random
  weights make masks far larger than apples (SOLOv2: about a third of the frame, against ~1-2k
  pixels for a trained model's apple) and YOLO boxes nearly all full-frame, so post-processing
  time then depends on the initialisation. With ``trained`` (the default) rows of the built-in
  model's architecture use the built-in weights, and the YOLO peers weights that Ultralytics
  trained briefly on synthetic scenes (:mod:`pomona.bench.peer_weights`: cached outside the
  repository, trained when absent), so both sides post-process realistic detections; a pomona
  model given a trained checkpoint (``checkpoints``, ``pomona bench --checkpoint NAME=PATH``) runs
  with it; the other rows (Mask R-CNN, YOLACT, other SOLOv2 models) stay random, seeded (``seed``)
  so a run is reproducible. The demo model is also timed as deployed, with its own thresholds
  (``trained_edge``), and every target is also given as a forward-only ratio, which no weights affect;
* **paths**: each model is timed fp32 eager and on its fast path (bf16 + channels_last + fused
  BatchNorm when the CPU has bf16 units), exported to OpenVINO where it is installed (Mask R-CNN
  also to onnxruntime: :mod:`pomona.bench.mask_rcnn` says what its graph holds), and its best is
  used for the end-to-end figure; a path that cannot run says why in the row (``path_errors``);
* **efficiency**: network FLOPs (``torch.utils.flop_counter``, 2 x multiply-adds) over the
  forward time, against the matmul peak of the CPU it runs on, measured in the same run for the same dtype;
* **profile**: for pomona's models, the forward split into backbone / neck / mask branch / head
  with the FLOPs of each, so a missed target shows where the time goes;
* **memory**: peak resident memory of a fresh process running the model at each size (optional):
  the process's peak (exporting the graph included, on an exported path) and the peak while
  inferring after a first frame (the high-water mark reset then, where Linux allows it), which a
  deployment that loads an exported graph sees. Each row is measured on the path its timing picked
  and on PyTorch eager, and reports the leaner (``backend`` says which, ``paths`` the peak of each):
  which path is fastest can change between runs when two are close, and a user short of memory
  would pick the leaner one.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, List

import torch

from pomona.errors import ConfigError
from pomona.bench.common import (
    DEFAULT_MODELS, DEFAULT_PEERS, EDGE_DESIGN, EDGE_MODEL, EDGE_SHIPPED, MEMORY_TARGETS, PAPER_MODEL, TARGETS,
    BenchConfig, ModelRow,
    _bench_frame, _bf16_fast, _median_ms, cpu_description, cpu_flags, matmul_peak, parse_spec,
)
from pomona.bench.memory import leanest, measure_memory, memory_backends
from pomona.bench.ours import bench_pomona, bench_trained_edge, build_pomona_model, checked_checkpoint
from pomona.bench.peers import PEER_NAMES, bench_peer, is_peer
from pomona.bench.report import evaluate_targets, format_report

__all__ = ["BenchConfig", "ModelRow", "run_benchmark", "format_report", "evaluate_targets", "matmul_peak",
           "parse_spec", "measure_memory", "build_pomona_model", "PAPER_MODEL", "EDGE_MODEL", "EDGE_SHIPPED",
           "EDGE_DESIGN", "DEFAULT_MODELS", "DEFAULT_PEERS", "TARGETS", "MEMORY_TARGETS"]


def run_benchmark(cfg: BenchConfig, log: Callable[[str], None] = lambda s: None) -> Dict[str, Any]:
    """Measure everything :class:`BenchConfig` asks for; a JSON-ready dict (see :func:`format_report`)."""
    from pomona.localize import localize

    for name in (parse_spec(p, cfg.size)[0] for p in cfg.peers):
        if not is_peer(name):
            raise ConfigError(f"unknown peer {name!r}; peers: {PEER_NAMES}", "--peers")
    from pomona.models import list_models

    for name in (parse_spec(m, cfg.size)[0] for m in cfg.models):
        if name not in list_models():
            raise ConfigError(f"unknown model {name!r}; see `pomona model list`", "--models")
    if cfg.weights not in ("trained", "random"):
        raise ConfigError(f"weights must be 'trained' or 'random', got {cfg.weights!r}", "--weights")
    benched = {parse_spec(m, cfg.size)[0] for m in cfg.models}
    for name, path in (cfg.checkpoints or {}).items():  # before any timing: a wrong name or path fails now
        if name not in benched:
            raise ConfigError(f"checkpoint for {name!r}, which is not among the models timed "
                              f"({', '.join(sorted(benched)) or 'none'})", "--checkpoint")
        checked_checkpoint(name, path)
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    threads = torch.get_num_threads()
    from pomona.bench import peers as _peers

    if cfg.weights == "trained" and _peers._ultralytics() is not None:  # train missing peer weights now,
        from pomona.bench.peer_weights import prepare_peer_weights  # not between two timed rows

        prepare_peer_weights([parse_spec(p, cfg.size)[0] for p in cfg.peers], cfg.peer_recipe, cfg.peer_cache, log)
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
        rows.append(bench_peer(name, cfg, frame, localize_ms, log))
    for row in rows:
        if row.skipped:
            continue
        for size in cfg.memory_sizes:
            measured = {}
            for backend in memory_backends(row.path):
                log(f"memory of {row.name} at {size[0]}x{size[1]} ({backend}) ...")
                measured[backend] = measure_memory(row.name, tuple(size), cfg.detections, cfg.threads, backend,
                                                   cfg.weights, row.weights_file, cfg.seed)
            row.memory_mb[f"{size[0]}x{size[1]}"] = leanest(measured)
    # The peak is measured again after the models (clock and memory state drift on shared machines);
    # the higher of the two is the peak.
    for dtype, value in list(peaks.items()):
        again = matmul_peak(torch.float32 if dtype == "fp32" else torch.bfloat16)
        peaks[dtype] = max(value, again)
    result = {
        "frame": {"width": cfg.size[0], "height": cfg.size[1], "apples": int(len(gt_masks))},
        "threads": threads,
        "torch": torch.__version__,
        "cpu_bf16": cpu_flags(),
        "cpu": cpu_description(),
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
