"""`pomona data info|convert`: see what a dataset holds; convert any supported format to COCO (or YOLO).

``pomona data info PATH --input-size 320 [--model NAME|CKPT]`` also reports the box sizes at that
network input size and which SOLOv2 level (scale range, grid S) each object trains, for the
standard ranges and for those ``scale_ranges: auto`` would derive.
"""

from __future__ import annotations

import argparse
import functools
from pathlib import Path
from typing import Any, Dict

import numpy as np

from pomona.cli._common import add_input_size_flag, add_json_flag, emit
from pomona.errors import ConfigError

ORDER = 20

_FORMATS = ("coco", "labelme", "voc", "yolo", "label_png")


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "data", help="inspect and convert annotated datasets (COCO, Labelme, VOC, YOLO, label PNGs)",
        description="Inspect and convert annotated datasets.",
    )
    sub = parser.add_subparsers(dest="data_verb", metavar="ACTION")
    parser.set_defaults(func=functools.partial(_print_help, parser))

    info = sub.add_parser("info", help="images, instances per image, box sizes, classes, masks")
    info.add_argument("path", help="annotation file or dataset folder")
    _add_reader_options(info)
    info.add_argument("--plot", metavar="OUT.png", help="also write histograms to this PNG")
    add_input_size_flag(info, "also report box sizes and SOLOv2 levels at this network input size "
                              "(default with --model: the model's)")
    info.add_argument("--model", metavar="NAME|CKPT",
                      help="a SOLOv2 model name or checkpoint whose grids, scale ranges (and input size) to use "
                           "(default: the standard grids 40, 36, 24, 16, 12)")
    add_json_flag(info)
    info.set_defaults(func=run_info)

    convert = sub.add_parser("convert", help="write a dataset as COCO instances json (RLE masks) or YOLO labels")
    convert.add_argument("input", help="annotation file or dataset folder")
    convert.add_argument("output", help="output COCO .json, or with --to yolo an output folder")
    convert.add_argument("--to", choices=("coco", "yolo"), default="coco",
                         help="coco (default) or yolo: Ultralytics layout (images linked, mask outlines as "
                              "segmentation polygons, data.yaml)")
    convert.add_argument("--out-split", default="train", help="with --to yolo: the split name to write (default train)")
    _add_reader_options(convert)
    convert.add_argument("--copy-images", action="store_true",
                         help="also write the images (and depth) beside the output json")
    add_json_flag(convert)
    convert.set_defaults(func=run_convert)


def _print_help(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    parser.print_help()
    return 1


def _add_reader_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--from", dest="fmt", choices=_FORMATS, help="input format (default: detected)")
    parser.add_argument("--image-root", help="folder the images are in, if not the format's usual place")
    parser.add_argument("--split", help="YOLO data yaml split (default: train)")
    parser.add_argument("--box-to-mask", choices=("ellipse",),
                        help="derive masks for box-only instances (ellipse inscribed in the box)")


def _load(args: argparse.Namespace, path: str):
    from pomona.data.formats import load_dataset

    return load_dataset(path, args.fmt, image_root=args.image_root, box_to_mask=args.box_to_mask, split=args.split)


def run_info(args: argparse.Namespace) -> int:
    from pomona.data.info import dataset_info, format_info, plot_info

    if args.input_size is not None:
        from pomona.engine.input_size import parse_input_size

        parse_input_size(args.input_size)  # a bad size fails before the dataset is read
    dataset = _load(args, args.path)
    info = dataset_info(dataset)
    level_sizes = _add_levels(args, dataset, info) if args.input_size is not None or args.model else None
    if args.plot:
        plot_info(dataset, args.plot, info, level_sizes)
        info["plot"] = args.plot
    emit(args, info, lambda d: format_info(d) + (f"\nplot         {d['plot']}" if d.get("plot") else ""))
    return 0


def _is_checkpoint(spec: str) -> bool:
    return Path(spec).suffix.lower() in (".pt", ".pth", ".ckpt")


def _solov2(spec: str):
    """(grids, scale ranges, model) of a SOLOv2 model name or checkpoint."""
    from pomona.engine.checkpoint import load_model
    from pomona.models import build_model

    model = load_model(spec) if _is_checkpoint(spec) else build_model(spec)
    head = getattr(getattr(model, "network", None), "head", None)
    if head is None or not hasattr(head, "num_grids") or not hasattr(model, "scale_ranges"):
        raise ConfigError(f"{spec!r} is not a SOLOv2 model (it has no grids and scale ranges)", "--model")
    return [int(g) for g in head.num_grids], [tuple(float(v) for v in r) for r in model.scale_ranges], model


def _add_levels(args: argparse.Namespace, dataset, info: Dict[str, Any]) -> np.ndarray:
    """Add ``input_size``, ``resize_scale``, ``model`` and ``levels`` to ``info``; return the box sizes
    at the input size."""
    from pomona.data.info import SOLOV2_SCALE_RANGES, level_info
    from pomona.engine.data import training_box_sizes
    from pomona.engine.input_size import input_size_of, parse_input_size
    from pomona.models.solov2.model import DEFAULT_GRIDS
    from pomona.ops.levels import resize_scale

    grids, model_ranges, size = list(DEFAULT_GRIDS), None, None
    if args.model:
        grids, ranges, model = _solov2(args.model)
        if ranges != [tuple(map(float, r)) for r in SOLOV2_SCALE_RANGES]:
            model_ranges = ranges
        size = input_size_of(model)
        if size is not None:
            size["source"] = "the checkpoint" if _is_checkpoint(args.model) else "the model's defaults"
    if args.input_size is not None:
        min_size, max_size = parse_input_size(args.input_size)
        size = {"min_size": min_size, "max_size": max_size, "source": "--input-size"}
    if size is None:
        raise ConfigError(f"model {args.model!r} has no resize transform; give --input-size", "--model")
    # the resize the engine's `scale_ranges: auto` measures at (multi-scale: the mean shorter side)
    min_sizes = size.get("train_min_sizes") or size["min_size"]
    sizes = training_box_sizes(dataset, min_sizes, size["max_size"])
    short = float(np.mean(min_sizes))
    scales = [resize_scale(float(r["height"]), float(r["width"]), short, float(size["max_size"]))
              for r in dataset.records]
    info["input_size"] = size
    info["resize_scale"] = {"min": float(min(scales)), "max": float(max(scales))}
    info["model"] = args.model
    info["levels"] = level_info(sizes, grids, model_ranges)
    return sizes


def run_convert(args: argparse.Namespace) -> int:
    from pomona.data.formats import write_coco

    dataset = _load(args, args.input)
    out = Path(args.output)
    if args.to == "yolo":
        return _convert_yolo(args, dataset, out)
    # Without --copy-images the file names point at the original images, relative to the output's folder,
    # so the written json loads where it is.
    counts = write_coco(dataset, out, categories=dataset.categories, write_images=args.copy_images,
                        image_dir=None if args.copy_images else out.parent)
    result = {
        "input": args.input, "format": getattr(dataset, "format", None), "output": str(out),
        "images": counts["images"], "annotations": counts["annotations"], "categories": dataset.categories,
        "masks": "derived:" + dataset.masks_derived if dataset.masks_derived else ("present" if dataset.has_masks else "none"),
        "masks_derived": dataset.masks_derived, "warnings": list(getattr(dataset, "warnings", [])),
    }

    def text(d):
        masks = {"present": "annotated masks as RLE", "none": "boxes only (no masks)"}.get(
            d["masks"], f"masks DERIVED from boxes ({d['masks_derived']}), not annotated; "
            "each such annotation has mask_derived: true")
        lines = [f"wrote {d['output']}: {d['images']} images, {d['annotations']} annotations, "
                 f"{len(d['categories'])} categories ({', '.join(d['categories'])}); {masks}"]
        return "\n".join(lines + [f"warning: {w}" for w in d["warnings"]])

    emit(args, result, text)
    return 0


def _convert_yolo(args: argparse.Namespace, dataset, out: Path) -> int:
    from pomona.data.formats.yolo import write_yolo, write_yolo_yaml

    if out.suffix.lower() == ".json":
        raise ConfigError("--to yolo writes a folder (images/, labels/, data.yaml), not a .json file", out)
    counts = write_yolo(dataset, out, args.out_split)
    yaml_path = write_yolo_yaml(out, dataset.categories, [args.out_split])
    result = {"input": args.input, "output": str(out), "data_yaml": str(yaml_path), "split": args.out_split, **counts,
              "masks_derived": dataset.masks_derived}
    emit(args, result, lambda d: f"wrote {d['data_yaml']}: {d['images']} images, {d['instances']} instances "
                                 f"({d['polygons']} as polygons) in split {d['split']}"
                                 + (f"; masks DERIVED from boxes ({d['masks_derived']})" if d["masks_derived"] else ""))
    return 0
