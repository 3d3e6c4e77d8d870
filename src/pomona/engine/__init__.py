"""Training and evaluation: configs, the train loop (single process or DDP), metrics, checkpoints.

Plain functions for runners and tests:

* :func:`pomona.engine.config.load_config` — YAML + ``_base_`` + ``key=value`` overrides -> config dict.
* :func:`pomona.engine.train.train` — ``config -> result dict`` (checkpoints, logs, final evaluation).
* :func:`pomona.engine.evaluate.evaluate` — ``model, samples -> metrics dict``.
* :mod:`pomona.engine.checkpoint` — ``save_checkpoint``, ``load_checkpoint``, ``load_model``,
  ``export_weights`` (weights-only copy for shipping a model).
* :mod:`pomona.engine.input_size` — ``parse_input_size``, ``input_size_of``, ``set_input_size``: the
  network input size a model runs at (recorded in checkpoints).

Submodules are imported lazily so that ``import pomona.engine`` stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["load_config", "train", "evaluate", "save_checkpoint", "load_checkpoint", "load_model", "export_weights"]

_LAZY = {
    "load_config": "pomona.engine.config",
    "train": "pomona.engine.train",
    "evaluate": "pomona.engine.evaluate",
    "save_checkpoint": "pomona.engine.checkpoint",
    "load_checkpoint": "pomona.engine.checkpoint",
    "load_model": "pomona.engine.checkpoint",
    "export_weights": "pomona.engine.checkpoint",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'pomona.engine' has no attribute {name!r}")
