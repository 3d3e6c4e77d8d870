"""Helpers shared by the verbs: JSON output, number formatting, the inference and input-size flags."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any, Callable, List, Optional

import numpy as np


def add_json_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the result as JSON instead of text")


def _default(obj: Any):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return str(obj)


def to_json(data: Any) -> str:
    return json.dumps(data, indent=2, default=_default)


def emit(args: argparse.Namespace, data: Any, text: Optional[Callable[[Any], str]] = None) -> None:
    """Print ``data`` as JSON when ``--json`` was given, else as ``text(data)``."""
    if getattr(args, "json", False) or text is None:
        sys.stdout.write(to_json(data) + "\n")
    else:
        sys.stdout.write(text(data).rstrip("\n") + "\n")


def add_overrides_argument(parser: argparse.ArgumentParser, help: str) -> None:
    """``key=value ...`` config overrides: the one convention of every verb that takes them.

    They may stand anywhere after the verb's positional arguments -- before, between or after its
    options (``pomona train CONFIG a=1 --out DIR b=2``): :func:`gather_overrides` adds the ones
    argparse leaves over, in the order given.
    """
    parser.add_argument("overrides", nargs="*", metavar="key=value", help=help)
    parser.set_defaults(takes_overrides=True)


def gather_overrides(parser: argparse.ArgumentParser, args: argparse.Namespace, extra: List[str]) -> None:
    """Append the arguments ``parse_known_args`` left over to ``args.overrides`` where the verb takes
    overrides (:func:`add_overrides_argument`); anything else left over is argparse's usual error."""
    if not extra:
        return
    stray = [item for item in extra if item.startswith("-") or not getattr(args, "takes_overrides", False)]
    if stray:
        parser.error(f"unrecognized arguments: {' '.join(stray)}")
    args.overrides = [*args.overrides, *extra]


INPUT_SIZE_HELP = ("N: shorter side N, longer side at most N (square N tiles, a 640x480 frame at 640); "
                   "WxH: shorter side min(W,H), longer side at most max(W,H)")


def add_input_size_flag(parser: argparse.ArgumentParser, what: str) -> None:
    """``--input-size N|WxH`` (parsed by :func:`pomona.engine.input_size.parse_input_size`)."""
    parser.add_argument("--input-size", metavar="N|WxH", default=None, help=f"{what}. {INPUT_SIZE_HELP}")


def add_inference_flags(parser: argparse.ArgumentParser, default: str = "fast") -> None:
    """``--precision / --backend / --reference``: the inference path of a model (see pomona.inference).

    ``default="fast"``: without flags the fast CPU path runs; ``"reference"``: fp32 eager runs
    unless a flag asks for another path.
    """
    group = parser.add_argument_group("inference path")
    group.add_argument("--precision", choices=("auto", "fp32", "bf16"), default=None,
                       help="auto = bf16 where the CPU has AMX / AVX512-BF16, else fp32"
                            + (" (default auto)" if default == "fast" else ""))
    group.add_argument("--backend", choices=("eager", "compile", "onnxruntime", "openvino"), default=None,
                       help="eager (default), torch.compile, onnxruntime (fp32) or openvino (fp32/bf16; "
                            "the fastest on Intel CPUs, pomona[deploy])")
    group.add_argument("--reference", action="store_true",
                       help="plain fp32 eager with full-size mask pasting (what fast paths are checked against)"
                            + (" (the default here)" if default == "reference" else ""))
    parser.set_defaults(inference_default=default)


def inference_config(args: argparse.Namespace):
    """The :class:`~pomona.inference.InferenceConfig` the flags of :func:`add_inference_flags` ask for."""
    from pomona.errors import ConfigError
    from pomona.inference import REFERENCE, InferenceConfig

    asked = args.precision is not None or args.backend is not None
    if args.reference:
        if asked:
            raise ConfigError("--reference runs plain fp32 eager; drop --precision/--backend", "--reference")
        return REFERENCE
    if not asked and getattr(args, "inference_default", "fast") == "reference":
        return REFERENCE
    return InferenceConfig(precision=args.precision or "auto", backend=args.backend or "eager")


def add_threads_flag(parser: argparse.ArgumentParser) -> None:
    """``--threads N``: torch's intra-op threads for the run (see :func:`apply_threads`)."""
    parser.add_argument(
        "--threads", type=int, default=None, metavar="N",
        help="CPU threads for the model (default: torch's, one per core); on a machine busy with other "
             "work, fewer threads than cores can be many times faster. The output says which count ran",
    )


def apply_threads(args: argparse.Namespace) -> int:
    """Set ``--threads`` (when given) and return the thread count the run uses, for its output."""
    import torch

    from pomona.errors import ConfigError

    threads = getattr(args, "threads", None)
    if threads is not None:
        if threads < 1:
            raise ConfigError(f"--threads must be >= 1, got {threads}", "--threads")
        torch.set_num_threads(int(threads))
    return int(torch.get_num_threads())
