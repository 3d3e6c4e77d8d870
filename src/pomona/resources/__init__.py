"""Files shipped inside the package: the built-in model and its model card.

:func:`builtin_model_path` is the one place that knows where the built-in weights are; the
predictor (``--model builtin``, the default), the demo and the benchmark ask it.
"""

from __future__ import annotations

from importlib import resources as _resources
from pathlib import Path

from pomona.errors import ModelError

__all__ = ["BUILTIN_MODEL", "builtin_model_path", "model_card_path"]

#: file name of the built-in model inside this package
BUILTIN_MODEL = "demo_model.pt"


def _path(name: str) -> Path:
    return Path(str(_resources.files(__name__) / name))


def builtin_model_path() -> Path:
    """Path of the built-in model's checkpoint (raises :class:`~pomona.errors.ModelError` when
    this install lacks it, e.g. a source tree without the weights)."""
    path = _path(BUILTIN_MODEL)
    if not path.is_file():
        raise ModelError("the built-in model is not in this install; pass --model CKPT or --masks gt", path)
    return path


def model_card_path() -> Path:
    """Path of the built-in model's card (data, licences, recipe, metrics)."""
    return _path("MODEL_CARD.md")
