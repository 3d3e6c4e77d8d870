"""Checkpoints: model + optimizer + scheduler + schedule position + RNG states + config, in one file.

Files are written atomically and read with ``torch.load(weights_only=True)``, so they hold only
tensors and primitive containers (RNG states are stored as tensors / lists / tuples). A
checkpoint names the model it holds (``model_name`` + ``model_kwargs``) so that
:func:`load_model` can rebuild it through :func:`pomona.models.build_model`, and the input size it
was trained at (``input_size``: ``{"min_size", "max_size"}`` of its resize transform, see
:mod:`pomona.engine.input_size`), which the rebuilt model runs at.

A checkpoint is data, never code. The training config it stores is read as untrusted data: only
registered names (models, backbones, dataset formats) resolve from it. What a config can ask to
run as code (``imports``, a ``source: factory`` dataset's ``module:function``) is honoured only
from a config file or overrides the user passes (:func:`stored_config` leaves it out), and a
checkpoint whose config lists ``imports`` that nobody imported is refused
(:func:`check_stored_imports`), so loading a file never imports or calls anything it names.
"""

from __future__ import annotations

import copy
import io
import os
import pickle
import random
import sys
import zipfile
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Tuple, Union

import numpy as np
import torch
import torch.nn as nn

from pomona.engine.input_size import input_size_of, set_input_size
from pomona.errors import CheckpointError, PomonaError
from pomona.utils.io import atomic_write_bytes, torch_load_refusal

PathLike = Union[str, "os.PathLike[str]"]

__all__ = [
    "FORMAT",
    "save_checkpoint",
    "load_checkpoint",
    "load_model",
    "model_from_checkpoint",
    "stored_config",
    "config_code_requests",
    "check_stored_imports",
    "refuse_code",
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
        raise CheckpointError(f"not a safe checkpoint: {torch_load_refusal(exc)}; pomona loads no code from a "
                              f"checkpoint", path) from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError) as exc:
        raise CheckpointError(f"cannot read the checkpoint; truncated or not a torch file "
                              f"({torch_load_refusal(exc)})", path) from None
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
    check_stored_imports(data, source)
    from pomona.models import build_model
    from pomona.models.builder_kwargs import check_model_kwargs

    try:
        check_model_kwargs(name, kwargs, "model_kwargs")  # a ConfigError naming the key, wrapped below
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


# ----------------------------------------------------------------------------- the stored config

def config_code_requests(config: Any) -> Dict[str, Any]:
    """What a config asks to run as code, by dotted key: ``imports`` (when it lists any) and the
    ``factory`` of every ``source: factory`` dataset of ``data.train`` / ``data.val`` (the parts of
    a ``source: mixed`` split included, as ``data.val.datasets[1].factory``)."""
    found: Dict[str, Any] = {}
    if not isinstance(config, Mapping):
        return found
    if config.get("imports"):
        found["imports"] = config["imports"]
    data = config.get("data")
    if isinstance(data, Mapping):
        for split in ("train", "val"):
            _factory_requests(data.get(split), f"data.{split}", found)
    return found


def _factory_requests(spec: Any, key: str, found: Dict[str, Any]) -> None:
    if not isinstance(spec, Mapping):
        return
    if spec.get("source") == "factory":
        found[f"{key}.factory"] = spec.get("factory")
    parts = spec.get("datasets")
    if spec.get("source") == "mixed" and isinstance(parts, (list, tuple)):
        for j, part in enumerate(parts):
            _factory_requests(part, f"{key}.datasets[{j}]", found)


def stored_config(data: Mapping[str, Any]) -> Tuple[Dict[str, Any], Dict[str, Any]]:
    """The training config a checkpoint stores, as data only: ``(config, left_out)``.

    ``imports`` is left out, and so is every data split that would call a dotted-path factory (it
    becomes ``{}``: no data); ``left_out`` maps each key left out (``"imports"``,
    ``"data.val.factory"``, ...) to what it asked for, so that a caller that needed it refuses with
    the key named (:func:`refuse_code`). Dataset options that widen the readers' trust
    (:data:`TRUST_WIDENING_KWARGS`: ``allow_outside_root``, raised ``limits``) are dropped as well.
    Overrides the user gives may set them again.
    """
    config = data.get("config")
    config = copy.deepcopy(dict(config)) if isinstance(config, Mapping) else {}
    left_out = config_code_requests(config)
    config.pop("imports", None)
    sections = config.get("data")
    if isinstance(sections, dict):
        for split in ("train", "val"):
            if any(key.startswith(f"data.{split}.") for key in left_out):
                sections[split] = {}
            else:
                _drop_trust_widening(sections.get(split))
                _drop_unread_keys(sections.get(split))
    return config, left_out


def _drop_unread_keys(spec: Any) -> None:
    """Remove a stored ``path`` / ``factory`` its dataset's source never read (a run configured before
    such keys became errors may have inherited one), so the stored config validates as it ran."""
    if not isinstance(spec, dict):
        return
    for key, reader in (("path", "folder"), ("factory", "factory")):
        if spec.get(key) is not None and spec.get("source") != reader:
            del spec[key]
    parts = spec.get("datasets")
    for part in parts if isinstance(parts, list) else []:
        _drop_unread_keys(part)


#: dataset options that widen what a reader trusts (``pomona.data.limits``): only the user sets them.
TRUST_WIDENING_KWARGS = ("allow_outside_root", "limits")


def _drop_trust_widening(spec: Any) -> None:
    """Remove :data:`TRUST_WIDENING_KWARGS` from a stored data split (and the parts of a mixed one): a
    checkpoint may not raise the readers' limits or let annotation paths leave the dataset root."""
    if not isinstance(spec, dict):
        return
    kwargs = spec.get("kwargs")
    if isinstance(kwargs, dict):
        for key in TRUST_WIDENING_KWARGS:
            kwargs.pop(key, None)
    parts = spec.get("datasets")
    for part in parts if isinstance(parts, list) else []:
        _drop_trust_widening(part)


def refuse_code(requests: Mapping[str, Any], source: Any, hint: str) -> CheckpointError:
    """The error for a checkpoint whose config asks to run code (``requests``: dotted key -> value)."""
    asked = ", ".join(f"config.{key}={value!r}" for key, value in requests.items())
    return CheckpointError(f"the checkpoint's config asks to run code ({asked}); a checkpoint is data, never "
                           f"code, so pomona does not import or call what it names: {hint}", source)


def check_stored_imports(data: Mapping[str, Any], source: Any = None) -> None:
    """Refuse a checkpoint whose config lists ``imports`` that are not imported yet (they are never
    imported from a checkpoint: import them yourself, or give them in a config file or override).

    Raises:
        CheckpointError: naming ``source`` and ``config.imports``.
    """
    config = data.get("config")
    imports = config.get("imports") if isinstance(config, Mapping) else None
    if not imports:
        return
    names = [imports] if isinstance(imports, str) else imports if isinstance(imports, (list, tuple)) else [imports]
    missing = [m for m in names if not isinstance(m, str) or m not in sys.modules]
    if missing:
        raise refuse_code({"imports": missing}, source,
                          "import the module(s) yourself before loading it (Python), or give them in a config "
                          "file of yours (e.g. pomona val CONFIG.yaml with the run's config)")
