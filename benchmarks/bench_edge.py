"""The edge SOLOv2 designs against ``solov2_lite0_att`` and YOLOv8n-seg on the CPU, at the same inputs.

    python benchmarks/bench_edge.py                      # 640x480 and 320x240, 1 thread, ~3-5 min
    python benchmarks/bench_edge.py --threads 2 --seconds 20 --sizes 640x480

Run it on a quiet machine. For every input size (the frame is also the network input, so both
families see the same pixels) and for every model on the best path installed -- OpenVINO when
``openvino`` is importable (bf16 where the CPU has bf16 units, else fp32), else pomona's eager fast
path and YOLO's eager forward:

* **forward**: the network alone, the models called in turn (one call each, round after round, for
  ``--seconds``), so a load change on the machine hits every model alike; median per model and its
  ratio to YOLOv8n-seg's median.
* **end to end**: synthetic RGB frame (uint8) -> pre-processing -> forward -> post-processing ending
  in numpy bool masks, interleaved the same way. Equal work: every model returns its top
  ``--detections`` instances (score thresholds 0; SOLOv2 sends 4 x that many grid cells to Matrix
  NMS, as ``pomona bench`` does). All weights are random (seeded), pomona's and YOLO's alike:
  random SOLOv2 masks are far larger than apples and random YOLO boxes are near full-frame, so
  post-processing is an upper bound on both sides. Localization is left out (it is the same for
  every model).

Prints a table per size and the ratios the targets are stated in (edge end to end <= 0.8x YOLOv8n-seg,
forward <= 1.0x). Single numbers vary with the machine; compare ratios within one run.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import sys
import time
from typing import Callable, Dict, List, Tuple

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "src"))

from pomona.bench.common import (  # noqa: E402
    CANDIDATES_PER_DETECTION, _bench_frame, _bf16_fast, _has_openvino, _masks_to_numpy, _to_tensor,
)
from pomona.bench.peers import _openvino_network, _ultralytics, _YoloOutputs  # noqa: E402

DEFAULT_MODELS = ("solov2_edge_p34", "solov2_edge_p34_att", "solov2_edge_p345", "solov2_edge_p34_slim",
                  "solov2_lite0_att")
PEER = "yolov8n-seg"

Fns = Tuple[Callable[[], object], Callable[[], object], str]  # (forward, end to end, path)


def pomona_fns(name: str, size: Tuple[int, int], image: torch.Tensor, detections: int) -> Fns:
    """Forward and end-to-end callables of a pomona SOLOv2 (random weights) on its best path."""
    from pomona.inference import InferenceConfig, prepare_inference
    from pomona.models import build_model
    from pomona.models.solov2.postprocess import PostprocessConfig

    width, height = size
    torch.manual_seed(0)
    model = build_model(name, pretrained=False, min_size=min(width, height), max_size=max(width, height)).eval()
    model.test_cfg = PostprocessConfig(score_thr=0.0, update_thr=0.0, nms_pre=CANDIDATES_PER_DETECTION * detections,
                                       max_per_img=detections)
    runner = prepare_inference(model, InferenceConfig(backend="openvino" if _has_openvino() else "eager"))
    x, _, _ = runner.preprocess([image])

    def end_to_end():
        x, image_sizes, original_sizes = runner.preprocess([image])
        outputs = runner.run_network(x)
        out = runner.postprocess(outputs, tuple(x.shape[-2:]), image_sizes, original_sizes)[0]
        return _masks_to_numpy(out["masks"])

    return (lambda: runner.run_network(x)), end_to_end, runner.config.label()


def yolo_fns(name: str, rgb: np.ndarray, detections: int) -> Fns:
    """Forward and end-to-end callables of an Ultralytics segmenter (random weights), as ``pomona bench``
    times it: the frame at its size padded to a multiple of 32 (114 grey), NMS, prototype masks."""
    modules = _ultralytics()
    if modules is None:
        raise SystemExit("ultralytics is not installed (benchmark-only: pip install --no-deps ultralytics)")
    SegmentationModel, nms, ops = modules
    torch.manual_seed(0)
    with contextlib.redirect_stdout(open(os.devnull, "w")):
        model = SegmentationModel(f"{name}.yaml", nc=1, verbose=False).eval()
    height, width = rgb.shape[:2]
    pad_h, pad_w = -(-height // 32) * 32, -(-width // 32) * 32

    def pre() -> torch.Tensor:
        x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float().div_(255.0)[None]
        return torch.nn.functional.pad(x, (0, pad_w - width, 0, pad_h - height), value=114 / 255)

    if _has_openvino():
        bf16 = _bf16_fast()
        network = _openvino_network(_YoloOutputs(model).eval(), pre(), bf16)
        path = f"{'bf16' if bf16 else 'fp32'}/openvino"
    else:
        def network(x):
            with torch.inference_mode():
                pred, protos = model(x)[0]
            return pred, protos
        path = "fp32 eager"
    x0 = pre()

    def end_to_end():
        pred, protos = network(pre())
        det = nms.non_max_suppression(pred.float(), 0.0, 0.7, max_det=detections, nc=1)[0]
        if len(det) == 0:
            return np.zeros((0, height, width), bool)
        masks = ops.process_mask(protos[0].float(), det[:, 6:], det[:, :4], (pad_h, pad_w), upsample=True)
        return (masks[:, :height, :width] > 0.5).cpu().numpy()

    return (lambda: network(x0)), end_to_end, path


def interleaved(fns: Dict[str, Callable[[], object]], seconds: float, warmup: int = 3) -> Dict[str, List[float]]:
    """Call every function in turn, round after round, for ``seconds``; ms per call per function."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times: Dict[str, List[float]] = {name: [] for name in fns}
    deadline = time.perf_counter() + seconds
    while time.perf_counter() < deadline or min(len(v) for v in times.values()) < 5:
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - start) * 1e3)
    return times


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", nargs="+", default=list(DEFAULT_MODELS))
    parser.add_argument("--sizes", nargs="+", default=["640x480", "320x240"], help="WIDTHxHEIGHT frames")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seconds", type=float, default=30.0, help="per size and measurement")
    parser.add_argument("--detections", type=int, default=30)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"threads {torch.get_num_threads()}, openvino {'yes' if _has_openvino() else 'no'}, "
          f"bf16 units {'yes' if _bf16_fast() else 'no'}, torch {torch.__version__}")
    for spec in args.sizes:
        width, height = (int(v) for v in spec.lower().split("x"))
        frame, _ = _bench_frame((width, height), seed=0)
        image = _to_tensor(frame.rgb)
        fns = {name: pomona_fns(name, (width, height), image, args.detections) for name in args.models}
        fns[PEER] = yolo_fns(PEER, frame.rgb, args.detections)
        forward = interleaved({k: v[0] for k, v in fns.items()}, args.seconds)
        total = interleaved({k: v[1] for k, v in fns.items()}, args.seconds)
        fwd = {k: statistics.median(v) for k, v in forward.items()}
        e2e = {k: statistics.median(v) for k, v in total.items()}
        print(f"\n{width}x{height} (medians of {min(map(len, forward.values()))}+ forward and "
              f"{min(map(len, total.values()))}+ end-to-end calls per model, interleaved)")
        print(f"{'model':24s} {'path':18s} {'forward ms':>10s} {'x YOLO':>7s} {'end to end ms':>13s} {'x YOLO':>7s}")
        for name in fns:
            print(f"{name:24s} {fns[name][2]:18s} {fwd[name]:10.1f} {fwd[name] / fwd[PEER]:7.2f} "
                  f"{e2e[name]:13.1f} {e2e[name] / e2e[PEER]:7.2f}")
        for name in args.models:
            if name.startswith("solov2_edge"):
                print(f"target {name}: forward {fwd[name] / fwd[PEER]:.2f}x YOLOv8n-seg (<= 1.0: "
                      f"{'met' if fwd[name] <= fwd[PEER] else 'missed'}), end to end {e2e[name] / e2e[PEER]:.2f}x "
                      f"(<= 0.8: {'met' if e2e[name] <= 0.8 * e2e[PEER] else 'missed'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
