"""`pomona data info|convert`: see what a dataset holds; convert any supported format to COCO."""

from __future__ import annotations

import argparse
import functools
from pathlib import Path

from pomona.cli._common import add_json_flag, emit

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
    add_json_flag(info)
    info.set_defaults(func=run_info)

    convert = sub.add_parser("convert", help="write a dataset as COCO instances json (RLE masks)")
    convert.add_argument("input", help="annotation file or dataset folder")
    convert.add_argument("output", help="output COCO .json")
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

    dataset = _load(args, args.path)
    info = dataset_info(dataset)
    if args.plot:
        plot_info(dataset, args.plot, info)
        info["plot"] = args.plot
    emit(args, info, lambda d: format_info(d) + (f"\nplot         {d['plot']}" if d.get("plot") else ""))
    return 0


def run_convert(args: argparse.Namespace) -> int:
    from pomona.data.formats import write_coco

    dataset = _load(args, args.input)
    out = Path(args.output)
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
