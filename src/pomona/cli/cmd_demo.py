"""`pomona demo`: the whole pipeline on built-in synthetic RGB-D scenes."""

from __future__ import annotations

import argparse

from pomona.cli._common import add_input_size_flag, add_json_flag, add_threads_flag, apply_threads, emit
from pomona.errors import ConfigError

ORDER = 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "demo",
        help="run the whole pipeline on built-in synthetic scenes (segmentation -> picking points)",
        description="Render synthetic RGB-D orchard scenes, segment them with the built-in demo model, "
        "localize picking points and compare with the exact truth. Writes overlays, JSON and report.md.",
    )
    p.add_argument("--out", default="demo-out", help="output folder (default: demo-out)")
    p.add_argument("--num", type=int, default=4, help="number of scenes (default: 4)")
    p.add_argument("--seed", type=int, default=2026, help="scene seed (default: 2026)")
    p.add_argument("--camera", default="realsense-d435", help="camera preset or intrinsics JSON")
    p.add_argument("--size", default="640x480", help="image size WxH (default: 640x480)")
    p.add_argument("--model", default=None, help="checkpoint to use instead of the built-in demo model")
    p.add_argument("--masks", choices=["gt"], default=None, help="'gt': localize the ground-truth masks, no model")
    p.add_argument("--method", choices=["paper", "robust"], default="robust", help="localization method")
    p.add_argument("--score-threshold", type=float, default=None, help="drop detections below this score")
    add_input_size_flag(p, "run the model at this network input size (default: the size it was trained at)")
    p.add_argument("--real", type=int, default=6, metavar="N",
                   help="also run the model on N real AppleBBCH81 validation crops when shared/data is present "
                        "(default 6; 0 = off)")
    p.add_argument("--data", default=None, help="shared real-data folder (default: ../shared/data beside the checkout)")
    add_threads_flag(p)
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pomona.data.synthetic import parse_size
    from pomona.demo import _report, run_demo
    from pomona.engine.input_size import parse_input_size

    if args.num < 1:
        raise ConfigError(f"--num must be >= 1, got {args.num}")
    if args.real < 0:
        raise ConfigError(f"--real must be >= 0, got {args.real}")
    if args.input_size is not None and args.masks == "gt":
        raise ConfigError("--input-size is the input size of the model; --masks gt runs none", "--input-size")
    input_size = None if args.input_size is None else parse_input_size(args.input_size)
    threads = apply_threads(args)
    summary = run_demo(
        args.out, num=args.num, seed=args.seed, camera=args.camera, size=parse_size(args.size), checkpoint=args.model,
        use_truth_masks=args.masks == "gt", method=args.method, score_threshold=args.score_threshold,
        progress=not args.json, input_size=input_size, real_photos=args.real, data_dir=args.data,
        threads=threads,
    )
    emit(args, summary, lambda s: _report(s, s["settings"]) + f"\nwritten to {args.out}/")
    return 0
