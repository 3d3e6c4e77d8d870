"""Checkpoints: model + optimizer + scheduler + schedule position + RNG states + config, in one file.

Files are written atomically and read with ``torch.load(weights_only=True)``, so they hold only
tensors and primitive containers (RNG states are stored as tensors / lists / tuples). A
checkpoint names the model it holds (``model_name`` + ``model_kwargs``) so that
:func:`load_model` can rebuild it through :func:`pomona.models.build_model`, and the input size it
was trained at (``input_size``: ``{"min_size", "max_size"}`` of its resize transform, see
:mod:`pomona.engine.input_size`), which the rebuilt model runs at.
"""

from __future__ import annotations

import io
import os
import pickle
import random
import zipfile
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Union

import numpy as np
import torch
import torch.nn as nn

from pomona.engine.input_size import input_size_of, set_input_size
from pomona.errors import CheckpointError, PomonaError
from pomona.utils.io import atomic_write_bytes

PathLike = Union[str, "os.PathLike[str]"]

__all__ = [
    "FORMAT",
    "save_checkpoint",
    "load_checkpoint",
    "load_model",
    "model_from_checkpoint",
    "model_identity",
    "inference_state",
    "export_weights",
    "capture_rng_state",
    "restore_rng_state",
]

FORMAT = "pomona-checkpoint"
VERSION = 1


def model_identity(model: nn.Module) -> tuple[Optional[str], Dict[str, Any]]:
    """(registered name, builder kwargs) a model was built with, if :func:`attach_identity` set them."""
    model = getattr(model, "module", model)  # DDP wrapper
    return getattr(model, "pomona_name", None), dict(getattr(model, "pomona_kwargs", {}) or {})


def attach_identity(model: nn.Module, name: str, kwargs: Mapping[str, Any]) -> nn.Module:
    """Record the registry name and builder kwargs on a model so checkpoints can rebuild it."""
    model.pomona_name = name  # type: ignore[attr-defined]
    model.pomona_kwargs = dict(kwargs)  # type: ignore[attr-defined]
    return model


def capture_rng_state() -> Dict[str, Any]:
    """Python, numpy and torch (CPU and CUDA) RNG states as weights_only-safe values."""
    np_state = np.random.get_state()
    state: Dict[str, Any] = {
        "python": random.getstate(),
        "numpy": {
            "kind": str(np_state[0]),
            "keys": torch.from_numpy(np.asarray(np_state[1], dtype=np.int64)),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: Mapping[str, Any]) -> None:
    version, internal, gauss = state["python"]
    random.setstate((int(version), tuple(int(v) for v in internal), gauss))
    npst = state["numpy"]
    np.random.set_state((npst["kind"], npst["keys"].numpy().astype(np.uint32), npst["pos"], npst["has_gauss"],
                         npst["cached_gaussian"]))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(list(state["cuda"]))


def _check_primitive(value: Any, where: str) -> None:
    if value is None or isinstance(value, (bool, int, float, str, torch.Tensor, torch.Size)):
        return
    if isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _check_primitive(v, f"{where}[{i}]")
        return
    if isinstance(value, dict):
        for k, v in value.items():
            _check_primitive(v, f"{where}.{k}")
        return
    raise CheckpointError(f"cannot store {where} of type {type(value).__name__} (only tensors and primitives)")


def save_checkpoint(
    path: PathLike,
    model: nn.Module,
    optimizer: Optional[torch.optim.Optimizer] = None,
    scheduler: Any = None,
    **state: Any,
) -> Path:
    """Write a checkpoint atomically.

    Args:
        path: destination ``.pt`` file.
        model: the model (a DDP wrapper is unwrapped); its registry identity is stored when known,
            or pass ``model_name=`` / ``model_kwargs=`` explicitly.
        optimizer, scheduler: their ``state_dict()`` is stored when given.
        **state: anything else (``epoch``, ``iteration``, ``config``, ``rng``, ``metrics``, ...); must be
            tensors or primitive containers.

    Returns:
        the path written.
    """
    path = Path(path)
    module = getattr(model, "module", model)
    name, kwargs = model_identity(module)
    payload: Dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "model_name": state.pop("model_name", name),
        "model_kwargs": state.pop("model_kwargs", kwargs),
        "model": {k: v.detach().cpu() for k, v in module.state_dict().items()},
    }
    input_size = input_size_of(module)
    if input_size is not None:
        payload["input_size"] = input_size
    if optimizer is not None:
        payload["optimizer"] = optimizer.state_dict()
    if scheduler is not None:
        payload["scheduler"] = scheduler.state_dict()
    payload.update(state)
    _check_primitive({k: v for k, v in payload.items() if k != "model"}, "checkpoint")
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    atomic_write_bytes(path, buffer.getvalue())
    return path


def load_checkpoint(path: PathLike, map_location: Any = "cpu") -> Dict[str, Any]:
    """Read a pomona checkpoint safely (``weights_only=True``).

    Raises:
        CheckpointError: naming the file, when it is missing, truncated, unsafe or not a pomona checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError("checkpoint file not found", path)
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; a cut-off one loses its directory
        raise CheckpointError("truncated or not a torch checkpoint file (no zip archive directory)", path)
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"not a safe checkpoint (weights_only load refused: {first})", path) from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"cannot read the checkpoint; truncated or not a torch file ({first})", path) from None
    if not isinstance(data, dict) or data.get("format") != FORMAT or "model" not in data:
        raise CheckpointError("not a pomona checkpoint (no 'format: pomona-checkpoint' entry)", path)
    if int(data.get("version", 0)) > VERSION:
        raise CheckpointError(f"checkpoint version {data['version']} is newer than this pomona ({VERSION})", path)
    return data


def inference_state(data: Mapping[str, Any]) -> Mapping[str, torch.Tensor]:
    """The weights to predict with: the EMA of the weights when training kept one, else the weights.

    A training checkpoint keeps the raw weights under ``model`` (training resumes from them) and,
    with ``solver.ema_decay > 0``, their moving average under ``ema``; evaluation, prediction,
    fine-tuning and export use the average.
    """
    ema = data.get("ema")
    return ema if isinstance(ema, Mapping) and ema else data["model"]


def load_state_into(model: nn.Module, state_dict: Mapping[str, torch.Tensor], source: Any) -> None:
    """``model.load_state_dict(strict=True)`` with mismatches reported as :class:`CheckpointError`."""
    module = getattr(model, "module", model)
    try:
        module.load_state_dict(state_dict, strict=True)
    except RuntimeError as exc:
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        detail = "; ".join(lines[1:4]) if len(lines) > 1 else lines[0] if lines else ""
        raise CheckpointError(f"weights do not fit the model (wrong architecture?): {detail[:400]}", source) from None


def load_model(path: PathLike, device: Any = "cpu", eval_mode: bool = True) -> nn.Module:
    """Rebuild the model stored in a checkpoint and load its weights.

    Args:
        path: a checkpoint written by :func:`save_checkpoint` (e.g. by ``pomona train``).
        device: where to put the model.
        eval_mode: put the model in ``eval()`` mode.

    Returns:
        the model, carrying its registry identity (``model.pomona_name``).

    Raises:
        CheckpointError: missing / truncated / not pomona / no model name / wrong architecture.
    """
    return model_from_checkpoint(load_checkpoint(path), path, device, eval_mode)


def model_from_checkpoint(data: Mapping[str, Any], source: Any = None, device: Any = "cpu",
                          eval_mode: bool = True) -> nn.Module:
    """:func:`load_model` on an already loaded checkpoint dict (``source`` names it in errors)."""
    name = data.get("model_name")
    if not name:
        raise CheckpointError("the checkpoint does not name its model (model_name is empty)", source)
    kwargs = dict(data.get("model_kwargs") or {})
    _import_config_modules(data)
    from pomona.models import build_model

    try:
        model = build_model(name, **kwargs)
    except PomonaError as exc:
        raise CheckpointError(f"cannot rebuild model {name!r}: {exc}", source) from None
    except TypeError as exc:
        raise CheckpointError(f"cannot rebuild model {name!r} with {kwargs}: {exc}", source) from None
    load_state_into(model, inference_state(data), source)
    attach_identity(model, name, kwargs)
    stored = data.get("input_size")
    if isinstance(stored, Mapping) and stored.get("min_size") and input_size_of(model) not in (None, dict(stored)):
        # the size it was trained at, even where model_kwargs left it to a builder default that has changed
        set_input_size(model, stored.get("train_min_sizes") or stored["min_size"], stored.get("max_size"))
    model.to(device)
    if eval_mode:
        model.eval()
    return model


def export_weights(src: PathLike, dst: PathLike, half: bool = False, **extra: Any) -> Path:
    """Write a deployable copy of a training checkpoint: model weights, model identity, config and
    categories only (no optimizer, scheduler or RNG state: about half the size with SGD momentum).

    Args:
        half: store floating-point weights as float16 (half again); :func:`load_model` casts them back.
        **extra: more entries to store (e.g. ``metrics=...`` for a model card).
    """
    data = load_checkpoint(src)
    model = {k: (v.half() if half and v.is_floating_point() else v) for k, v in inference_state(data).items()}
    payload: Dict[str, Any] = {k: data[k] for k in ("format", "version", "model_name", "model_kwargs", "input_size",
                                                    "config", "categories", "epoch", "iteration") if k in data}
    payload.update(model=model, exported_from=str(src), half=bool(half), **extra)
    _check_primitive({k: v for k, v in payload.items() if k != "model"}, "checkpoint")
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    atomic_write_bytes(dst, buffer.getvalue())
    return Path(dst)


def _import_config_modules(data: Mapping[str, Any]) -> None:
    """Import the modules the training config listed under ``imports`` (custom model registrations)."""
    import importlib

    config = data.get("config") or {}
    for module in config.get("imports", []) if isinstance(config, dict) else []:
        try:
            importlib.import_module(module)
        except ImportError:
            pass  # the model may be registered elsewhere; build_model reports an unknown name clearly
