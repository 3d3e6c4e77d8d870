"""Peak resident memory of inference, each model in a fresh Python process."""

from __future__ import annotations

import contextlib
import json
import os
import resource
import subprocess
import sys
from typing import Any, Dict, Optional, Tuple

import torch

from pomona.errors import ModelError
from pomona.bench.ours import build_pomona_model
from pomona.bench.peers import _openvino_network, _ultralytics, _YoloOutputs, yolo_pipeline
from pomona.bench.common import BenchConfig, _bench_frame, _bf16_fast, _fast_config, _to_tensor, parse_spec
from pomona.utils.memory import release_free_heap


def _memory_child(spec: str, width: int, height: int, detections: int, backend: str = "eager",
                  weights: str = "trained", weights_file: Optional[str] = None, seed: int = 0) -> Dict[str, float]:
    """Run in a fresh process: build ``spec`` on its best path and infer the benchmark's synthetic
    frame (``seed``) at ``width x height`` 4 times, each row with its own pre- and post-processing
    (as timed; localization is not part of it). Resident memory (MB) after import, after building,
    the process's peak, and (where Linux lets the high-water mark be reset) the peak while
    inferring the frames after the first: pomona's exported paths export for the input size at the
    first frame, YOLO's at build, and the freed heap of exporting is given back before the reset
    (:func:`release_free_heap`), so every row is measured as if its graph had been exported
    offline. ``weights`` as :attr:`BenchConfig.weights`; a YOLO row loads its trained weights from
    ``weights_file``, a pomona row its trained checkpoint."""
    def rss_mb() -> float:
        try:
            with open("/proc/self/statm") as fh:
                return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
        except OSError:  # not Linux: the high-water mark is the best there is
            return _peak_rss_mb()

    after_import = rss_mb()
    torch.manual_seed(0)
    cfg = BenchConfig(size=(width, height), detections=detections, repeats=1, warmup=0)
    frame, _ = _bench_frame((width, height), seed)
    image = _to_tensor(frame.rgb)
    name, (in_w, in_h) = parse_spec(spec, (width, height))
    if name == "mask_rcnn_r50_fpn" and backend in ("onnxruntime", "openvino"):
        from pomona.bench.mask_rcnn import build_mask_rcnn, export_mask_rcnn, exported_runner

        model = build_mask_rcnn(in_w, in_h, detections)
        with torch.inference_mode():
            batch, _ = model.transform([image])
        graph = export_mask_rcnn(model, batch.tensors, batch.image_sizes[0])
        run = exported_runner(graph, backend, "bf16" if backend == "openvino" and _bf16_fast() else "fp32")
        transform = model.transform
        del graph, model  # deployed, only the runtime's copy of the weights stays

        def infer():  # the row's stages: transform, the exported network, paste-back
            with torch.inference_mode():
                images, _ = transform([image])
                transform.postprocess(run(images.tensors), images.image_sizes, [(height, width)])
    elif name == "mask_rcnn_r50_fpn":
        from pomona.bench.mask_rcnn import build_mask_rcnn

        model = build_mask_rcnn(in_w, in_h, detections)
        model.to(memory_format=torch.channels_last)
        bf16 = _bf16_fast()

        def infer():
            with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                model([image])
    elif name.startswith("yolact_"):
        from pomona.models import build_model
        from pomona.models.yolact.postprocess import PostprocessConfig

        model = build_model(name, min_size=min(in_w, in_h), max_size=max(in_w, in_h),
                            test_cfg=PostprocessConfig(score_thr=0.0, max_per_img=detections)).eval()
        model.to(memory_format=torch.channels_last)
        bf16 = _bf16_fast()

        def infer():
            with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                model([image])
    elif name.startswith("yolo"):
        modules = _ultralytics()
        if modules is None:
            raise ModelError("ultralytics is not installed")
        # Ultralytics' predictor imports torchvision before its first frame (AutoBackend.warmup, for
        # NMS models such as YOLOv8), so its NMS is torchvision's: the same libraries as pomona's rows.
        import torchvision  # noqa: F401

        with contextlib.redirect_stdout(open(os.devnull, "w")):
            model = modules[0](f"{name}.yaml", nc=1, verbose=False).eval()
        if weights_file:
            from pomona.bench.peer_weights import load_weights_file

            load_weights_file(model, name, weights_file)
        bf16 = _bf16_fast()
        pre, post = yolo_pipeline(frame.rgb, in_w, in_h, detections, modules)
        if backend == "openvino":
            run = _openvino_network(_YoloOutputs(model).eval(), pre(), bf16)

            def infer():
                post(*run(pre()))
        else:
            model.to(dtype=torch.bfloat16 if bf16 else torch.float32, memory_format=torch.channels_last)

            def infer():
                with torch.inference_mode():
                    pred, protos = model(pre(True, bf16))[0]
                post(pred.float(), protos.float())
    else:
        from pomona.inference import prepare_inference

        model = build_pomona_model(spec, cfg.size, detections, weights, weights_file)
        runner = prepare_inference(model, _fast_config(backend=backend))

        def infer():
            runner([image])
    after_build = rss_mb()
    infer()  # the first frame: exported paths that export per input size (pomona's) do it now
    first_peak = _peak_rss_mb()
    release_free_heap()
    reset = _reset_peak_rss()
    for _ in range(3):
        infer()
    out = {"after_import_mb": after_import, "after_build_mb": after_build, "peak_mb": max(first_peak, _peak_rss_mb())}
    if reset:
        out["inference_peak_mb"] = _peak_rss_mb()
    return out


def _reset_peak_rss() -> bool:
    """Reset this process's resident high-water mark to its current size (Linux: ``5`` to
    ``/proc/self/clear_refs``); False where that is not possible."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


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
                   backend: str = "eager", weights: str = "trained",
                   weights_file: Optional[str] = None, seed: int = 0) -> Dict[str, float]:
    """Peak resident memory of ``spec`` inferring ``size`` frames on ``backend`` (``eager`` = the
    PyTorch fast path, ``openvino``, or for Mask R-CNN also ``onnxruntime``), in a fresh Python
    process (an exported path's peak includes exporting the graph in that process)."""
    code = ("import json, sys, torch; from pomona.bench.memory import _memory_child; "
            f"torch.set_num_threads({threads or torch.get_num_threads()}); "
            f"print(json.dumps(_memory_child({spec!r}, {size[0]}, {size[1]}, {detections}, {backend!r}, "
            f"{weights!r}, {weights_file!r}, {seed!r})))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=900)
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        return {"error": tail[0]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def memory_backends(path: str) -> Tuple[str, ...]:
    """The backends whose memory a row is measured on: the one of its timed ``path`` (a label such as
    ``fp32/openvino``, ``fp32/onnxruntime`` or ``fp32 eager``) and PyTorch eager."""
    timed = next((b for b in ("openvino", "onnxruntime") if path.endswith("/" + b)), "eager")
    return (timed,) if timed == "eager" else (timed, "eager")


def leanest(measured: Dict[str, Dict[str, Any]]) -> Dict[str, Any]:
    """Of ``{backend: measure_memory(...)}``, the measurement with the lowest peak while inferring
    (else process peak), with ``backend`` (which one) and ``paths`` (``{backend: that peak}``, or the
    error) added; the first error when every backend failed."""
    def peak(m: Dict[str, Any]) -> float:
        return m.get("inference_peak_mb", m["peak_mb"])

    ok = {b: m for b, m in measured.items() if "error" not in m}
    paths = {b: (m["error"] if "error" in m else peak(m)) for b, m in measured.items()}
    if not ok:
        return {**next(iter(measured.values())), "paths": paths}
    backend = min(ok, key=lambda b: peak(ok[b]))
    return {**ok[backend], "backend": backend, "paths": paths}
