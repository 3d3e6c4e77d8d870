"""`pomona train CONFIG.yaml [key=value ...] [--resume] [--out DIR]` (also under torchrun)."""

from __future__ import annotations

import argparse

from pomona.cli._common import add_json_flag, emit

ORDER = 40


def _add_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint_last.pt exactly")
    parser.add_argument("--out", metavar="DIR", help="run folder (default: output_dir of the config)")
    add_json_flag(parser)


def split_overrides(args: argparse.Namespace, add_options) -> None:
    """Let options follow the overrides (``CONFIG a=1 --out DIR b=2``): argparse hands everything after
    CONFIG to ``args.overrides``; options found there are parsed into ``args`` and removed."""
    options = argparse.ArgumentParser(prog=f"pomona {args.verb}", add_help=False)
    add_options(options)
    parsed, rest = options.parse_known_args(args.overrides)
    for key, value in vars(parsed).items():
        if value not in (None, False):
            setattr(args, key, value)
        elif not hasattr(args, key):
            setattr(args, key, value)
    unknown = [item for item in rest if item.startswith("-")]
    if unknown:
        from pomona.errors import ConfigError

        raise ConfigError(f"unknown option {unknown[0]!r}", "command line")
    args.overrides = rest


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "train",
        help="train a model from a YAML config (single process, or DDP under torchrun)",
        description="Train a model. Overrides are dotted keys, e.g. solver.base_lr=0.005 data.train.limit=50. "
                    "Multi-GPU / multi-node: torchrun --nproc_per_node N -m pomona train CONFIG.yaml",
    )
    parser.add_argument("config", help="YAML config (may use _base_: other.yaml)")
    parser.add_argument("overrides", nargs=argparse.REMAINDER, metavar="key=value", help="config overrides")
    _add_options(parser)
    parser.set_defaults(func=run)


def _text(result) -> str:
    lines = [
        f"run folder:   {result['output_dir']}",
        f"checkpoint:   {result['checkpoint']}",
        f"iterations:   {result['iteration']} / {result['total_iterations']} (epoch {result['epoch']})"
        + ("  [stopped early]" if result["stopped_early"] else ""),
        f"train time:   {result['train_time_s']:.1f} s ({result['images_per_s'] or 0:.2f} images/s, "
        f"{result['world_size']} process(es))",
    ]
    if result.get("last_losses"):
        lines.append("last losses:  " + ", ".join(f"{k}={v:.4f}" for k, v in result["last_losses"].items()))
    metrics = result.get("metrics")
    if metrics:
        from pomona.cli.cmd_val import summary_lines

        lines += ["", "validation:"] + ["  " + ln for ln in summary_lines(metrics)]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from pomona.engine import distributed as D
    from pomona.engine.config import load_config
    from pomona.engine.train import train

    split_overrides(args, _add_options)
    config = load_config(args.config, args.overrides)
    try:
        result = train(config, resume=args.resume, out_dir=args.out)
        if D.is_main_process():
            emit(args, result, _text)
    finally:
        D.cleanup_distributed()
    return 0
