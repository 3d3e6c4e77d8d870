"""`pomona model list` / `pomona model info NAME|CKPT [--input-size N|WxH]`: what a model is and what it costs.

FLOPs are counted with ``torch.utils.flop_counter.FlopCounterMode`` for every model alike. It
counts convolutions and matrix products as 2 x multiply-adds (FLOPs, not MACs) and ignores
element-wise ops, norms and resampling; MACs = FLOPs / 2 are printed beside it (mmcv-style
counters, which many papers use, report MACs under the name "FLOPs"). The counting lives in
:mod:`pomona.model_info`; this module only parses and prints.
"""

from __future__ import annotations

import argparse
from typing import Any

from pomona.cli._common import add_input_size_flag, add_json_flag, emit
from pomona.errors import ConfigError

ORDER = 60

__all__ = ["register", "run"]

#: the counters live in pomona.model_info (an application module that imports torch); the names
#: stay importable from here, loaded on first use so that `pomona --help` imports no torch
_MODEL_INFO_NAMES = ("parse_size", "count_params", "count_flops", "measure_latency", "model_info", "resized_size",
                     "_is_checkpoint")


def __getattr__(name: str) -> Any:
    if name in _MODEL_INFO_NAMES:
        import pomona.model_info

        return getattr(pomona.model_info, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _text(info: dict) -> str:
    params = info["params"]
    lines = [
        f"{info['model']} ({info['num_classes']} class{'es' if info['num_classes'] != 1 else ''})",
        f"  params     {params['total'] / 1e6:.3f}M ({params['trainable'] / 1e6:.3f}M trainable)",
    ]
    for key, value in params.items():
        if key not in ("total", "trainable"):
            lines.append(f"    {key:<22} {value / 1e6:.3f}M")
    if info.get("input_size"):
        from pomona.engine.input_size import describe_input_size

        note = "" if info["input_size"]["source"] != "the model's defaults" else \
            "; not applied below: --input is the network input (give --input-size to resize it)"
        lines.append(f"  input size {describe_input_size(info['input_size'])}{note}")
    size = info.get("network_input", info["input"])
    lines.append(f"  FLOPs      {info['gflops']:.2f} G ({info['gmacs']:.2f} GMACs) at {size['width']}x{size['height']}"
                 f" [{info['measured']}]")
    if "latency_s" in info:
        lat = info["latency_s"]
        lines.append(f"  latency    {lat['median'] * 1000:.1f} ms median of {lat['repeats']} "
                     f"(after {lat['warmup']} warm-up, {lat['threads']} threads)")
    return "\n".join(lines)


def _catalog_text(catalog) -> str:
    from pomona.model_info import ROLES

    lines = []
    width = max(len(e["name"]) for e in catalog) + 2
    for role, heading in ROLES.items():
        members = [e for e in catalog if e["role"] == role]
        if members:
            lines += ([""] if lines else []) + [f"{heading}:"]
            lines += [f"  {e['name']:<{width}}{e['summary']}" for e in members]
    return "\n".join(lines)


def register(subparsers) -> None:
    parser = subparsers.add_parser("model", help="list models or show a model's parameters, FLOPs and latency")
    sub = parser.add_subparsers(dest="model_command", metavar="COMMAND")
    lister = sub.add_parser("list", help="list the models that can be built by name: the paper's, the default "
                                         "edge model, the baselines")
    add_json_flag(lister)
    lister.set_defaults(func=run)
    info = sub.add_parser("info", help="parameters, FLOPs and forward latency of a model or checkpoint")
    info.add_argument("name", help="model name (see `pomona model list`) or a checkpoint (.pt)")
    info.add_argument("--input", default="640x480",
                      help="frame size WIDTHxHEIGHT (default 640x480): the network input of a model name, or, "
                           "with --input-size or a checkpoint, the frame the model resizes to its input size")
    add_input_size_flag(info, "the model's network input size (default: a checkpoint's trained size, "
                              "a model name's builder default)")
    info.add_argument("--num-classes", type=int, default=1, help="foreground classes (default 1)")
    info.add_argument("--repeats", type=int, default=5, help="timed forwards after 2 warm-up runs (default 5)")
    info.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    info.add_argument("--no-latency", action="store_true", help="skip the timing")
    add_json_flag(info)
    info.set_defaults(func=run)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    command = getattr(args, "model_command", None)
    if command == "list":
        from pomona.model_info import model_catalog

        catalog = model_catalog()
        emit(args, {e["name"]: {"role": e["role"], "summary": e["summary"]} for e in catalog},
             lambda _: _catalog_text(catalog))
        return 0
    if command != "info":
        print("usage: pomona model {list,info} ...")
        return 1
    if args.num_classes < 1:
        raise ConfigError(f"--num-classes must be at least 1, got {args.num_classes}", "--num-classes")
    if args.repeats < 1:
        raise ConfigError(f"--repeats must be at least 1, got {args.repeats}", "--repeats")
    from pomona.engine.input_size import parse_input_size
    from pomona.model_info import model_info, parse_size

    input_size = None if args.input_size is None else parse_input_size(args.input_size)
    info = model_info(args.name, parse_size(args.input), num_classes=args.num_classes,
                      latency=not args.no_latency, repeats=args.repeats, threads=args.threads, input_size=input_size)
    emit(args, info, _text)
    return 0
