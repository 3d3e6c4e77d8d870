"""`pomona synth`: write a synthetic RGB-D orchard data set (colour, 16-bit depth, COCO with 3D truth)."""

from __future__ import annotations

import argparse

from pomona.cli._common import add_json_flag, emit

ORDER = 15


def register(subparsers) -> None:
    from pomona.data.synthetic.cameras import CAMERA_PRESETS
    from pomona.data.synthetic.scene import SCENE_PRESETS

    parser = subparsers.add_parser(
        "synth",
        help="generate synthetic RGB-D orchard scenes with exact ground truth",
        description="Render N scenes of a fruiting-wall orchard row (apples, leaves, branches, wires, the next row) "
        "by exact ray casting: DIR/rgb/*.png, DIR/depth/*.png (uint16 mm, 0 = no depth), DIR/intrinsics.json, "
        "DIR/annotations.json (COCO: visible masks as RLE, boxes, and per apple its 3D centre, radius, amodal mask, "
        "visible fraction, occluders, picking point and pickability). Scene i of seed S is always the same.",
    )
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder")
    parser.add_argument("--num", type=int, default=10, metavar="N", help="number of scenes (default 10)")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="seed (default 0)")
    parser.add_argument("--camera", default="realsense-d435", metavar="NAME|PATH",
                        help=f"camera preset ({', '.join(sorted(CAMERA_PRESETS))}) or an intrinsics .json "
                        "(default realsense-d435)")
    parser.add_argument("--size", default=None, metavar="WxH", help="rescale the camera to this image size")
    parser.add_argument("--preset", default="default", choices=sorted(SCENE_PRESETS),
                        help="scene difficulty preset (default: default)")
    parser.add_argument("--apple-density", type=float, default=None, metavar="PER_M2",
                        help="apples per square metre of the near wall")
    parser.add_argument("--leaf-density", type=float, default=None, metavar="PER_M2",
                        help="leaves per square metre of the near wall")
    parser.add_argument("--overlap-rate", type=float, default=None, metavar="P",
                        help="probability that an apple starts a cluster (0..1)")
    parser.add_argument("--ideal-depth", action="store_true",
                        help="exact depth: no noise, holes, quantisation beyond the mm PNG, or borders")
    parser.add_argument("--misregistration", type=int, default=0, metavar="PX",
                        help="shift depth against colour by up to PX pixels per scene")
    parser.add_argument("--preview", action="store_true", help="also write DIR/preview.png (contact sheet)")
    add_json_flag(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from pomona.data.synthetic import SensorModel, write_synthetic
    from pomona.errors import ConfigError

    if args.num < 0:
        raise ConfigError(f"--num must be >= 0, got {args.num}", "--num")
    if args.misregistration < 0:
        raise ConfigError(f"--misregistration must be >= 0, got {args.misregistration}", "--misregistration")
    sensor = SensorModel.ideal() if args.ideal_depth else SensorModel()
    sensor = dataclasses.replace(sensor, misregistration_px=args.misregistration)
    summary = write_synthetic(
        args.out, args.num, seed=args.seed, camera=args.camera, size=args.size, preset=args.preset, sensor=sensor,
        preview=args.preview, progress=not args.json, apple_density=args.apple_density,
        leaf_density=args.leaf_density, overlap_rate=args.overlap_rate,
    )

    def text(s):
        lines = [f"wrote {s['images']} scenes to {s['out_dir']}",
                 f"apples: {s['apples']} annotated ({s['background_row_apples']} in the next row, "
                 f"{s['occluded_apples']} less than half visible, {s['pickable_apples']} pickable)",
                 f"annotations: {s['annotations']}"]
        if "preview" in s:
            lines.append(f"preview: {s['preview']}")
        return "\n".join(lines)

    emit(args, summary, text)
    return 0
