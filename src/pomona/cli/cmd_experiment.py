"""`pomona experiment <name>`: the papers' tables and figures as reproducible runs.

Each experiment is one entry of :data:`EXPERIMENTS`, made by decorating a function that adds its
arguments with :func:`experiment`; the function returns the ``run(args) -> int`` to call. Adding an
experiment means adding one such function here (and its module under ``pomona/experiments/``).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Callable, Dict, Tuple

from pomona.cli._common import add_json_flag, emit

ORDER = 80

AddArguments = Callable[[argparse.ArgumentParser], Callable[[argparse.Namespace], int]]
#: name -> (help, function adding the arguments and returning the run function)
EXPERIMENTS: Dict[str, Tuple[str, AddArguments]] = {}


def experiment(name: str, help: str) -> Callable[[AddArguments], AddArguments]:
    def decorator(fn: AddArguments) -> AddArguments:
        EXPERIMENTS[name] = (help, fn)
        return fn

    return decorator


def register(subparsers) -> None:
    p = subparsers.add_parser("experiment", help="run one of the papers' experiments (tables, figures, JSON)")
    sub = p.add_subparsers(dest="experiment", metavar="EXPERIMENT", required=True)
    for name, (text, add_arguments) in EXPERIMENTS.items():
        q = sub.add_parser(name, help=text, description=text)
        q.set_defaults(func=add_arguments(q))


def _default_shared_data() -> Path:
    env = os.environ.get("POMONA_SHARED_DATA")
    if env:
        return Path(env)
    # the shared/ folder beside the checkout (src/pomona/cli -> repository -> its parent)
    return Path(__file__).resolve().parents[4] / "shared" / "data"


@experiment("localization", "picking-point localization: the paper's method vs the robust one, with exact truth")
def _localization(p: argparse.ArgumentParser):
    p.add_argument("--num", type=int, default=20, help="synthetic scenes (0 = only the real check)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--masks", default="gt", help="'gt' (the generator's masks) or a model checkpoint")
    p.add_argument("--camera", default="realsense-d435", help="synthetic camera preset")
    p.add_argument("--size", default="640x480", help="synthetic image size WxH")
    p.add_argument("--preset", default="default", help="synthetic scene preset (default, hard-occlusion)")
    p.add_argument("--data", default=None, help="shared real-data folder (default: ../shared/data beside the checkout)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", required=True, help="output folder")
    add_json_flag(p)

    def run(args: argparse.Namespace) -> int:
        from pomona.data.synthetic import parse_size
        from pomona.errors import ConfigError
        from pomona.experiments.localization import run_localization

        if args.num < 0:
            raise ConfigError(f"--num must be >= 0, got {args.num}")
        data = Path(args.data) if args.data else _default_shared_data()
        result = run_localization(
            args.out, num=args.num, seed=args.seed, masks=args.masks, data_dir=data,
            camera=args.camera, size=parse_size(args.size), preset=args.preset, device=args.device,
        )
        result.get("synthetic", {}).pop("records", None)  # per-apple records stay in the JSON file
        emit(args, result, lambda r: _localization_text(r, args.out))
        return 0

    return run


def _localization_text(result, out) -> str:
    from pomona.experiments.localization import markdown_report

    return markdown_report(result) + f"\nwritten to {out}/localization.{{md,json}}" + (
        " and localization_errors.png" if "synthetic" in result else ""
    )
