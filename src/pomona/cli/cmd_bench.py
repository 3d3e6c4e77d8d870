"""`pomona bench`: end-to-end CPU latency of frame -> picking points against Mask R-CNN and YOLO.

See :mod:`pomona.bench` for what is measured. The Ultralytics peers need the
benchmark-only package ``ultralytics`` (``pip install --no-deps ultralytics`` plus ``polars psutil
ultralytics-thop requests``); without it those rows say they were skipped.
"""

from __future__ import annotations

import argparse
import sys

from pomona.cli._common import add_json_flag, emit, to_json
from pomona.errors import ConfigError

ORDER = 65

#: ``pomona bench --help``: the docstring above as plain text (argparse prints it as it is).
DESCRIPTION = """\
End-to-end CPU latency of one RGB-D frame -> picking points, stage by stage (pre-processing, model,
post-processing, localization), for pomona's SOLOv2 models beside torchvision's Mask R-CNN, YOLACT
and Ultralytics YOLO segmenters, timed in the same run: every model returns the same number of
detections, each timed fp32 eager, on its fast path and exported where the runtimes are installed
(OpenVINO; Mask R-CNN also onnxruntime), its fastest path kept, with GFLOP/s against the matmul peak
measured in the run, a profile per model part and peak resident memory per frame size.

The Ultralytics peers need the benchmark-only package ultralytics
(pip install --no-deps ultralytics, plus polars psutil ultralytics-thop requests); without it those
rows say they were skipped. With --weights trained (the default) the YOLO rows use weights that
Ultralytics trained on synthetic scenes, cached outside the repository and trained once when
absent (the log says so and roughly for how long), and rows of the built-in model's architecture
use the built-in weights; every row says which weights it used.
Also runnable as: python benchmarks/latency.py"""


def register(subparsers) -> None:
    parser = subparsers.add_parser("bench", help="end-to-end CPU latency against Mask R-CNN and YOLO segmenters",
                                   description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    # (defaults resolved in run(): importing the benchmark here would load torch for every `pomona` call)
    parser.add_argument("--models", nargs="*", default=None, metavar="NAME",
                        help="pomona SOLOv2 models, NAME or NAME@WxH for a network input size (default: the paper "
                             "model and SOLOv2-R50 at the frame size; the built-in model's architecture and the "
                             "default edge design at the frame size and at 320x240)")
    parser.add_argument("--peers", nargs="*", default=None, metavar="NAME",
                        help="peers: mask_rcnn_r50_fpn, yolact_r50_fpn, yolov8n-seg, yolov8s-seg, ... also @WxH "
                             "(default: Mask R-CNN, YOLACT and YOLOv8n-seg at the frame size, YOLOv8n-seg at 320x240; "
                             "YOLOv8s-seg on request, its trained weights take over an hour to build once on 2 cores; "
                             "none: --peers with no names)")
    parser.add_argument("--size", default="640x480", help="frame and network input WIDTHxHEIGHT (default 640x480)")
    parser.add_argument("--repeats", type=int, default=10, help="timed runs per stage (median; default 10)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed runs first (default 2)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's, the cores)")
    parser.add_argument("--detections", type=int, default=30, help="instances every model returns (default 30)")
    parser.add_argument("--memory", nargs="*", default=["640x480", "1280x720"], metavar="WxH",
                        help="sizes for peak resident memory, each in a fresh process, on the row's timed path and "
                             "on PyTorch eager, the leaner reported (none: --memory)")
    parser.add_argument("--compile", action="store_true", help="also time torch.compile (slow to compile)")
    parser.add_argument("--fast-only", action="store_true", help="skip the fp32 eager reference timings")
    parser.add_argument("--weights", "--peer-weights", dest="weights", choices=("trained", "random"), default="trained",
                        help="trained (default): YOLO peers with weights Ultralytics trains on synthetic scenes "
                             "(cached in $POMONA_CACHE/bench or ~/.cache/pomona/bench; trained once when absent, "
                             "minutes), rows of the built-in model's architecture with the built-in weights; "
                             "random: every row randomly initialised. Each row says which weights it used")
    parser.add_argument("--checkpoint", action="append", default=[], metavar="NAME=PATH",
                        help="time pomona model NAME (every NAME[@WxH] row, memory included) with the trained "
                             "weights of a pomona train checkpoint; repeatable")
    parser.add_argument("--out", metavar="FILE", help="also write the result as JSON (atomically)")
    add_json_flag(parser)
    parser.set_defaults(func=run)


def _size(text: str, option: str):
    from pomona.model_info import parse_size

    try:
        height, width = parse_size(text)
    except ConfigError as exc:
        raise ConfigError(str(exc).split(": ", 1)[-1], option) from None
    return width, height


def run(args: argparse.Namespace) -> int:
    from pomona.bench import DEFAULT_MODELS, DEFAULT_PEERS, BenchConfig, format_report, run_benchmark
    from pomona.utils.io import atomic_write_text

    for option, value in (("--repeats", args.repeats), ("--detections", args.detections)):
        if value < 1:
            raise ConfigError(f"must be at least 1, got {value}", option)
    if args.warmup < 0:
        raise ConfigError(f"must be >= 0, got {args.warmup}", "--warmup")
    if args.threads is not None and args.threads < 1:
        raise ConfigError(f"must be at least 1, got {args.threads}", "--threads")
    checkpoints = {}
    for item in args.checkpoint:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise ConfigError(f"must look like NAME=PATH (e.g. solov2_edge_p34_slim=runs/x/checkpoint_last.pt), "
                              f"got {item!r}", "--checkpoint")
        checkpoints[name] = path
    cfg = BenchConfig(
        models=list(DEFAULT_MODELS) if args.models is None else args.models,
        peers=list(DEFAULT_PEERS) if args.peers is None else args.peers, size=_size(args.size, "--size"), repeats=args.repeats,
        warmup=args.warmup, threads=args.threads, detections=args.detections, fast_only=args.fast_only,
        compile=args.compile, memory_sizes=[_size(s, "--memory") for s in args.memory], weights=args.weights,
        checkpoints=checkpoints,
    )
    quiet = bool(args.json)
    result = run_benchmark(cfg, log=(lambda s: None) if quiet else (lambda s: print(s, file=sys.stderr, flush=True)))
    if args.out:
        atomic_write_text(args.out, to_json(result) + "\n")
    emit(args, result, format_report)
    return 0
