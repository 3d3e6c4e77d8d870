"""`pomona predict`: masks (from a model or a file) + RGB-D -> picking points, JSON + overlay per frame.

Parses the flags and runs :class:`pomona.pipeline.Pipeline` with the sinks they ask for.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any, Dict, List

from pomona.cli._common import (
    add_inference_flags, add_input_size_flag, add_json_flag, add_threads_flag, apply_threads, emit, inference_config,
)
from pomona.errors import ConfigError

ORDER = 60


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "predict",
        help="localize picking points in RGB-D frames (model or given masks); JSON + overlay per frame",
        description=(
            "For each frame: segment apples with --model (or take --masks), decide which are pickable "
            "(enclosing-circle IoU, centre on the apple, depth) and compute 3D picking points. Writes "
            "<out>/<frame>.json (schema pomona.picking/1: picking data plus each mask's box, score and COCO RLE) "
            "and <out>/<frame>_overlay.png (blue = pickable, each reason its own style; legend and table "
            "beside); --format coco writes <out>/coco_results.json instead, which pycocotools scores directly."
        ),
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--model", metavar="CKPT",
                     help="'builtin' (the default without --masks: the built-in model, trained on real orchard "
                          "photos and synthetic scenes; see its MODEL_CARD.md), a checkpoint written by "
                          "`pomona train`, or an .onnx file written by pomona.models.export.export_onnx")
    src.add_argument(
        "--masks",
        metavar="MASKS",
        help="masks instead of a model: 'gt' (the input dataset's own), a COCO json (or any dataset) "
        "matched by file name, or a label PNG (one id per instance) for a single frame",
    )
    p.add_argument("inputs", nargs="*", metavar="INPUT", help="colour image(s), frame folder(s) or dataset(s)")
    p.add_argument("--out", metavar="DIR", help="output folder (per-frame JSON + overlay; not with --source)")
    p.add_argument(
        "--format", choices=("picking", "coco"), default="picking",
        help="picking: <frame>.json (pomona.picking/1) + overlay per frame (default); coco: one COCO results "
        "file <out>/coco_results.json (image ids of an annotated dataset input, category_id = model label; "
        "the score threshold defaults to 0 there, since AP needs every detection)",
    )
    stream = p.add_argument_group(
        "streaming", "frames from a camera or a recording, one JSON line per frame (--source ... --jsonl FILE)"
    )
    stream.add_argument(
        "--source", metavar="SRC",
        help="'realsense' (live camera), a RealSense recording (.db3/.bag), a ROS 1 .bag or ROS 2 bag "
        "(folder, .db3, .mcap) or a frame folder",
    )
    stream.add_argument("--jsonl", metavar="FILE", help="JSON Lines output, one pomona.picking/1 record per frame")
    stream.add_argument("--overlay-dir", metavar="DIR", help="also write an overlay PNG per frame there")
    stream.add_argument("--color-topic", metavar="T", help="bag topic of the colour images (default: discovered)")
    stream.add_argument("--depth-topic", metavar="T", help="bag topic of the depth images (default: discovered)")
    stream.add_argument("--info-topic", metavar="T", help="bag topic of the colour CameraInfo (default: discovered)")
    stream.add_argument(
        "--sync-tolerance", type=float, default=None, metavar="MS",
        help="largest colour-depth stamp difference of a pair in a bag, milliseconds (default 20)",
    )
    stream.add_argument("--max-frames", type=int, default=None, help="stop a live camera after N frames")
    stream.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--depth", action="append", metavar="D", help="depth image for an image INPUT (one per image)")
    p.add_argument("--depth-unit", default=None, help="unit of integer depth files (default mm)")
    p.add_argument("--intrinsics", metavar="J", help="intrinsics JSON of the colour camera")
    p.add_argument("--method", choices=("paper", "robust"), default="robust", help="depth read-out (default robust)")
    p.add_argument("--sphere-fit", action="store_true", help="fit a sphere for fruit centre and diameter")
    p.add_argument(
        "--sphere-model", choices=("cone", "free"), default="cone",
        help="cone: sphere in the silhouette's viewing cone (default); free: RANSAC over all parameters",
    )
    p.add_argument("--approach", choices=("ray", "normal"), default="ray", help="approach direction")
    p.add_argument("--iou-threshold", type=float, default=0.5, help="mask/circle IoU of a pickable apple")
    p.add_argument("--working-range", metavar="[MIN,]MAX", default=None,
                   help="metres: the robot's working range; apples outside are out_of_range (default: none, the "
                        "camera's own range; not the background-removal threshold of `pomona foreground`)")
    p.add_argument("--max-depth", type=float, default=None, help="metres; the same as --working-range MAX")
    p.add_argument("--size-estimator", choices=("silhouette", "circle", "cone", "free", "naive"), default=None,
                   help="fruit size and centre (default: silhouette; circle with --method paper; see pomona.sizing)")
    p.add_argument("--fruit-diameter-range", metavar="MIN,MAX", default="30,200",
                   help="mm: the prior of the fitted size estimators; a fit outside it falls back to the circle "
                        "model, and the apple's size_note says so (default 30,200: apples and the 120 mm sphere)")
    p.add_argument("--min-pick-score", type=float, default=None,
                   help="detections scoring under this stay in the output as low_score, not pickable")
    p.add_argument("--min-area", type=int, default=100, help="pixels; smaller masks are too_small")
    p.add_argument("--score-threshold", type=float, default=None,
                   help="model detections below are dropped (default: the checkpoint's stored threshold, else 0.5)")
    p.add_argument("--device", default="cpu", help="torch device for --model")
    add_input_size_flag(p, "run --model at this network input size (default: the size it was trained at)")
    p.add_argument("--no-overlay", action="store_true", help="write only the JSON")
    p.add_argument("--overlay", choices=("panel", "plain"), default="panel",
                   help="overlay PNG at the image's native resolution: panel = with a legend and one table row per "
                        "apple beside the image (default), plain = the image alone, with a compact legend")
    add_threads_flag(p)
    add_inference_flags(p)
    add_json_flag(p)
    p.set_defaults(func=run)


def _mask_source(args: argparse.Namespace, config):
    """The mask source the flags ask for: a :class:`~pomona.pipeline.Predictor` for ``--model``
    (default ``builtin``) on the inference path of the flags, else the ``--masks`` source."""
    from pomona.engine.input_size import parse_input_size
    from pomona.pipeline import BUILTIN, load_predictor, open_masks

    if args.masks is not None:
        if args.input_size is not None:
            raise ConfigError("--input-size is the input size of --model; given masks (--masks) are used as they are",
                              "--input-size")
        return open_masks(args.masks)
    size = None if args.input_size is None else parse_input_size(args.input_size)
    score_threshold = args.score_threshold
    if score_threshold is None and args.format == "coco":
        score_threshold = 0.0  # AP is computed over every detection the model gives, as in `pomona val`
    return load_predictor(args.model or BUILTIN, device=args.device, score_threshold=score_threshold,
                          localize_config=config, inference=inference_config(args), input_size=size,
                          input_size_source="--input-size" if size else "the checkpoint")


def run(args: argparse.Namespace) -> int:
    from pomona.localize import LocalizeConfig

    min_depth, max_depth = _working_range(args)
    lo_mm, hi_mm = _pair(args.fruit_diameter_range, "--fruit-diameter-range")
    config = LocalizeConfig(
        method=args.method,
        sphere_fit=args.sphere_fit,
        sphere_model=args.sphere_model,
        size_estimator=args.size_estimator,
        radius_range_m=(lo_mm / 2000.0, hi_mm / 2000.0),
        approach=args.approach,
        iou_threshold=args.iou_threshold,
        min_depth_m=min_depth,
        max_depth_m=max_depth,
        min_area_px=args.min_area,
        min_score=args.min_pick_score,
    )
    if args.score_threshold is not None and not 0.0 <= args.score_threshold <= 1.0:
        raise ConfigError(f"--score-threshold must lie in [0, 1], got {args.score_threshold}")
    threads = apply_threads(args)
    if getattr(args, "source", None) is not None:
        return _run_stream(args, config, threads)
    if not args.inputs or not args.out:
        raise ConfigError("give INPUT(s) and --out DIR, or --source SRC and --jsonl FILE")
    from pomona.pipeline import CocoResultsSink, JsonFileSink, OverlaySink, Pipeline, iter_input_frames

    masks = _mask_source(args, config)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.format == "coco":
        files = {"coco_results": CocoResultsSink(out / "coco_results.json")}
    else:
        files = {"json": JsonFileSink(out)}
        if not args.no_overlay:
            files["overlay"] = OverlaySink(out, panel=args.overlay == "panel")
    summary = _Summary(files)
    pipeline = Pipeline(masks, config, [*files.values(), summary])
    frames = iter_input_frames(
        args.inputs, args.depth, args.intrinsics, args.depth_unit, prefer_datasets=args.masks == "gt"
    )
    pipeline.run(frames)
    data: Dict[str, Any] = {"out": os.fspath(out), "threads": threads,
                            "input_size": getattr(masks, "input_size", None), "frames": summary.entries}
    if args.format == "coco":
        data["coco_results"] = os.fspath(files["coco_results"].path)
    data["notes"] = _notes(pipeline)
    data["warnings"] = _depth_unit_warnings(summary.sized, config)
    emit(args, data, _text)
    return 0


class _Summary:
    """The last sink: one summary entry per frame (counts, timings, the files written for it), and
    the sized apples of the run for the depth-unit check."""

    def __init__(self, files: Dict[str, Any]):
        self.files, self.entries, self.sized = files, [], []

    def write(self, record: Any) -> None:
        from pomona.pipeline.sinks import last_path

        data = record.data
        self.sized.extend(a for a in record.apples if a.diameter_m is not None)
        entry = {"frame_id": data["frame_id"], "num_apples": data["num_apples"],
                 "num_pickable": data["num_pickable"], "timings_ms": data["timings_ms"]}
        for key in ("json", "overlay"):
            if key in self.files:
                entry[key] = last_path(self.files[key])
        self.entries.append(entry)

    def close(self) -> None:
        pass


def _notes(pipeline: Any) -> List[str]:
    """The pipeline's notes (e.g. that no depth was given), each printed once to stderr."""
    notes = pipeline.notes()
    for note in notes:
        print(f"note: {note}", file=sys.stderr)
    return notes


def _depth_unit_warnings(apples: List[Any], config: Any) -> List[str]:
    """The run's :func:`~pomona.localize.summary_warnings` (depth unit, working range), also printed to stderr."""
    from pomona.localize import summary_warnings

    warnings = summary_warnings(apples, config)
    for warning in warnings:
        print(f"warning: {warning}", file=sys.stderr)
    return warnings


def _pair(text: str, flag: str) -> "tuple[float, float]":
    """``"A,B"`` -> ``(A, B)`` with ``0 < A < B``."""
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"{flag} must be MIN,MAX (two numbers), got {text!r}", flag) from None
    if not (0 < lo < hi < float("inf")):
        raise ConfigError(f"{flag} needs 0 < MIN < MAX, got {text!r}", flag)
    return lo, hi


def _working_range(args: argparse.Namespace) -> "tuple[Any, Any]":
    """``(min_depth_m, max_depth_m)`` from --working-range / --max-depth (None = no bound)."""
    if args.working_range is not None and args.max_depth is not None:
        raise ConfigError("give the working range once: --working-range [MIN,]MAX or --max-depth MAX")
    if args.working_range is not None:
        text = args.working_range
        if "," in text:
            return _pair(text, "--working-range")
        try:
            high = float(text)
        except ValueError:
            raise ConfigError(f"--working-range must be [MIN,]MAX in metres, got {text!r}", "--working-range") from None
        if not 0 < high < float("inf"):
            raise ConfigError(f"--working-range MAX must be a positive number of metres, got {text!r}",
                              "--working-range")
        return None, high
    if args.max_depth is not None and args.max_depth > 0:  # --max-depth 0 (or less): no bound, as before
        return None, float(args.max_depth)
    return None, None


def _run_stream(args: argparse.Namespace, config: Any, threads: int) -> int:
    """``--source``: frames from a camera, recording, bag or folder -> one JSON line each."""
    from pomona.pipeline import JsonLinesSink, OverlaySink, Pipeline, stream_items
    from pomona.sources import open_source

    if args.inputs or args.out:
        raise ConfigError("--source replaces INPUT(s) and --out (write with --jsonl FILE and --overlay-dir DIR)")
    if not args.jsonl:
        raise ConfigError("--source needs --jsonl FILE for its records")
    if args.masks == "gt":
        raise ConfigError("--masks gt needs an annotated dataset as INPUT, not a --source")
    if args.format != "picking":
        raise ConfigError("--format coco needs INPUT(s) and --out; a --source writes --jsonl records", "--format")
    options = {
        "color_topic": args.color_topic, "depth_topic": args.depth_topic, "info_topic": args.info_topic,
        "sync_tolerance": None if args.sync_tolerance is None else args.sync_tolerance / 1e3,
        "intrinsics": args.intrinsics, "max_frames": args.max_frames,
    }
    if args.depth_unit is not None:
        options["depth_unit"] = args.depth_unit
    masks = _mask_source(args, config)
    with open_source(args.source, **options) as source:
        sinks: List[Any] = [JsonLinesSink(args.jsonl)]
        if args.overlay_dir:
            sinks.append(OverlaySink(args.overlay_dir, suffix="", panel=args.overlay == "panel"))
        watch = _Summary({})
        pipeline = Pipeline(masks, config, [*sinks, watch])
        report = pipeline.run(stream_items(source), progress=False if args.no_progress or args.json else None,
                              total=getattr(source, "length", None))
        report.update({"source": source.name, "spec": os.fspath(args.source), "jsonl": os.fspath(args.jsonl),
                       "threads": threads, "input_size": getattr(masks, "input_size", None),
                       "skipped": dict(source.stats.skipped), "chosen": dict(source.stats.chosen)})
        for warning in source.stats.warnings[:5]:
            print(f"warning: {warning}", file=sys.stderr)
        report["notes"] = _notes(pipeline)
        report["warnings"] = _depth_unit_warnings(watch.sized, config)
    emit(args, report, _stream_text)
    return 0


def _stream_text(data: Dict[str, Any]) -> str:
    t, per = data["time_s"], data["per_frame_ms"]
    lines = [f"{data['frames']} frame(s) from {data['source']} {data['spec']} -> {data['jsonl']}"]
    lines += _input_size_lines(data)
    lines.append(f"threads: {data['threads']}")
    if data["chosen"]:
        lines.append("using " + ", ".join(f"{k} {v}" for k, v in data["chosen"].items()))
    if data["skipped"]:
        lines.append("skipped " + ", ".join(f"{v} {k}" for k, v in sorted(data["skipped"].items())))
    lines.append(
        f"throughput {data['fps']:.2f} frames/s over {data['wall_s']:.2f} s: model {t['model']:.2f} s "
        f"({per['model']:.1f} ms/frame), localization {t['localize']:.2f} s ({per['localize']:.1f} ms/frame), "
        f"I/O {t['io']:.2f} s ({per['io']:.1f} ms/frame)"
    )
    return "\n".join(lines)


def _input_size_lines(data: Dict[str, Any]) -> List[str]:
    if not data.get("input_size"):
        return []
    from pomona.engine.input_size import describe_input_size

    return [f"input size: {describe_input_size(data['input_size'])}"]


def _text(data: Dict[str, Any]) -> str:
    lines = _input_size_lines(data) + [f"threads: {data['threads']}"]
    for f in data["frames"]:
        t = f["timings_ms"]
        lines.append(
            f"{f['frame_id']}: {f['num_apples']} apples, {f['num_pickable']} pickable "
            f"(model {t['model']:.1f} ms, localize {t['localize']:.1f} ms)" + (f" -> {f['json']}" if f.get("json") else "")
        )
    if data.get("coco_results"):
        lines.append(f"{len(data['frames'])} frame(s): COCO results written to {data['coco_results']}")
    else:
        lines.append(f"{len(data['frames'])} frame(s) written to {data['out']}")
    return "\n".join(lines)
