"""`pomona train CONFIG.yaml [key=value ...] [--resume] [--out DIR]` (also under torchrun)."""

from __future__ import annotations

import argparse
from typing import Any, Dict, Optional

from pomona.cli._common import add_input_size_flag, add_json_flag, add_overrides_argument, emit
from pomona.errors import ConfigError

ORDER = 40


def _add_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint_last.pt exactly")
    parser.add_argument("--out", metavar="DIR", help="run folder (default: output_dir of the config)")
    add_input_size_flag(parser, "train at this network input size (sets model.kwargs.min_size/max_size; "
                                "the checkpoint records it)")
    add_json_flag(parser)


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "train",
        help="train a model from a YAML config (single process, or DDP under torchrun)",
        description="Train a model. Overrides are dotted keys, e.g. solver.base_lr=0.005 data.train.limit=50. "
                    "Multi-GPU / multi-node: torchrun --nproc_per_node N -m pomona train CONFIG.yaml",
    )
    parser.add_argument("config", help="YAML config (may use _base_: other.yaml)")
    add_overrides_argument(parser, "config overrides (also after the options)")
    _add_options(parser)
    parser.set_defaults(func=run)


def _text(result) -> str:
    from pomona.engine.input_size import describe_input_size

    lines = [
        f"run folder:   {result['output_dir']}",
        *([f"input size:   {describe_input_size(result['input_size'])}"] if result.get("input_size") else []),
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


def _trained_size(checkpoint: str, source: str) -> Optional[Dict[str, Any]]:
    """The input size the checkpoint records (None where the model has no resize transform)."""
    from pathlib import Path

    from pomona.engine.checkpoint import load_checkpoint

    if not Path(checkpoint).is_file():
        return None
    size = load_checkpoint(checkpoint).get("input_size")
    return {**size, "source": source} if size else None


def run(args: argparse.Namespace) -> int:
    from pomona.engine import distributed as D
    from pomona.engine.config import apply_overrides, load_config
    from pomona.engine.input_size import parse_input_size
    from pomona.engine.train import train

    overrides = list(args.overrides)
    if args.input_size is not None:
        min_size, max_size = parse_input_size(args.input_size)
        for item in overrides:
            model = apply_overrides({}, [item]).get("model")
            kwargs = model.get("kwargs") if isinstance(model, dict) else None
            if isinstance(kwargs, dict) and {"min_size", "max_size"} & set(kwargs):
                raise ConfigError(f"the input size is given twice (--input-size and {item!r}); give one",
                                  "command line")
        overrides += [f"model.kwargs.min_size={min_size}", f"model.kwargs.max_size={max_size}"]
    config = load_config(args.config, overrides)
    try:
        result = train(config, resume=args.resume, out_dir=args.out)
        if D.is_main_process():
            source = ("--input-size" if args.input_size is not None else "the config"
                      if {"min_size", "max_size"} & set(config["model"]["kwargs"]) else "the model's defaults")
            result["input_size"] = _trained_size(result["checkpoint"], source)
            emit(args, result, _text)
    finally:
        D.cleanup_distributed()
    return 0
