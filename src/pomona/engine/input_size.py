"""The network input size on the command line: ``model.kwargs`` size overrides of a checkpoint run.

The input size itself (parse it, read it off a model, change it, check images against it) lives
in :mod:`pomona.models.input_size` and is re-exported here under its old import path; models
check their images against it, and models sit below the engine.
"""

from __future__ import annotations

from typing import Any, Optional, Sequence, Tuple

from pomona.engine.config import apply_overrides
from pomona.errors import ConfigError
from pomona.models.input_size import *  # noqa: F401,F403
from pomona.models.input_size import __all__ as _MODEL_NAMES
from pomona.models.input_size import _KEYS as SIZE_KEYS
from pomona.models.input_size import _positive as positive_size
from pomona.models.input_size import parse_input_size

__all__ = [*_MODEL_NAMES, "input_size_overrides"]


def input_size_overrides(overrides: Sequence[str], flag: Optional[str], flag_name: str = "--input-size"
                         ) -> Tuple[Optional[Tuple[Any, Optional[int]]], Optional[str], list]:
    """Split the ``model.*`` overrides off a command line that runs a checkpoint's model.

    The model of a checkpoint is rebuilt from the checkpoint's ``model_name`` and ``model_kwargs``,
    so a ``model.*`` override would be accepted and ignored. Only the input size can change
    after the model is built: ``model.kwargs.min_size`` / ``max_size`` take effect (as
    ``--input-size`` does); any other ``model.*`` override raises.

    Returns:
        ``((min_size, max_size) or None, where it came from, the other overrides)``; a None in the
        pair keeps the checkpoint's value.

    Raises:
        ConfigError: naming an override that cannot apply to a checkpoint, a bad size, or the
            size given twice.
    """
    rest, asked = [], {}
    for item in overrides:
        if item.partition("=")[0].strip().split(".")[0] != "model":
            rest.append(item)
            continue
        parsed = apply_overrides({}, [item])["model"]  # also rejects unknown keys, e.g. model.nme
        kwargs = parsed.get("kwargs")
        if set(parsed) != {"kwargs"} or not isinstance(kwargs, dict) or not kwargs or set(kwargs) - set(SIZE_KEYS):
            raise ConfigError(
                f"override {item!r} cannot apply to a checkpoint: its model is rebuilt from the checkpoint's "
                f"model_name and model_kwargs; only the input size can change (use {flag_name} N or WxH, "
                "or model.kwargs.min_size=/max_size=)", "command line")
        for key, value in kwargs.items():
            values = value if isinstance(value, list) and value else [value]
            for v in values:
                positive_size(v, item, "command line")
            asked[key] = list(values) if isinstance(value, list) else value
    if flag is not None:
        if asked:
            raise ConfigError(f"the input size is given twice ({flag_name} and a model.kwargs override); "
                              "give one", "command line")
        return parse_input_size(flag, flag_name), flag_name, rest
    if asked:
        if isinstance(asked.get("max_size"), list):
            raise ConfigError(f"model.kwargs.max_size must be one number, got {asked['max_size']}", "command line")
        return (asked.get("min_size"), asked.get("max_size")), "model.kwargs override", rest
    return None, None, rest
