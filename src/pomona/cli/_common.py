"""Helpers shared by the verbs: JSON output, number formatting."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any, Callable, Optional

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
