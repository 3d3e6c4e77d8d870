"""Training / evaluation configuration: YAML files with ``_base_`` inheritance and dotted overrides.

A config is a plain nested ``dict``. :data:`DEFAULTS` is the schema: every key a user may set
appears there with its default, so a misspelt key is reported instead of silently ignored.
Dicts named ``kwargs`` are free-form (they are passed to a model builder or a dataset
constructor). Overrides on the command line work like detectron2's, attribute by attribute::

    pomona train configs/solov2_r50.yaml solver.base_lr=0.005 solver.milestones=[8,16] data.train.limit=100

Values of overrides are parsed as YAML (``0.01`` -> float, ``[8,16]`` -> list, ``null`` -> None).
"""

from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Union

import yaml

from pomona.errors import ConfigError

PathLike = Union[str, "os.PathLike[str]"]

__all__ = [
    "DEFAULTS",
    "DATA_SOURCES",
    "AMP_MODES",
    "load_config",
    "apply_overrides",
    "merge_config",
    "validate_config",
    "dump_config",
]

DATA_SOURCES = ("folder", "synthetic", "factory")
OPTIMIZERS = ("sgd", "adamw")  # pomona.engine.solver
SCHEDULES = ("step", "cosine")
AMP_MODES = ("none", "bf16", "fp16")

_DATA_SPLIT = {
    # folder: pomona.data.formats.load_dataset(path, **kwargs); synthetic: the on-the-fly generator
    # (kwargs go to its constructor); factory: a "module:function" returning a Sequence[Sample].
    "source": None,
    "path": None,
    "factory": None,
    "limit": None,  # keep only the first `limit` images (after an optional seeded shuffle)
    "subset_seed": None,  # shuffle with this seed before `limit` (learning-curve repeats)
    "kwargs": {},
}

DEFAULTS: Dict[str, Any] = {
    "imports": [],  # modules imported before anything is built (register custom models / datasets)
    "seed": 0,
    "output_dir": "runs/default",
    "model": {
        "name": None,
        "num_classes": 1,
        "kwargs": {},
        "weights": None,  # a pomona checkpoint whose model weights initialise training (fine-tuning)
    },
    "data": {
        "train": copy.deepcopy(_DATA_SPLIT),
        "val": copy.deepcopy(_DATA_SPLIT),
        "num_workers": 0,
    },
    "augment": {
        "hflip_prob": 0.5,
        "scale_range": [1.0, 1.0],  # uniform image scale factor range
        "brightness": 0.0,
        "contrast": 0.0,
        "saturation": 0.0,
        "hue": 0.0,
    },
    # The segmentation paper's Table 1 schedule.
    "solver": {
        "epochs": 40,
        "batch_size": 4,  # global: summed over all processes
        "base_lr": 0.01,
        "momentum": 0.9,
        "weight_decay": 1.0e-4,
        "milestones": [16, 32],  # epochs at which lr is multiplied by gamma
        "gamma": 0.1,
        "warmup_iters": 500,
        "warmup_factor": 0.001,
        "clip_grad_norm": None,
        "amp": "none",
        "optimizer": "sgd",  # sgd | adamw (momentum is AdamW's beta1)
        "schedule": "step",  # step (milestones x gamma) | cosine (to min_lr_factor at the end)
        "min_lr_factor": 0.01,
        "backbone_lr_factor": 1.0,  # lr of the backbone's parameters = base_lr x this
        "ema_decay": 0.0,  # > 0: keep an EMA of the weights (evaluation and export use it)
        "ema_tau": 2000.0,  # EMA warm-up in updates: decay x (1 - exp(-updates / tau))
    },
    "train": {
        "log_every": 20,
        "checkpoint_every_iters": 0,  # 0: only at the end of each epoch
        "keep_epoch_checkpoints": False,  # also keep checkpoint_epochNNN.pt, not only checkpoint_last.pt
        "stop_after_iters": None,  # stop (as if interrupted) after this many iterations in total
        "progress": True,
        "tensorboard": False,
        "evaluate": True,  # evaluate on data.val after training
        "device": "auto",
        "find_unused_parameters": True,  # DDP: images without objects leave some heads unused
    },
    "eval": {
        "checkpoint": None,
        "iou_threshold": 0.5,
        "score_threshold": None,  # None: the threshold maximising F1 on this data
        "mask_threshold": 0.5,
        "batch_size": 1,
        "max_overlays": 4,
        "flops": True,
        "fps_warmup": 1,
        "limit": None,
    },
}

# Keys whose value may be any mapping (free-form keyword arguments).
_FREE_FORM = {"kwargs"}
# Keys whose default is None but which accept only certain types.
_TYPED_NONE = {
    "model.name": (str,),
    "model.weights": (str,),
    "eval.checkpoint": (str,),
    "solver.clip_grad_norm": (int, float),
    "train.stop_after_iters": (int,),
    "eval.score_threshold": (int, float),
    "eval.limit": (int,),
}
for _split in ("train", "val"):
    _TYPED_NONE.update({
        f"data.{_split}.source": (str,),
        f"data.{_split}.path": (str,),
        f"data.{_split}.factory": (str,),
        f"data.{_split}.limit": (int,),
        f"data.{_split}.subset_seed": (int,),
    })


def _deep_merge(base: Dict[str, Any], update: Mapping[str, Any]) -> Dict[str, Any]:
    out = copy.deepcopy(base)
    for key, value in update.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def merge_config(base: Mapping[str, Any], update: Mapping[str, Any]) -> Dict[str, Any]:
    """Deep-merge ``update`` into a copy of ``base`` (mappings merge key by key, the rest replaces)."""
    return _deep_merge(dict(base), update)


def _read_yaml(path: Path, chain: Sequence[Path]) -> Dict[str, Any]:
    if path in chain:
        raise ConfigError("_base_ inheritance forms a cycle: " + " -> ".join(map(str, [*chain, path])), path)
    if not path.is_file():
        raise ConfigError("config file not found", path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise ConfigError(f"not valid YAML ({str(exc).splitlines()[0]})", path) from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"a config must be a mapping of keys, got {type(data).__name__}", path)
    bases = data.pop("_base_", [])
    bases = [bases] if isinstance(bases, str) else bases
    if not isinstance(bases, list):
        raise ConfigError("_base_ must be a file name or a list of file names", path)
    merged: Dict[str, Any] = {}
    for base in bases:
        merged = _deep_merge(merged, _read_yaml((path.parent / base).resolve(), [*chain, path]))
    return _deep_merge(merged, data)


def _parse_override(item: str) -> tuple[List[str], Any]:
    if "=" not in item:
        raise ConfigError(f"override {item!r} is not of the form key=value", "command line")
    key, _, text = item.partition("=")
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"override {item!r} has an empty key", "command line")
    try:
        value = yaml.safe_load(text) if text.strip() else None
    except yaml.YAMLError:
        value = text  # an unparsable value is taken literally (e.g. a path with odd characters)
    return key.split("."), value


def apply_overrides(config: Mapping[str, Any], overrides: Sequence[str]) -> Dict[str, Any]:
    """Apply ``key.sub=value`` overrides; unknown keys raise :class:`ConfigError` naming them."""
    out = copy.deepcopy(dict(config))
    for item in overrides:
        parts, value = _parse_override(item)
        node: Any = out
        schema: Any = DEFAULTS
        free = False  # inside a free-form ``kwargs`` mapping: any key goes
        for i, part in enumerate(parts):
            dotted = ".".join(parts[: i + 1])
            if not free and (not isinstance(schema, dict) or part not in schema):
                raise ConfigError(f"unknown key {dotted!r}{_suggest(schema, part)}", "command line")
            if i == len(parts) - 1:
                node[part] = value
                break
            if not isinstance(node.get(part), dict):
                if node.get(part) is not None:
                    raise ConfigError(f"{dotted!r} is not a section", "command line")
                node[part] = {}
            node = node[part]
            if not free:
                free = part in _FREE_FORM
                schema = None if free else schema[part]
    return out


def _suggest(schema: Any, part: str) -> str:
    if not isinstance(schema, dict):
        return ""
    import difflib

    close = difflib.get_close_matches(part, list(schema), n=1)
    return f" (did you mean {close[0]!r}?)" if close else f"; known keys here: {', '.join(schema)}"


def _check_type(dotted: str, value: Any, default: Any, source: Any) -> None:
    if value is None:
        return  # None always means "not set"
    if dotted in _TYPED_NONE:
        allowed = _TYPED_NONE[dotted]
    elif isinstance(default, bool):
        allowed = (bool,)
    elif isinstance(default, float):
        allowed = (int, float)
    elif isinstance(default, int):
        allowed = (int,)
    elif isinstance(default, str):
        allowed = (str,)
    elif isinstance(default, list):
        allowed = (list,)
    else:
        return
    if isinstance(value, bool) and bool not in allowed:
        ok = False
    else:
        ok = isinstance(value, allowed)
    if not ok:
        names = " or ".join(t.__name__ for t in allowed)
        raise ConfigError(f"{dotted} must be {names}, got {value!r}", source)


def _validate_tree(config: Mapping[str, Any], schema: Mapping[str, Any], prefix: str, source: Any) -> None:
    for key, value in config.items():
        dotted = f"{prefix}{key}"
        if key not in schema:
            raise ConfigError(f"unknown key {dotted!r}{_suggest(dict(schema), key)}", source)
        default = schema[key]
        if key in _FREE_FORM:
            if value is not None and not isinstance(value, Mapping):
                raise ConfigError(f"{dotted} must be a mapping of keyword arguments", source)
            continue
        if isinstance(default, dict):
            if value is None and key == "val":
                continue
            if not isinstance(value, Mapping):
                raise ConfigError(f"{dotted} must be a section (mapping), got {value!r}", source)
            _validate_tree(value, default, dotted + ".", source)
        else:
            _check_type(dotted, value, default, source)


def _validate_values(cfg: Mapping[str, Any], source: Any) -> None:
    solver, aug = cfg["solver"], cfg["augment"]

    def need(cond: bool, key: str, what: str) -> None:
        if not cond:
            raise ConfigError(f"{key} {what}", source)

    need(solver["epochs"] >= 1, "solver.epochs", "must be >= 1")
    need(solver["batch_size"] >= 1, "solver.batch_size", "must be >= 1")
    need(solver["base_lr"] > 0, "solver.base_lr", "must be > 0")
    need(solver["warmup_iters"] >= 0, "solver.warmup_iters", "must be >= 0")
    need(0 < solver["warmup_factor"] <= 1, "solver.warmup_factor", "must be in (0, 1]")
    need(solver["amp"] in AMP_MODES, "solver.amp", f"must be one of {', '.join(AMP_MODES)}")
    need(all(isinstance(m, int) and m >= 0 for m in solver["milestones"]), "solver.milestones",
         "must be a list of epoch numbers")
    need(list(solver["milestones"]) == sorted(solver["milestones"]), "solver.milestones", "must be increasing")
    need(solver["clip_grad_norm"] is None or solver["clip_grad_norm"] > 0, "solver.clip_grad_norm", "must be > 0")
    need(solver["optimizer"] in OPTIMIZERS, "solver.optimizer", f"must be one of {', '.join(OPTIMIZERS)}")
    need(solver["schedule"] in SCHEDULES, "solver.schedule", f"must be one of {', '.join(SCHEDULES)}")
    need(0.0 <= solver["min_lr_factor"] <= 1.0, "solver.min_lr_factor", "must be in [0, 1]")
    need(solver["backbone_lr_factor"] >= 0.0, "solver.backbone_lr_factor", "must be >= 0")
    need(0.0 <= solver["ema_decay"] < 1.0, "solver.ema_decay", "must be in [0, 1) (0 = no EMA)")
    need(solver["ema_tau"] >= 0.0, "solver.ema_tau", "must be >= 0")
    need(0.0 <= aug["hflip_prob"] <= 1.0, "augment.hflip_prob", "must be in [0, 1]")
    rng = aug["scale_range"]
    need(len(rng) == 2 and all(isinstance(v, (int, float)) and v > 0 for v in rng) and rng[0] <= rng[1],
         "augment.scale_range", "must be [low, high] with 0 < low <= high")
    for key in ("brightness", "contrast", "saturation"):
        need(0.0 <= aug[key] < 1.0, f"augment.{key}", "must be in [0, 1)")
    need(0.0 <= aug["hue"] <= 0.5, "augment.hue", "must be in [0, 0.5]")
    need(cfg["model"]["num_classes"] >= 1, "model.num_classes", "must be >= 1")
    need(0 < cfg["eval"]["iou_threshold"] < 1, "eval.iou_threshold", "must be in (0, 1)")
    need(0 < cfg["eval"]["mask_threshold"] < 1, "eval.mask_threshold", "must be in (0, 1)")
    need(cfg["eval"]["batch_size"] >= 1, "eval.batch_size", "must be >= 1")
    need(cfg["train"]["log_every"] >= 1, "train.log_every", "must be >= 1")
    need(cfg["data"]["num_workers"] >= 0, "data.num_workers", "must be >= 0")
    for split in ("train", "val"):
        spec = cfg["data"][split]
        if spec is None or spec.get("source") is None:
            continue
        need(spec["source"] in DATA_SOURCES, f"data.{split}.source", f"must be one of {', '.join(DATA_SOURCES)}")
        if spec["source"] == "folder":
            need(spec.get("path") is not None, f"data.{split}.path", "is required when the source is 'folder'")
        if spec["source"] == "factory":
            need(isinstance(spec.get("factory"), str) and ":" in spec["factory"], f"data.{split}.factory",
                 "must be 'module:function' when the source is 'factory'")
        need(spec.get("limit") is None or spec["limit"] >= 1, f"data.{split}.limit", "must be >= 1")


def validate_config(config: Mapping[str, Any], source: Any = None) -> Dict[str, Any]:
    """Check keys and types against :data:`DEFAULTS`; return the config merged over the defaults.

    Raises:
        ConfigError: naming the first offending key (``source`` is the file it came from).
    """
    if not isinstance(config, Mapping):
        raise ConfigError("a config must be a mapping", source)
    _validate_tree(config, DEFAULTS, "", source)
    full = _deep_merge(DEFAULTS, config)
    if not isinstance(full["imports"], list) or not all(isinstance(m, str) for m in full["imports"]):
        raise ConfigError("imports must be a list of module names", source)
    _validate_values(full, source)
    return full


def load_config(
    path: Optional[PathLike] = None, overrides: Sequence[str] = (), base: Optional[Mapping[str, Any]] = None
) -> Dict[str, Any]:
    """Read a YAML config (following ``_base_``), apply overrides, validate, fill in defaults.

    Args:
        path: the YAML file, or None to start from ``base`` (or the defaults).
        overrides: ``"key.sub=value"`` strings.
        base: a config dict to start from instead of a file (e.g. one stored in a checkpoint).

    Returns:
        the complete config (every key of :data:`DEFAULTS` present).
    """
    source: Any = path if path is not None else "config"
    if path is not None:
        raw = _read_yaml(Path(path).resolve(), [])
    else:
        raw = copy.deepcopy(dict(base or {}))
    _validate_tree(raw, DEFAULTS, "", source)  # report bad file keys against the file, not the command line
    raw = apply_overrides(raw, overrides)
    return validate_config(raw, source)


def dump_config(config: Mapping[str, Any]) -> str:
    """The config as YAML text (round-trips through :func:`load_config`)."""
    return yaml.safe_dump(dict(config), sort_keys=False)
