"""Training / evaluation configuration: YAML files with ``_base_`` inheritance and dotted overrides.

A config is a plain nested ``dict``. :data:`DEFAULTS` is the schema: every key a user may set
appears there with its default, so a misspelt key is reported instead of silently ignored.
Dicts named ``kwargs`` are free-form (they are passed to a model builder or a dataset
constructor). Overrides on the command line work like detectron2's, attribute by attribute::

    pomona train configs/solov2_r50.yaml solver.base_lr=0.005 solver.milestones=[8,16] data.train.limit=100

Values of overrides are parsed as YAML (``0.01`` -> float, ``[8,16]`` -> list, ``null`` -> None).

Mixed training data: ``data.train.source: mixed`` draws each epoch's images from several datasets
with sampling weights (:class:`pomona.engine.data.MixedDataset`)::

    data:
      train:
        source: mixed
        epoch_size: 2000     # images per epoch (default: the sum of the parts' lengths)
        datasets:            # each entry: a folder / synthetic / factory spec with its own path, kwargs,
                             # limit, subset_seed, plus weight (> 0, default 1; only the ratios matter)
          - {source: folder, path: applebbch81/train.json, kwargs: {box_to_mask: ellipse}, weight: 1.0}
          - {source: synthetic, kwargs: {num: 2000, seed: 0, size: [640, 480]}, weight: 0.3}

Every index of an epoch draws a part with probability weight / (sum of the weights), and the draws
of a part take its items without replacement within the epoch; the draw depends only on the run's
``seed`` and the epoch, so resuming repeats it. The parts must share category names. A mixed
``data.val`` is its parts one after another (each image evaluated once; no ``epoch_size``, weights
ignored). A child config (``_base_``) replaces the whole ``datasets`` list; on the command line an
entry is addressed by its index, and the index one past the end appends an entry::

    pomona train mixed.yaml 'data.train.datasets[1].weight=0.5' data.train.epoch_size=3000
    pomona train mixed.yaml 'data.train.datasets[2]={source: synthetic, kwargs: {num: 500}}'

A dataset whose ``source`` changes (in a child config or an override) starts its source-specific
keys (:data:`SOURCE_SPECIFIC_KEYS`: ``path``, ``factory``, ``kwargs``, ``datasets``, ``epoch_size``)
afresh: ``pomona train configs/cpu_synthetic.yaml data.train.source=folder data.train.path=apples.json``
does not pass the synthetic generator's ``num`` / ``seed`` / ``size`` to the folder reader. Keys given
together with the new source are kept. A key the source does not read (``path`` of a synthetic dataset,
``factory`` of a folder) is a :class:`~pomona.errors.ConfigError`, never silently ignored.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import re
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import yaml

from pomona.errors import ConfigError

PathLike = Union[str, "os.PathLike[str]"]

__all__ = [
    "DEFAULTS",
    "EvalSettings",
    "DATA_SOURCES",
    "SPLIT_SOURCES",
    "DATA_PART",
    "SOURCE_SPECIFIC_KEYS",
    "AMP_MODES",
    "load_config",
    "apply_overrides",
    "merge_config",
    "validate_config",
    "dump_config",
]

DATA_SOURCES = ("folder", "synthetic", "factory")  # one dataset
SPLIT_SOURCES = (*DATA_SOURCES, "mixed")  # data.train / data.val: one dataset, or several (`datasets`)
OPTIMIZERS = ("sgd", "adamw")  # pomona.engine.solver
SCHEDULES = ("step", "cosine")
AMP_MODES = ("none", "bf16", "fp16")

_DATASET = {
    # folder: pomona.data.formats.load_dataset(path, **kwargs); synthetic: the on-the-fly generator
    # (kwargs go to its constructor); factory: a "module:function" returning a Sequence[Sample].
    "source": None,
    "path": None,
    "factory": None,
    "limit": None,  # keep only the first `limit` images (after an optional seeded shuffle)
    "subset_seed": None,  # shuffle with this seed before `limit` (learning-curve repeats)
    "kwargs": {},
}
_DATA_SPLIT = {
    **copy.deepcopy(_DATASET),
    "datasets": [],  # source: mixed: the parts, each a DATA_PART
    "epoch_size": None,  # source: mixed: images drawn per epoch (default: the sum of the parts' lengths)
}
#: The schema of one entry of ``data.<split>.datasets`` (``source: mixed``).
DATA_PART: Dict[str, Any] = {
    **copy.deepcopy(_DATASET),
    "weight": 1.0,  # sampling weight (> 0): a part's expected share of an epoch is weight / sum of weights
}

#: Keys of a dataset spec that belong to its source: a spec whose ``source`` changes does not inherit
#: them (``limit`` and ``subset_seed`` apply to every source and are kept).
SOURCE_SPECIFIC_KEYS = ("path", "factory", "kwargs", "datasets", "epoch_size")

@dataclasses.dataclass(frozen=True)
class EvalSettings:
    """The ``eval`` section, typed: what ``pomona val``, a training run's final evaluation and the
    experiments hand to :func:`pomona.engine.evaluate.evaluate`. The defaults here are the
    section's defaults in :data:`DEFAULTS`.

    Read it with :meth:`from_config`, which reports an unknown key or a wrong type by name.
    """

    checkpoint: Optional[str] = None  # pomona val CONFIG.yaml: the checkpoint (default: the run's last one)
    iou_threshold: float = 0.5  # the IoU at which the paper's P/R/F1 count a match
    score_threshold: Optional[float] = None  # None: the threshold maximising F1 on this data
    mask_threshold: float = 0.5
    batch_size: int = 1
    max_overlays: int = 4  # overlay images written beside metrics.json
    flops: bool = True  # count the FLOPs of one forward (pomona.engine.flops)
    fps_warmup: int = 1  # images run before timing starts
    limit: Optional[int] = None  # evaluate only the first `limit` images

    @classmethod
    def from_config(cls, config: Mapping[str, Any], source: Any = None) -> "EvalSettings":
        """The ``eval`` section of ``config`` (a whole config; a missing section or key takes its default).

        Raises:
            ConfigError: an unknown key, a wrong type or a value out of range, named as ``eval.<key>``.
        """
        section = config.get("eval") if isinstance(config, Mapping) else None
        if section is None:
            section = {}
        if not isinstance(section, Mapping):
            raise ConfigError(f"eval must be a section (mapping), got {section!r}", source)
        defaults = {f.name: f.default for f in dataclasses.fields(cls)}
        for key, value in section.items():
            if key not in defaults:
                raise ConfigError(f"unknown key 'eval.{key}'{_suggest(defaults, key)}", source)
            _check_type(f"eval.{key}", value, defaults[key], source)
        settings = cls(**{**defaults, **section})
        settings._check_values(source)
        return settings

    def _check_values(self, source: Any) -> None:
        checks = (
            (0 < self.iou_threshold < 1, "iou_threshold", "must be in (0, 1)"),
            (self.score_threshold is None or 0 <= self.score_threshold <= 1, "score_threshold",
             "must be in [0, 1] or null"),
            (0 < self.mask_threshold < 1, "mask_threshold", "must be in (0, 1)"),
            (self.batch_size >= 1, "batch_size", "must be >= 1"),
            (self.max_overlays >= 0, "max_overlays", "must be >= 0"),
            (self.fps_warmup >= 0, "fps_warmup", "must be >= 0"),
            (self.limit is None or self.limit >= 1, "limit", "must be >= 1 or null"),
        )
        for ok, key, what in checks:
            if not ok:
                raise ConfigError(f"eval.{key} {what}, got {getattr(self, key)!r}", source)

    def evaluate_kwargs(self) -> Dict[str, Any]:
        """The keyword arguments of :func:`~pomona.engine.evaluate.evaluate` these settings set."""
        return {"iou_threshold": self.iou_threshold, "score_threshold": self.score_threshold,
                "mask_threshold": self.mask_threshold, "batch_size": self.batch_size,
                "max_overlays": self.max_overlays, "flops": self.flops, "fps_warmup": self.fps_warmup}


DEFAULTS: Dict[str, Any] = {
    # modules imported before anything is built (register custom models / datasets); like a factory's
    # module:function, honoured from a config file or override, never from a checkpoint's stored config
    "imports": [],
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
    # pomona.data.transforms.TrainAugmentation (per image) and MosaicCopyPaste (across images).
    # Everything but the flip is off by default; [low, high] ranges are sampled uniformly.
    "augment": {
        "hflip_prob": 0.5,
        "scale_range": [1.0, 1.0],  # uniform image scale factor range
        "brightness": 0.0,  # colour jitter: factors in [1 - x, 1 + x]
        "contrast": 0.0,
        "saturation": 0.0,
        "hue": 0.0,  # a hue shift in [-hue, hue] turns over the whole image
        # -- robustness to other orchards and cameras
        "fruit_hue_prob": 0.0,  # rotate the hue inside the instance masks only (other fruit varieties)
        "fruit_hue_range": [0.08, 0.33],  # its range in turns: red -> orange (0.08) .. green (0.33)
        "gamma": [1.0, 1.0],  # gamma exponent range (255 (x/255)^g): < 1 brightens (overcast), > 1 darkens (flash)
        "grayscale_prob": 0.0,
        "blur_prob": 0.0,  # Gaussian blur (other optics, motion, focus)
        "blur_sigma": [0.5, 1.5],  # its sigma range in pixels
        "noise_std": 0.0,  # Gaussian sensor noise, 0..255 units; each image's std is drawn in [0, noise_std]
        "jpeg_prob": 0.0,  # JPEG compression artefacts
        "jpeg_quality": [40, 95],  # its quality range (1..100)
        # -- geometry
        "crop_prob": 0.0,  # random crop, same aspect ratio; cut instances keep their clipped masks
        "crop_scale": [0.6, 1.0],  # its side as a fraction of the image's sides
        "mosaic_prob": 0.0,  # YOLO-style 2x2 mosaic with 3 other training images (decodes 4 images)
        "mosaic_min_visible": 0.25,  # drop mosaic instances with less of their area visible
        "mosaic_size": None,  # [width, height] of the mosaic; null = the first image's size
        "copy_paste_prob": 0.0,  # paste a random half of another image's instances (masks needed)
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
    "eval": {},  # the fields of EvalSettings with their defaults (filled in below)
}

DEFAULTS["eval"] = dataclasses.asdict(EvalSettings())

# Keys whose value may be any mapping (free-form keyword arguments).
_FREE_FORM = {"kwargs"}
# Lists whose entries follow DATA_PART (addressed as ``data.train.datasets[1].weight``).
_PART_LISTS = {"data.train.datasets", "data.val.datasets"}
_INDEXED = re.compile(r"^([A-Za-z_]\w*)\[(\d+)\]$")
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
        f"data.{_split}.epoch_size": (int,),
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
    """Deep-merge ``update`` into a copy of ``base`` (mappings merge key by key, the rest replaces).

    A data split whose ``source`` the update changes keeps none of the base's
    :data:`SOURCE_SPECIFIC_KEYS` (the update's own are used).
    """
    return _deep_merge(_without_other_source_keys(dict(base), update), update)


def _without_other_source_keys(base: Dict[str, Any], update: Mapping[str, Any]) -> Dict[str, Any]:
    """``base`` without the source-specific keys of each ``data.<split>`` whose source ``update`` changes."""
    new_data = update.get("data") if isinstance(update, Mapping) else None
    old_data = base.get("data")
    if not isinstance(new_data, Mapping) or not isinstance(old_data, Mapping):
        return base
    base = dict(base)
    base["data"] = dict(old_data)
    for split in ("train", "val"):
        new_spec, old_spec = new_data.get(split), old_data.get(split)
        if (isinstance(new_spec, Mapping) and isinstance(old_spec, Mapping) and "source" in new_spec
                and new_spec["source"] != old_spec.get("source")):
            base["data"][split] = {k: v for k, v in old_spec.items() if k not in SOURCE_SPECIFIC_KEYS}
    return base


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
        merged = merge_config(merged, _read_yaml((path.parent / base).resolve(), [*chain, path]))
    return merge_config(merged, data)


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
    """Apply ``key.sub=value`` overrides; unknown keys raise :class:`ConfigError` naming them.

    A dataset whose ``source`` the overrides change keeps none of its :data:`SOURCE_SPECIFIC_KEYS`
    but those the overrides set.
    """
    out = copy.deepcopy(dict(config))
    sources_before = _dataset_sources(out)
    touched: List[_Location] = []
    for item in overrides:
        parts, value = _parse_override(item)
        target = _override_target(parts)
        if target is not None:
            touched.append(target)
        node: Any = out
        schema: Any = DEFAULTS
        path = ""  # the schema's dotted path of `node`
        free = False  # inside a free-form ``kwargs`` mapping: any key goes
        for i, part in enumerate(parts):
            dotted = ".".join(parts[: i + 1])
            last = i == len(parts) - 1
            indexed = None if free else _INDEXED.match(part)
            name, index = (indexed.group(1), int(indexed.group(2))) if indexed else (part, None)
            if not free and (not isinstance(schema, dict) or name not in schema):
                raise ConfigError(f"unknown key {dotted!r}{_suggest(schema, name)}", "command line")
            if index is not None:
                node, schema, path = _enter_entry(node, name, index, path, dotted, value if last else None), \
                    DATA_PART, f"{path}{name}[]."
                if last:
                    break
                continue
            if last:
                node[name] = value
                break
            if not isinstance(node.get(name), dict):
                if node.get(name) is not None:
                    raise ConfigError(f"{dotted!r} is not a section", "command line")
                node[name] = {}
            node = node[name]
            if not free:
                free = name in _FREE_FORM
                schema = None if free else schema[name]
                path = f"{path}{name}."
    _forget_other_source_keys(out, sources_before, touched)
    return out


# Where a dataset spec lies under ``data``: ("train",) is data.train, ("train", "datasets", 1) is
# data.train.datasets[1]; an override's target is written the same way, ("train", "kwargs", "num").
_Location = Tuple[Any, ...]


def _dataset_specs(config: Mapping[str, Any]) -> Dict[_Location, Dict[str, Any]]:
    """Every dataset spec of ``config`` (the splits and the parts of mixed splits) by location."""
    found: Dict[_Location, Dict[str, Any]] = {}
    data = config.get("data")
    if not isinstance(data, Mapping):
        return found
    for split in ("train", "val"):
        spec = data.get(split)
        if not isinstance(spec, dict):
            continue
        found[(split,)] = spec
        parts = spec.get("datasets")
        for j, part in enumerate(parts if isinstance(parts, list) else []):
            if isinstance(part, dict):
                found[(split, "datasets", j)] = part
    return found


def _dataset_sources(config: Mapping[str, Any]) -> Dict[_Location, Any]:
    return {location: spec.get("source") for location, spec in _dataset_specs(config).items()}


def _override_target(parts: Sequence[str]) -> Optional[_Location]:
    """The location under ``data`` an override sets (None: not under ``data``)."""
    if parts[0] != "data":
        return None
    target: List[Any] = []
    for part in parts[1:]:
        indexed = _INDEXED.match(part)
        target += [indexed.group(1), int(indexed.group(2))] if indexed else [part]
    return tuple(target)


def _forget_other_source_keys(config: Dict[str, Any], sources_before: Mapping[_Location, Any],
                              touched: Sequence[_Location]) -> None:
    """Drop the source-specific keys of every spec whose source changed, but what the overrides set."""
    for location, spec in _dataset_specs(config).items():
        if location not in sources_before or spec.get("source") == sources_before[location]:
            continue
        for key in SOURCE_SPECIFIC_KEYS:
            if key not in spec:
                continue
            full = (*location, key)
            if any(full[: len(t)] == t for t in touched):
                continue  # the key itself, or the spec / a section above it, was given
            below = [t[len(full)] for t in touched if len(t) > len(full) and t[: len(full)] == full]
            if below and isinstance(spec[key], dict):
                spec[key] = {k: v for k, v in spec[key].items() if k in below}  # kwargs.x=...: only x
            elif not below:
                del spec[key]


def _enter_entry(node: Dict[str, Any], name: str, index: int, path: str, dotted: str, value: Any) -> Any:
    """Entry ``index`` of the list ``node[name]`` (one past the end appends); a non-None ``value``
    replaces it."""
    if f"{path}{name}" not in _PART_LISTS:
        raise ConfigError(f"{dotted!r}: only {' and '.join(sorted(_PART_LISTS))} have entries to index",
                          "command line")
    entries = node.get(name)
    if entries is None:
        entries = node[name] = []
    if not isinstance(entries, list):
        raise ConfigError(f"{path}{name} is not a list", "command line")
    if index > len(entries):
        raise ConfigError(f"{dotted!r} does not exist: {path}{name} has {len(entries)} entries (index "
                          f"{len(entries)} appends one)", "command line")
    if index == len(entries):
        entries.append({})
    if value is not None:
        entries[index] = value
    elif not isinstance(entries[index], dict):
        raise ConfigError(f"{dotted.rsplit('.', 1)[0]!r} is not a section", "command line")
    return entries[index]


def _suggest(schema: Any, part: str) -> str:
    if not isinstance(schema, dict):
        return ""
    import difflib

    close = difflib.get_close_matches(part, list(schema), n=1)
    return f" (did you mean {close[0]!r}?)" if close else f"; known keys here: {', '.join(schema)}"


def _check_type(dotted: str, value: Any, default: Any, source: Any, schema_key: Optional[str] = None) -> None:
    if value is None:
        return  # None always means "not set"
    schema_key = dotted if schema_key is None else schema_key
    if schema_key in _TYPED_NONE:
        allowed = _TYPED_NONE[schema_key]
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


def _validate_tree(config: Mapping[str, Any], schema: Mapping[str, Any], prefix: str, source: Any,
                   schema_prefix: Optional[str] = None) -> None:
    """Unknown keys and wrong types; ``schema_prefix`` is ``prefix`` without list indices (the
    entries of ``data.train.datasets[j]`` share the types of ``data.train``'s keys)."""
    schema_prefix = prefix if schema_prefix is None else schema_prefix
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
            _validate_tree(value, default, dotted + ".", source, f"{schema_prefix}{key}.")
        else:
            _check_type(dotted, value, default, source, f"{schema_prefix}{key}")
            if f"{schema_prefix}{key}" in _PART_LISTS and value is not None:
                for j, entry in enumerate(value):
                    if not isinstance(entry, Mapping):
                        raise ConfigError(f"{dotted}[{j}] must be a dataset spec (a mapping with source, path, "
                                          f"kwargs, weight, ...), got {entry!r}", source)
                    _validate_tree(entry, DATA_PART, f"{dotted}[{j}].", source, schema_prefix)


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
    for key in ("fruit_hue_prob", "grayscale_prob", "blur_prob", "jpeg_prob", "crop_prob", "mosaic_prob",
                "copy_paste_prob"):
        need(0.0 <= aug[key] <= 1.0, f"augment.{key}", "must be in [0, 1]")

    def span(key: str, lo: float, hi: float, what: str, integers: bool = False) -> None:
        value = aug[key]
        kinds = (int,) if integers else (int, float)
        ok = (isinstance(value, list) and len(value) == 2
              and all(isinstance(v, kinds) and not isinstance(v, bool) for v in value)
              and lo <= value[0] <= value[1] <= hi)
        need(ok, f"augment.{key}", f"must be [low, high] with {what}")

    span("fruit_hue_range", 0.0, 1.0, "0 <= low <= high <= 1 (turns)")
    span("gamma", 1e-3, 10.0, "0 < low <= high <= 10")
    span("blur_sigma", 0.0, 50.0, "0 <= low <= high <= 50 (pixels)")
    span("jpeg_quality", 1, 100, "integers 1 <= low <= high <= 100", integers=True)
    span("crop_scale", 1e-3, 1.0, "0 < low <= high <= 1")
    need(0.0 <= aug["noise_std"] <= 255.0, "augment.noise_std", "must be in [0, 255]")
    need(0.0 <= aug["mosaic_min_visible"] <= 1.0, "augment.mosaic_min_visible", "must be in [0, 1]")
    size = aug["mosaic_size"]
    need(size is None or (isinstance(size, list) and len(size) == 2
                          and all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in size)),
         "augment.mosaic_size", "must be null or [width, height] in pixels")
    need(cfg["model"]["num_classes"] >= 1, "model.num_classes", "must be >= 1")
    EvalSettings.from_config(cfg, source)
    need(cfg["train"]["log_every"] >= 1, "train.log_every", "must be >= 1")
    need(cfg["data"]["num_workers"] >= 0, "data.num_workers", "must be >= 0")
    for split in ("train", "val"):
        spec, key = cfg["data"][split], f"data.{split}"
        if spec is None or spec.get("source") is None:
            continue
        need(spec["source"] in SPLIT_SOURCES, f"{key}.source", f"must be one of {', '.join(SPLIT_SOURCES)}")
        if spec["source"] == "mixed":
            _validate_mixed(spec, key, split == "val", need)
        else:
            _validate_dataset(spec, key, need)
            need(not spec.get("datasets"), f"{key}.datasets", "is read only when the source is 'mixed'")
            need(spec.get("epoch_size") is None, f"{key}.epoch_size", "applies only when the source is 'mixed'")


def _validate_dataset(spec: Mapping[str, Any], key: str, need: Any) -> None:
    need(spec.get("path") is None or spec["source"] == "folder", f"{key}.path",
         f"is read only when the source is 'folder' (the source is {spec['source']!r}: set {key}.source=folder "
         f"to read a dataset from files, or drop the path)")
    need(spec.get("factory") is None or spec["source"] == "factory", f"{key}.factory",
         f"is read only when the source is 'factory' (the source is {spec['source']!r})")
    if spec["source"] == "folder":
        need(spec.get("path") is not None, f"{key}.path", "is required when the source is 'folder'")
    if spec["source"] == "factory":
        need(isinstance(spec.get("factory"), str) and ":" in spec["factory"], f"{key}.factory",
             "must be 'module:function' when the source is 'factory'")
    need(spec.get("limit") is None or spec["limit"] >= 1, f"{key}.limit", "must be >= 1")


def _validate_mixed(spec: Mapping[str, Any], key: str, is_val: bool, need: Any) -> None:
    for name in ("path", "factory", "limit", "subset_seed", "kwargs"):
        need(spec.get(name) is None or (name == "kwargs" and not spec[name]), f"{key}.{name}",
             f"is not read when the source is 'mixed': set it per part under {key}.datasets "
             f"(null clears an inherited value)")
    need(bool(spec.get("datasets")), f"{key}.datasets", "must list at least one dataset when the source is 'mixed'")
    for j, part in enumerate(spec["datasets"]):
        part_key = f"{key}.datasets[{j}]"
        need(part.get("source") is not None, f"{part_key}.source", "is required")
        need(part["source"] in DATA_SOURCES, f"{part_key}.source",
             f"must be one of {', '.join(DATA_SOURCES)} (a part is one dataset, not a mixture)")
        _validate_dataset(part, part_key, need)
        need(part["weight"] > 0 and math.isfinite(part["weight"]), f"{part_key}.weight", "must be a number > 0")
    if is_val:
        need(spec.get("epoch_size") is None, f"{key}.epoch_size",
             "does not apply to evaluation (a mixed validation split is its parts one after another)")
    else:
        need(spec.get("epoch_size") is None or spec["epoch_size"] >= 1, f"{key}.epoch_size", "must be >= 1")


def validate_config(config: Mapping[str, Any], source: Any = None) -> Dict[str, Any]:
    """Check keys and types against :data:`DEFAULTS`; return the config merged over the defaults.

    Raises:
        ConfigError: naming the first offending key (``source`` is the file it came from).
    """
    if not isinstance(config, Mapping):
        raise ConfigError("a config must be a mapping", source)
    _validate_tree(config, DEFAULTS, "", source)
    full = _deep_merge(DEFAULTS, config)
    for split in ("train", "val"):  # the entries of a mixture, completed like the sections
        spec = full["data"][split]
        if isinstance(spec, dict) and spec.get("datasets"):
            spec["datasets"] = [_deep_merge(DATA_PART, part) for part in spec["datasets"]]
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
