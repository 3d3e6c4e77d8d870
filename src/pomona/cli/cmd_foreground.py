"""`pomona foreground IN OUT`: depth background removal over a frame folder or an annotated dataset."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any, Dict, List

import cv2
import numpy as np

from pomona.cli._common import add_json_flag, emit
from pomona.errors import ConfigError, DataError, EmptyDatasetError

ORDER = 40

_DATASET_SUFFIXES = (".json", ".xml", ".yaml", ".yml")


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "foreground",
        help="black out everything farther than --max-depth (Foreground-RGB of the detection paper)",
        description=(
            "Remove the background of RGB-D images by depth. IN is a frame folder (colour + depth pairs, "
            "see pomona.data.io.read_frame_folder) or an annotated dataset with depth (e.g. a COCO json whose "
            "images carry depth_file). A folder gets foreground colour PNGs with the original depth and "
            "intrinsics copied beside them; a dataset becomes a COCO dataset with the same annotations."
        ),
    )
    parser.add_argument("input", metavar="IN", help="frame folder or annotated dataset")
    parser.add_argument("output", metavar="OUT", help="output folder (or .json path for a dataset)")
    parser.add_argument(
        "--max-depth", type=float, default=1.2, help="metres; farther pixels become black (default 1.2)"
    )
    parser.add_argument("--keep-missing", action="store_true", help="keep pixels without depth (default: remove them)")
    parser.add_argument(
        "--min-visible",
        type=float,
        default=0.0,
        metavar="F",
        help="datasets: drop instances whose area left visible after removal is below F (0..1) of the original",
    )
    parser.add_argument("--mode", choices=("auto", "folder", "dataset"), default="auto",
                        help="how to read IN (auto: a folder with colour/depth pairs is a frame folder)")
    parser.add_argument(
        "--depth-unit", default=None,
        help="frame folders: unit of the stored depth values (mm, m, ...) when intrinsics.json does not say",
    )
    parser.add_argument(
        "--depth-scale", type=float, default=None,
        help="frame folders: metres per stored depth unit (overrides --depth-unit)",
    )
    add_json_flag(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if not 0.0 <= args.min_visible <= 1.0:
        raise ConfigError(f"--min-visible must lie in 0..1, got {args.min_visible}", "--min-visible")
    source, output = Path(args.input), Path(args.output)
    if not source.exists():
        raise DataError("input not found", source)
    if output.resolve() == source.resolve():
        raise ConfigError("OUT must differ from IN (inputs are never overwritten)", output)
    mode = args.mode
    if mode == "auto":
        mode = _detect_mode(source)
    if mode == "folder":
        if args.min_visible > 0:
            raise ConfigError("--min-visible needs an annotated dataset; IN is a frame folder", source)
        summary = _run_folder(args, source, output)
    else:
        summary = _run_dataset(args, source, output)
    emit(args, summary, _describe)
    return 0


def _detect_mode(source: Path) -> str:
    if source.is_file():
        return "dataset"
    from pomona.data.io import read_frame_folder

    try:
        read_frame_folder(source)
    except EmptyDatasetError:
        return "dataset"
    return "folder"


def _describe(summary: Dict[str, Any]) -> str:
    lines = [
        f"{summary['images']} {summary['mode'] == 'folder' and 'frames' or 'images'} -> {summary['output']}",
        f"max depth {summary['max_depth']:g} m, pixels without depth "
        f"{'kept' if summary['keep_missing'] else 'removed'}",
        f"foreground: {100 * summary['mean_foreground_fraction']:.1f}% of pixels on average",
    ]
    if summary["mode"] == "dataset":
        lines.append(f"instances kept {summary['instances_kept']} of {summary['instances_in']}"
                     f" (min visible {summary['min_visible']:g})")
    return "\n".join(lines)


def _write_png(path: Path, rgb: np.ndarray) -> None:
    from pomona.utils.io import atomic_write_bytes

    ok, encoded = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
    if not ok:  # pragma: no cover - OpenCV always encodes uint8 RGB
        raise DataError("cannot encode PNG", path)
    atomic_write_bytes(path, encoded.tobytes())


def _run_folder(args: argparse.Namespace, source: Path, output: Path) -> Dict[str, Any]:
    from pomona.data.foreground import remove_background
    from pomona.data.io import read_frame_folder
    from pomona.utils.io import atomic_write_bytes

    frames = read_frame_folder(source, depth_scale=args.depth_scale, depth_unit=args.depth_unit)
    fractions: List[float] = []
    for (frame_id, color_path, depth_path), frame in zip(frames.pairs, frames):
        foreground_rgb, mask = remove_background(frame, args.max_depth, keep_missing=args.keep_missing)
        fractions.append(float(mask.mean()))
        color_out = output / color_path.relative_to(source).with_suffix(".png")
        _write_png(color_out, foreground_rgb)
        # depth as the camera wrote it (unit and precision unchanged), so OUT is a frame folder too
        atomic_write_bytes(output / depth_path.relative_to(source), depth_path.read_bytes())
    intrinsics_json = source / "intrinsics.json"
    if intrinsics_json.is_file():
        atomic_write_bytes(output / "intrinsics.json", intrinsics_json.read_bytes())
    return _summary(args, "folder", output, fractions)


def _summary(args, mode: str, output: Path, fractions: List[float], **extra) -> Dict[str, Any]:
    return {
        "mode": mode,
        "output": os.fspath(output),
        "images": len(fractions),
        "max_depth": float(args.max_depth),
        "keep_missing": bool(args.keep_missing),
        "mean_foreground_fraction": float(np.mean(fractions)) if fractions else 0.0,
        **extra,
    }


def _run_dataset(args: argparse.Namespace, source: Path, output: Path) -> Dict[str, Any]:
    from pomona.data.foreground import foreground_dataset
    from pomona.data.formats import load_dataset, write_coco

    dataset = load_dataset(source)
    if output.suffix.lower() == ".json":
        json_path, image_dir = output, output.parent
    else:
        json_path, image_dir = output / "annotations.json", output
    stats: Dict[str, Any] = {"fractions": [], "instances_in": 0, "instances_kept": 0}
    samples = foreground_dataset(
        dataset,
        args.max_depth,
        keep_missing=args.keep_missing,
        min_visible=args.min_visible,
        stats=stats,
        output_dir=image_dir,
    )
    write_coco(samples, json_path, categories=dataset.categories, image_dir=image_dir, write_images=True,
               masks_derived=dataset.masks_derived,
               info={"pomona_foreground": {"max_depth": args.max_depth, "keep_missing": args.keep_missing,
                                           "min_visible": args.min_visible, "source": os.fspath(source)}})
    return _summary(args, "dataset", json_path, stats["fractions"], instances_in=stats["instances_in"],
                    instances_kept=stats["instances_kept"], min_visible=float(args.min_visible))

