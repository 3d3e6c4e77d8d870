"""`pomona experiment <name>`: the papers' tables and figures as reproducible runs.

Each experiment is one entry of :data:`EXPERIMENTS`, made by decorating a function that adds its
arguments with :func:`experiment`; the function returns the ``run(args) -> int`` to call. Adding an
experiment means adding one such function here (and its module under ``pomona/experiments/``).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Callable, Dict, Tuple

from pomona.cli._common import add_json_flag, add_overrides_argument, emit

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


def _add_scene_arguments(p: argparse.ArgumentParser, zero: str) -> None:
    """``--num`` synthetic scenes (``zero``: what 0 means), ``--seed`` and ``--data``, shared by the
    experiments that score synthetic scenes beside the real frames."""
    p.add_argument("--num", type=int, default=20, help=f"synthetic scenes (0 = {zero})")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data", default=None, help="shared real-data folder (default: ../shared/data beside the checkout)")


def _shared_data(args: argparse.Namespace) -> Path:
    """The checked ``--num`` and the real-data folder of :func:`_add_scene_arguments`."""
    from pomona.errors import ConfigError
    from pomona.experiments.real_data import default_shared_data

    if args.num < 0:
        raise ConfigError(f"--num must be >= 0, got {args.num}")
    return Path(args.data) if args.data else default_shared_data()


@experiment("localization", "picking-point localization: the paper's method vs the robust one, with exact truth")
def _localization(p: argparse.ArgumentParser):
    _add_scene_arguments(p, "only the real check")
    p.add_argument("--masks", default="gt", help="'gt' (the generator's masks) or a model checkpoint")
    p.add_argument("--camera", default="realsense-d435", help="synthetic camera preset")
    p.add_argument("--size", default="640x480", help="synthetic image size WxH")
    p.add_argument("--preset", default="default", help="synthetic scene preset (default, hard-occlusion)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", required=True, help="output folder")
    add_json_flag(p)

    def run(args: argparse.Namespace) -> int:
        from pomona.data.synthetic import parse_size
        from pomona.experiments.localization import run_localization

        data = _shared_data(args)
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


@experiment("sizing", "fruit diameters on the real RGB-D frame vs calipers (table, scatter) and on synthetic scenes")
def _sizing(p: argparse.ArgumentParser):
    _add_scene_arguments(p, "only the real frame")
    p.add_argument("--out", required=True, help="output folder")
    add_json_flag(p)

    def run(args: argparse.Namespace) -> int:
        from pomona.experiments.sizing import markdown_report, run_sizing

        data = _shared_data(args)
        result = run_sizing(args.out, data_dir=data, num=args.num, seed=args.seed)
        emit(args, result, lambda r: markdown_report(r) + "\nwritten: " + ", ".join(r["files"].values()))
        return 0

    return run


# ------------------------------------------------------------------ the papers' tables (pomona.experiments.tables)
def _add_table_arguments(p: argparse.ArgumentParser, kind: str, example: str) -> None:
    p.add_argument("experiment_file", metavar="EXPERIMENT.yaml",
                   help=f"experiment definition (e.g. {example}): base training config, rows, budgets")
    add_overrides_argument(p, "overrides of the base training config (e.g. data.train.path=... solver.epochs=2), "
                              "also after the options")
    p.add_argument("--out", default=None, help="output folder (default: the file's output_dir)")
    p.add_argument("--checkpoints", nargs="+", default=[], metavar="ROW=CKPT",
                   help="evaluate these checkpoints instead of training the named rows (give it after "
                        "EXPERIMENT.yaml and the overrides)"
                        + (" (rows are named MODEL@nSIZE#rREPEAT)" if kind == "learning-curve" else
                           " (rows are named MODEL@original / MODEL@foreground)" if kind == "foreground" else ""))
    p.add_argument("--rows", default=None, help="comma-separated row names to run (default: all)")
    p.add_argument("--force", action="store_true", help="redo rows that already have a result")
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:1 (default: the config's train.device)")
    if kind == "learning-curve":
        p.add_argument("--sizes", default=None, help="comma-separated training-set sizes "
                                                     "(default: the file's, else 10,20,50,100,200,300,400,560)")
        p.add_argument("--repeats", type=int, default=None, help="random subsets per size (default: the file's, else 5)")
    if kind == "foreground":
        p.add_argument("--max-depth", type=float, default=None, help="metres (default: the file's, else 1.2)")
    add_json_flag(p)


def _parse_checkpoints(items) -> Dict[str, str]:
    from pomona.errors import ConfigError

    out: Dict[str, str] = {}
    for item in items:
        name, sep, path = item.rpartition("=")
        if not sep or not name or not path:
            raise ConfigError(f"--checkpoints entry {item!r} is not ROW=CHECKPOINT", "--checkpoints")
        out[name] = path
    return out


def _table_run(kind: str):
    def run(args: argparse.Namespace) -> int:
        import sys

        from pomona.errors import ConfigError
        from pomona.experiments import tables

        overrides = list(args.overrides) + ([f"train.device={args.device}"] if args.device else [])
        spec = tables.load_experiment(args.experiment_file, overrides, kind=kind)
        if args.rows:
            wanted = [n.strip() for n in args.rows.split(",") if n.strip()]
            missing = set(wanted) - {r.name for r in spec["rows"]}
            if missing:
                raise ConfigError(f"--rows: no rows named {sorted(missing)} (rows: {[r.name for r in spec['rows']]})",
                                  args.experiment_file)
            spec["rows"] = [r for r in spec["rows"] if r.name in wanted]
        if getattr(args, "sizes", None):
            try:
                spec["sizes"] = [int(v) for v in args.sizes.split(",") if v.strip()]
            except ValueError:
                raise ConfigError(f"--sizes must be comma-separated integers, got {args.sizes!r}", "--sizes") from None
        if getattr(args, "repeats", None) is not None:
            if args.repeats < 1:
                raise ConfigError(f"--repeats must be >= 1, got {args.repeats}", "--repeats")
            spec["repeats"] = args.repeats
        if getattr(args, "max_depth", None) is not None:
            spec["max_depth"] = args.max_depth
        out = args.out or spec.get("output_dir") or f"runs/experiments/{kind}"
        runner = {"ablation": tables.run_ablation, "compare": tables.run_compare,
                  "learning-curve": tables.run_learning_curve, "foreground": tables.run_foreground}[kind]
        log = None if args.json else (lambda line: print(line, file=sys.stderr, flush=True))
        result = runner(spec, out, checkpoints=_parse_checkpoints(args.checkpoints), force=args.force, log=log)
        emit(args, result, lambda r: Path(r["files"]["markdown"]).read_text(encoding="utf-8")
             + "\nwritten: " + ", ".join(r["files"].values()))
        return 0

    return run


@experiment("ablation", "the segmentation paper's Table 3 rows (baseline, +EfficientNetV2, +Att ...): F1, mAP")
def _ablation(p: argparse.ArgumentParser):
    _add_table_arguments(p, "ablation", "configs/experiments/ablation_cpu.yaml")
    return _table_run("ablation")


@experiment("compare", "the segmentation paper's Table 2: models x F1 / mAP / mIoU / FLOPs / Params / FPS")
def _compare(p: argparse.ArgumentParser):
    _add_table_arguments(p, "compare", "configs/experiments/compare_cpu.yaml")
    return _table_run("compare")


@experiment("learning-curve", "the detection paper's Fig. 5: AP vs training-set size, repeated random subsets")
def _learning_curve(p: argparse.ArgumentParser):
    _add_table_arguments(p, "learning-curve", "configs/experiments/learning_curve_cpu.yaml")
    return _table_run("learning-curve")


@experiment("foreground", "the detection paper's Original-RGB vs Foreground-RGB (depth > 1.2 m removed)")
def _foreground(p: argparse.ArgumentParser):
    _add_table_arguments(p, "foreground", "configs/experiments/foreground_cpu.yaml")
    return _table_run("foreground")
