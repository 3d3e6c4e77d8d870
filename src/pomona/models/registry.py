"""Build models by name.

Model modules register builders with :func:`register_model`; builders take keyword-only
arguments (``num_classes`` at least) and return an ``nn.Module`` that follows the
torchvision detection contract (see ``pomona.models``).
"""

from __future__ import annotations

import importlib
from typing import Callable, Dict, List

import torch.nn as nn

from pomona.errors import ModelError

__all__ = ["register_model", "build_model", "list_models", "get_builder"]

_BUILDERS: Dict[str, Callable[..., nn.Module]] = {}
# Modules whose import registers builders; imported on first use so `import pomona` stays light.
_MODEL_MODULES = ("pomona.models.solov2", "pomona.models.rcnn", "pomona.models.efficientnet_lite",
                  "pomona.models.mask_scoring_rcnn", "pomona.models.yolact")
_loaded = False


def register_model(name: str) -> Callable[[Callable[..., nn.Module]], Callable[..., nn.Module]]:
    def decorator(fn: Callable[..., nn.Module]) -> Callable[..., nn.Module]:
        if name in _BUILDERS and _BUILDERS[name] is not fn:
            raise ModelError(f"model name {name!r} is registered twice")
        _BUILDERS[name] = fn
        return fn

    return decorator


def _load_all() -> None:
    global _loaded
    if _loaded:
        return
    for mod in _MODEL_MODULES:
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as exc:  # a model family not present in this build
            if exc.name != mod:
                raise
    _loaded = True


def list_models() -> List[str]:
    _load_all()
    return sorted(_BUILDERS)


def get_builder(name: str) -> Callable[..., nn.Module]:
    _load_all()
    if name not in _BUILDERS:
        raise ModelError(f"unknown model {name!r}; known models: {', '.join(sorted(_BUILDERS)) or 'none'}")
    return _BUILDERS[name]


def build_model(name: str, **kwargs) -> nn.Module:
    """Build the model registered as ``name`` with the builder's keyword arguments."""
    return get_builder(name)(**kwargs)
