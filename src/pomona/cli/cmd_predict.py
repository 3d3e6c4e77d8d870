"""`pomona predict`: masks (from a model or a file) + RGB-D -> picking points, JSON + overlay per frame."""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path
from typing import Any, Dict, List

from pomona.cli._common import add_inference_flags, add_input_size_flag, add_json_flag, emit, inference_config
from pomona.errors import ConfigError

ORDER = 60


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "predict",
        help="localize picking points in RGB-D frames (model or given masks); JSON + overlay per frame",
        description=(
            "For each frame: segment apples with --model (or take --masks), decide which are pickable "
            "(enclosing-circle IoU, centre on the apple, depth) and compute 3D picking points. Writes "
            "<out>/<frame>.json (schema pomona.picking/1) and <out>/<frame>_overlay.png (blue = pickable, "
            "red = not)."
        ),
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--model", metavar="CKPT",
                     help="checkpoint written by `pomona train` (default, without --masks: the built-in model, "
                          "trained on real orchard photos and synthetic scenes; see its MODEL_CARD.md)")
    src.add_argument(
        "--masks",
        metavar="MASKS",
        help="masks instead of a model: 'gt' (the input dataset's own), a COCO json (or any dataset) "
        "matched by file name, or a label PNG (one id per instance) for a single frame",
    )
    p.add_argument("inputs", nargs="*", metavar="INPUT", help="colour image(s), frame folder(s) or dataset(s)")
    p.add_argument("--out", metavar="DIR", help="output folder (per-frame JSON + overlay; not with --source)")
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
    p.add_argument("--max-depth", type=float, default=1.2, help="metres; farther apples are out_of_range")
    p.add_argument("--min-area", type=int, default=100, help="pixels; smaller masks are too_small")
    p.add_argument("--score-threshold", type=float, default=None,
                   help="model detections below are dropped (default: the checkpoint's stored threshold, else 0.5)")
    p.add_argument("--device", default="cpu", help="torch device for --model")
    add_input_size_flag(p, "run --model at this network input size (default: the size it was trained at)")
    p.add_argument("--no-overlay", action="store_true", help="write only the JSON")
    add_inference_flags(p)
    add_json_flag(p)
    p.set_defaults(func=run)


def _predictor_or_masks(args: argparse.Namespace, config):
    """(predictor, None) for --model on the inference path the flags ask for, else (None, external masks)."""
    from pomona.engine.input_size import parse_input_size
    from pomona.predict import ExternalMasks, load_predictor

    if args.model is None and args.masks is None:
        from pomona.demo import demo_checkpoint_path

        args.model = str(demo_checkpoint_path())
    if args.model:
        size = None if args.input_size is None else parse_input_size(args.input_size)
        return load_predictor(args.model, device=args.device, score_threshold=args.score_threshold,
                              localize_config=config, inference=inference_config(args), input_size=size,
                              input_size_source="--input-size" if size else "the checkpoint"), None
    if args.input_size is not None:
        raise ConfigError("--input-size is the input size of --model; given masks (--masks) are used as they are",
                          "--input-size")
    return None, ExternalMasks(args.masks)


def run(args: argparse.Namespace) -> int:
    from pomona.localize import LocalizeConfig, localize
    from pomona.predict import iter_input_frames, picking_result, write_overlay
    from pomona.utils.io import atomic_write_text

    config = LocalizeConfig(
        method=args.method,
        sphere_fit=args.sphere_fit,
        sphere_model=args.sphere_model,
        approach=args.approach,
        iou_threshold=args.iou_threshold,
        max_depth_m=args.max_depth if args.max_depth > 0 else None,
        min_area_px=args.min_area,
    )
    if args.score_threshold is not None and not 0.0 <= args.score_threshold <= 1.0:
        raise ConfigError(f"--score-threshold must lie in [0, 1], got {args.score_threshold}")
    if getattr(args, "source", None) is not None:
        return _run_stream(args, config)
    if not args.inputs or not args.out:
        raise ConfigError("give INPUT(s) and --out DIR, or --source SRC and --jsonl FILE")
    predictor, external = _predictor_or_masks(args, config)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary: List[Dict[str, Any]] = []
    sized: List[Any] = []  # apples with a size, of every frame: the depth-unit check of the summary
    used_names: Dict[str, int] = {}
    frames = iter_input_frames(
        args.inputs, args.depth, args.intrinsics, args.depth_unit, prefer_datasets=args.masks == "gt"
    )
    for item in frames:
        frame = item.frame
        if predictor is not None:
            result, apples, masks = predictor.predict_frame(frame, source=item.source)
        else:
            masks, scores, description = external.masks_for(item)
            start = time.perf_counter()
            apples = localize(masks, frame, scores, config)
            timings = {"localize": (time.perf_counter() - start) * 1e3}
            result = picking_result(frame, apples, external.name, config, timings)
            result["mask_source"] = description
        sized.extend(a for a in apples if a.diameter_m is not None)
        stem = _unique_stem(frame.frame_id or Path(item.source).stem, used_names)
        json_path = out / f"{stem}.json"
        atomic_write_text(json_path, json.dumps(result, indent=2) + "\n")
        entry = {
            "frame_id": frame.frame_id,
            "num_apples": result["num_apples"],
            "num_pickable": result["num_pickable"],
            "timings_ms": result["timings_ms"],
            "json": os.fspath(json_path),
        }
        if not args.no_overlay:
            overlay_path = out / f"{stem}_overlay.png"
            from pomona.localize import resize_masks

            tinted = resize_masks(masks, frame.height, frame.width) if len(masks) else None
            write_overlay(frame, apples, overlay_path, tinted)
            entry["overlay"] = os.fspath(overlay_path)
        summary.append(entry)
    warnings = _depth_unit_warnings(sized, config)
    emit(args, {"out": os.fspath(out), "input_size": predictor.input_size if predictor else None, "frames": summary,
                "warnings": warnings}, _text)
    return 0


def _depth_unit_warnings(apples: List[Any], config: Any) -> List[str]:
    """[the :func:`~pomona.localize.depth_unit_warning` of the run] (also printed to stderr), or []."""
    from pomona.localize import depth_unit_warning

    warning = depth_unit_warning(apples, config)
    if warning is None:
        return []
    print(f"warning: {warning}", file=sys.stderr)
    return [warning]


class _SizeWatch:
    """A record writer that keeps the sizes of the first apples it writes, for the depth-unit check."""

    def __init__(self, writer: Any, keep: int = 10000):
        self.writer, self.keep, self.apples = writer, keep, []

    @property
    def count(self) -> int:
        return self.writer.count

    def write(self, record: Dict[str, Any]) -> None:
        if len(self.apples) < self.keep:
            self.apples.extend(a for a in record.get("apples", []) if a.get("diameter_m") is not None)
        self.writer.write(record)


def _run_stream(args: argparse.Namespace, config: Any) -> int:
    """``--source``: frames from a camera, recording, bag or folder -> one JSON line each."""
    from pomona.predict import JsonLinesWriter, stream_predict
    from pomona.sources import open_source

    if args.inputs or args.out:
        raise ConfigError("--source replaces INPUT(s) and --out (write with --jsonl FILE and --overlay-dir DIR)")
    if not args.jsonl:
        raise ConfigError("--source needs --jsonl FILE for its records")
    if args.masks == "gt":
        raise ConfigError("--masks gt needs an annotated dataset as INPUT, not a --source")
    options = {
        "color_topic": args.color_topic, "depth_topic": args.depth_topic, "info_topic": args.info_topic,
        "sync_tolerance": None if args.sync_tolerance is None else args.sync_tolerance / 1e3,
        "intrinsics": args.intrinsics, "max_frames": args.max_frames,
    }
    if args.depth_unit is not None:
        options["depth_unit"] = args.depth_unit
    predictor, external = _predictor_or_masks(args, config)
    if args.overlay_dir:
        Path(args.overlay_dir).mkdir(parents=True, exist_ok=True)
    with open_source(args.source, **options) as source, JsonLinesWriter(args.jsonl) as writer:
        watch = _SizeWatch(writer)
        report = stream_predict(
            source, watch, predictor, external, config, overlay_dir=args.overlay_dir,
            progress=False if args.no_progress or args.json else None,
        )
        report.update({"source": source.name, "spec": os.fspath(args.source), "jsonl": os.fspath(args.jsonl),
                       "input_size": predictor.input_size if predictor else None})
        for warning in source.stats.warnings[:5]:
            print(f"warning: {warning}", file=sys.stderr)
        report["warnings"] = _depth_unit_warnings(watch.apples, config)
    emit(args, report, _stream_text)
    return 0


def _stream_text(data: Dict[str, Any]) -> str:
    t, per = data["time_s"], data["per_frame_ms"]
    lines = [f"{data['frames']} frame(s) from {data['source']} {data['spec']} -> {data['jsonl']}"]
    lines += _input_size_lines(data)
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


def _unique_stem(name: str, used: Dict[str, int]) -> str:
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "frame"
    count = used.get(stem, 0)
    used[stem] = count + 1
    return stem if count == 0 else f"{stem}_{count}"


def _input_size_lines(data: Dict[str, Any]) -> List[str]:
    if not data.get("input_size"):
        return []
    from pomona.engine.input_size import describe_input_size

    return [f"input size: {describe_input_size(data['input_size'])}"]


def _text(data: Dict[str, Any]) -> str:
    lines = _input_size_lines(data)
    for f in data["frames"]:
        t = f["timings_ms"]
        lines.append(
            f"{f['frame_id']}: {f['num_apples']} apples, {f['num_pickable']} pickable "
            f"(model {t['model']:.1f} ms, localize {t['localize']:.1f} ms) -> {f['json']}"
        )
    lines.append(f"{len(data['frames'])} frame(s) written to {data['out']}")
    return "\n".join(lines)
