"""Samples -> model inputs: the (tensor, target) adapter, collate, dataset building, sampling.

The engine trains on any ``Sequence[Sample]``: a dataset read by a format reader, the synthetic
generator streamed on the fly, anything a ``factory`` returns, or a weighted mixture of those
(:class:`MixedDataset`, ``source: mixed``).
"""

from __future__ import annotations

import bisect
import importlib
import inspect
import math
import operator
from typing import Any, Callable, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from pomona.data.sample import Sample
from pomona.errors import ConfigError, EmptyDatasetError, ModelError, PomonaError

__all__ = [
    "sample_to_tensors",
    "collate",
    "build_dataset",
    "AugmentedDataset",
    "MixedDataset",
    "ConcatenatedDataset",
    "format_mixture_summary",
    "ShardedBatchSampler",
    "dataset_categories",
    "take_first",
    "training_box_sizes",
    "derived_scale_ranges",
    "check_dataset_fits",
]


def sample_to_tensors(sample: Sample, min_box_size: float = 1.0) -> Tuple[torch.Tensor, Dict[str, torch.Tensor]]:
    """One sample -> (image ``float32[3, H, W]`` in 0..1, target dict of the model contract).

    Target: ``boxes float32[N, 4]``, ``labels int64[N]`` (1-based), ``masks uint8[N, H, W]`` (when the
    sample has masks), ``mask_derived bool[N]`` (the instance's mask was made from its box:
    ``attributes["mask_derived"]``), ``image_id int64[]``. Instances with a box thinner than
    ``min_box_size`` pixels are dropped (torchvision's detectors reject degenerate boxes).
    """
    image = torch.from_numpy(np.ascontiguousarray(sample.image)).permute(2, 0, 1).float().div_(255.0)
    inst = sample.instances
    boxes = np.asarray(inst.boxes, np.float32).reshape(-1, 4)
    keep = ((boxes[:, 2] - boxes[:, 0]) >= min_box_size) & ((boxes[:, 3] - boxes[:, 1]) >= min_box_size)
    target: Dict[str, torch.Tensor] = {
        "boxes": torch.from_numpy(boxes[keep].copy()),
        "labels": torch.from_numpy(np.asarray(inst.labels, np.int64)[keep] + 1),
        "image_id": torch.tensor(int(sample.image_id), dtype=torch.int64),
    }
    derived = np.array([bool(a.get("mask_derived", False)) for a in inst.attributes], bool).reshape(-1)
    target["mask_derived"] = torch.from_numpy(derived[keep].copy())
    if inst.masks is not None:
        target["masks"] = torch.from_numpy(np.ascontiguousarray(inst.masks[keep]).astype(np.uint8))
    return image, target


def collate(batch: Sequence[Tuple[torch.Tensor, Dict[str, torch.Tensor]]]):
    """``[(image, target), ...]`` -> ``(list of images, list of targets)`` (detectors take lists)."""
    images, targets = zip(*batch) if batch else ((), ())
    return list(images), list(targets)


class AugmentedDataset(Dataset):
    """A ``Sequence[Sample]`` with augmentation drawn from a generator seeded by (seed, epoch, index).

    Args:
        samples: the underlying dataset.
        augment: ``(sample, rng) -> sample`` or None.
        seed: base seed of the run.
    """

    def __init__(self, samples: Sequence[Sample], augment: Optional[Callable] = None, seed: int = 0):
        self.samples = samples
        self.augment = augment
        self.seed = int(seed)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch's augmentation streams, and the epoch of ``samples`` where it has one
        (a :class:`MixedDataset` draws a new mixture each epoch)."""
        self.epoch = int(epoch)
        samples_set_epoch = getattr(self.samples, "set_epoch", None)
        if callable(samples_set_epoch):
            samples_set_epoch(self.epoch)

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int):
        sample = self.samples[index]
        if self.augment is not None:
            rng = np.random.default_rng([self.seed, self.epoch, int(index)])
            sample = self.augment(sample, rng)
        return sample_to_tensors(sample)


class ShardedBatchSampler(Sampler[List[int]]):
    """Seeded per-epoch shuffling, split over processes, batched, resumable mid-epoch.

    Each epoch uses ``iters_per_epoch = len(dataset) // global_batch`` batches (the remainder is
    dropped); global batch ``i`` is ``perm[i*G:(i+1)*G]`` and process ``r`` of ``W`` takes every
    ``W``-th image of it from offset ``r``. So one process with batch ``G`` sees exactly the images
    that ``W`` processes with batch ``G/W`` see together, which makes DDP and single-process
    training equivalent for losses averaged over images.

    Args:
        dataset_size: number of images.
        global_batch: images per optimizer step over all processes.
        rank, world_size: this process and the number of processes.
        seed: base seed; the permutation of epoch ``e`` uses ``seed + e``.
        shuffle: shuffle (train) or keep order.
    """

    def __init__(self, dataset_size: int, global_batch: int, rank: int = 0, world_size: int = 1,
                 seed: int = 0, shuffle: bool = True):
        if global_batch % world_size:
            raise ConfigError(
                f"solver.batch_size={global_batch} is not divisible by the number of processes ({world_size})"
            )
        if dataset_size < global_batch:
            raise EmptyDatasetError(
                f"the training set has {dataset_size} images, fewer than one batch of {global_batch}"
            )
        self.dataset_size = dataset_size
        self.global_batch = global_batch
        self.local_batch = global_batch // world_size
        self.rank, self.world_size = rank, world_size
        self.seed, self.shuffle = int(seed), shuffle
        self.epoch = 0
        self.start_iter = 0

    @property
    def iters_per_epoch(self) -> int:
        return self.dataset_size // self.global_batch

    def set_epoch(self, epoch: int, start_iter: int = 0) -> None:
        """Select the epoch's permutation; skip its first ``start_iter`` batches (for resuming)."""
        self.epoch, self.start_iter = int(epoch), int(start_iter)

    def __len__(self) -> int:
        return self.iters_per_epoch - self.start_iter

    def __iter__(self) -> Iterator[List[int]]:
        if self.shuffle:
            generator = torch.Generator().manual_seed(self.seed + self.epoch)
            perm = torch.randperm(self.dataset_size, generator=generator).tolist()
        else:
            perm = list(range(self.dataset_size))
        for i in range(self.start_iter, self.iters_per_epoch):
            chunk = perm[i * self.global_batch:(i + 1) * self.global_batch]
            yield chunk[self.rank::self.world_size]


def _import_callable(spec: str, key: str) -> Callable:
    module_name, _, attr = spec.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(f"cannot import module {module_name!r} ({exc})", key) from None
    fn = getattr(module, attr, None)
    if not callable(fn):
        raise ConfigError(f"module {module_name!r} has no callable {attr!r}", key)
    return fn


def _check_kwargs(fn: Callable, kwargs: Mapping[str, Any], key: str, what: str, given: Sequence[str] = ()) -> None:
    """A ConfigError naming ``key`` where ``fn`` takes no argument of one of ``kwargs``' names (the
    arguments in ``given`` are the caller's own), instead of a TypeError from the call."""
    try:
        params = list(inspect.signature(fn).parameters.values())
    except (TypeError, ValueError):  # no signature to read: the call decides
        return
    if any(p.kind is p.VAR_KEYWORD for p in params):
        return
    accepted = [p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) and p.name not in given]
    unknown = [name for name in kwargs if name not in accepted]
    if unknown:
        raise ConfigError(f"{what} takes no argument {', '.join(map(repr, unknown))} (it takes: "
                          f"{', '.join(accepted) or 'none'})", key)


def _synthetic_dataset(kwargs: Mapping[str, Any], key: str) -> Sequence[Sample]:
    try:
        synthetic = importlib.import_module("pomona.data.synthetic")
    except ImportError as exc:
        raise ConfigError(f"the synthetic generator is not available ({exc})", key) from None
    for name in ("SyntheticDataset", "SyntheticOrchardDataset", "OnTheFlyDataset"):
        cls = getattr(synthetic, name, None)
        if cls is not None:
            try:
                return cls(**kwargs)
            except TypeError as exc:
                raise ConfigError(f"bad arguments for the synthetic generator: {exc}", f"{key}.kwargs") from None
    raise ConfigError("pomona.data.synthetic has no on-the-fly dataset class", key)


def build_dataset(spec: Optional[Mapping[str, Any]], key: str = "data.train", *, seed: int = 0,
                  concat: Optional[bool] = None) -> Optional[Sequence[Sample]]:
    """Build the dataset a ``data.train`` / ``data.val`` config section describes (None if unset).

    ``source: mixed`` builds every entry of ``datasets`` like a section of its own (key
    ``<key>.datasets[j]``) and returns their :class:`MixedDataset` (``weight`` per part,
    ``epoch_size``, drawn with ``seed``: pass the run's seed) or, with ``concat`` (default: when
    ``key`` is ``"data.val"``), their :class:`ConcatenatedDataset`: evaluation sees every part once,
    in order, and ``epoch_size`` / ``weight`` do not apply.
    """
    if spec is None or spec.get("source") is None:
        return None
    source = spec["source"]
    if source == "mixed":
        return _mixed_dataset(spec, key, seed, key == "data.val" if concat is None else concat)
    kwargs = dict(spec.get("kwargs") or {})
    if source == "folder":
        try:
            from pomona.data.formats import load_dataset
        except ImportError as exc:
            raise ConfigError(f"dataset readers are not available ({exc})", key) from None
        _check_kwargs(load_dataset, kwargs, f"{key}.kwargs", "a folder dataset (load_dataset)", given=("path",))
        dataset = load_dataset(spec["path"], **kwargs)
    elif source == "synthetic":
        dataset = _synthetic_dataset(kwargs, key)
    elif source == "factory":
        factory = _import_callable(spec["factory"], f"{key}.factory")
        _check_kwargs(factory, kwargs, f"{key}.kwargs", f"the factory {spec['factory']}")
        dataset = factory(**kwargs)
    else:  # validated earlier; kept for direct callers
        raise ConfigError(f"unknown data source {source!r}", f"{key}.source")
    return _limit(dataset, spec.get("limit"), spec.get("subset_seed"), key)


def take_first(dataset: Sequence[Sample], count: Optional[int]) -> Sequence[Sample]:
    """The first ``count`` samples (all when ``count`` is None), keeping the dataset type where possible."""
    if count is None or count >= len(dataset):
        return dataset
    if hasattr(dataset, "subset"):
        return dataset.subset(list(range(count)))
    return _Subset(dataset, range(count))


def _limit(dataset: Sequence[Sample], limit: Optional[int], subset_seed: Optional[int], key: str):
    if len(dataset) == 0:
        raise EmptyDatasetError("the dataset holds no images", key)
    if limit is None and subset_seed is None:
        return dataset
    order = np.arange(len(dataset))
    if subset_seed is not None:
        order = np.random.default_rng(subset_seed).permutation(len(dataset))
    order = order[: limit or len(dataset)].tolist()
    if hasattr(dataset, "subset"):
        return dataset.subset(order)
    return _Subset(dataset, order)


class _Subset(Sequence):
    def __init__(self, dataset: Sequence[Sample], indices: Sequence[int]):
        self.dataset, self.indices = dataset, list(indices)
        self.categories = dataset_categories(dataset)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i):
        return self.dataset[self.indices[i]]


# ----------------------------------------------------------------------------- mixtures of datasets

#: Last word of the mixture's seed, so its stream never equals an augmentation stream ``(seed, epoch, index)``.
_MIXTURE_STREAM = 0x4D495844


def _mixed_dataset(spec: Mapping[str, Any], key: str, seed: int, concat: bool) -> Sequence[Sample]:
    entries = spec.get("datasets") or []
    if not isinstance(entries, (list, tuple)) or not entries:
        raise ConfigError("source: mixed needs a non-empty list of datasets", f"{key}.datasets")
    parts, names, weights = [], [], []
    for j, entry in enumerate(entries):
        part_key = f"{key}.datasets[{j}]"
        if not isinstance(entry, Mapping) or entry.get("source") in (None, "mixed"):
            raise ConfigError("each part of a mixture must be a folder / synthetic / factory dataset spec", part_key)
        parts.append(build_dataset(entry, part_key))
        names.append(f"{part_key} ({_describe_spec(entry)})")
        weights.append(entry.get("weight", 1.0))
    if concat:
        return ConcatenatedDataset(parts, names)
    return MixedDataset(parts, weights, spec.get("epoch_size"), seed, names)


def _describe_spec(spec: Mapping[str, Any]) -> str:
    source = spec["source"]
    words = [source]
    if source == "folder":
        words.append(str(spec.get("path")))
    elif source == "factory":
        words.append(str(spec.get("factory")))
    words += [f"{k}={v}" for k, v in dict(spec.get("kwargs") or {}).items()]
    words += [f"{k}={spec[k]}" for k in ("limit", "subset_seed") if spec.get(k) is not None]
    return " ".join(words)


def _part_names(count: int, names: Optional[Sequence[str]]) -> List[str]:
    if names is None:
        return [f"part {k}" for k in range(count)]
    if len(names) != count:
        raise ConfigError(f"{len(names)} names for {count} datasets", "names")
    return [str(n) for n in names]


def _agreed_categories(parts: Sequence[Any], names: Sequence[str]) -> List[str]:
    """The category names of the parts that declare them, which must agree (labels index them)."""
    first: Optional[Tuple[str, List[str]]] = None
    for name, part in zip(names, parts):
        if not getattr(part, "categories", None):
            continue
        cats = dataset_categories(part)
        if first is None:
            first = (name, cats)
        elif cats != first[1]:
            raise ConfigError(f"the parts of a mixture must have the same category names in the same order: "
                              f"{first[0]} has {first[1]}, {name} has {cats}", "datasets")
    return [] if first is None else list(first[1])


def _combined_masks_derived(per_part: Sequence[Optional[str]]) -> Optional[str]:
    derived = [m for m in per_part if m]
    if not derived:
        return None
    methods = "+".join(sorted(set(derived)))
    return methods if len(derived) == len(per_part) else f"{methods} ({len(derived)} of {len(per_part)} parts)"


class _Parts(Sequence):
    """What a mixture and a concatenation share: parts, names, lengths, agreed categories, masks info."""

    def __init__(self, datasets: Sequence[Sequence[Sample]], names: Optional[Sequence[str]]):
        self.datasets = list(datasets)
        if not self.datasets:
            raise ConfigError("a mixture needs at least one dataset", "datasets")
        self.names = _part_names(len(self.datasets), names)
        self.lengths = [len(d) for d in self.datasets]
        for name, length in zip(self.names, self.lengths):
            if length == 0:
                raise EmptyDatasetError("the dataset holds no images", name)
        self.categories = _agreed_categories(self.datasets, self.names)
        self.part_masks_derived: List[Optional[str]] = [getattr(d, "masks_derived", None) for d in self.datasets]
        self.masks_derived = _combined_masks_derived(self.part_masks_derived)

    def locate(self, index: int) -> Tuple[int, int]:
        """``(part, item)``: item ``index`` is ``self.datasets[part][item]``."""
        raise NotImplementedError

    def __getitem__(self, index):  # type: ignore[override]
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(len(self)))]
        part, item = self.locate(operator.index(index))
        return self.datasets[part][item]


class MixedDataset(_Parts):
    """Several datasets sampled with weights: ``epoch_size`` items per epoch, drawn anew each epoch.

    :meth:`set_epoch` draws, from a generator seeded by ``(seed, epoch)``, the part of every index
    (independently: part ``k`` with probability ``weights[k] / sum(weights)``) and a permutation of
    every part; the indices that drew part ``k`` take its items in that order, so a part is drawn
    without replacement within an epoch, and cycles through the same permutation again only when
    the epoch draws it more often than it has items. Item ``i`` of epoch ``e`` is therefore a pure
    function of ``(seed, e, i)``: a resumed run, every process of a DDP run and every DataLoader
    worker (which gets a copy of the dataset made after ``set_epoch``) see the same items.

    Args:
        datasets: the parts, each a non-empty ``Sequence[Sample]``.
        weights: one per part, > 0 (default: all 1); only their ratios matter.
        epoch_size: items per epoch (default: the sum of the parts' lengths).
        seed: base seed (>= 0; the trainer passes the run's seed).
        names: a label per part for messages and :meth:`summary`.

    Attributes:
        datasets, names, lengths, weights, epoch_size, seed, epoch.
        categories: the category names every part that declares some agrees on (ConfigError otherwise).
        part_masks_derived: per part, how its masks were derived from boxes (``"ellipse"``) or None;
        masks_derived: those combined into one description, None when no part derives masks.
    """

    def __init__(self, datasets: Sequence[Sequence[Sample]], weights: Optional[Sequence[float]] = None,
                 epoch_size: Optional[int] = None, seed: int = 0, names: Optional[Sequence[str]] = None):
        super().__init__(datasets, names)
        weights = [1.0] * len(self.datasets) if weights is None else [float(w) for w in weights]
        if len(weights) != len(self.datasets):
            raise ConfigError(f"{len(weights)} weights for {len(self.datasets)} datasets", "weights")
        for name, weight in zip(self.names, weights):
            if not (math.isfinite(weight) and weight > 0):
                raise ConfigError(f"the sampling weight must be > 0, got {weight}", name)
        self.weights = weights
        self.epoch_size = sum(self.lengths) if epoch_size is None else int(epoch_size)
        if self.epoch_size < 1:
            raise ConfigError(f"epoch_size must be >= 1, got {epoch_size}", "epoch_size")
        self.seed = int(seed)
        if self.seed < 0:
            raise ConfigError(f"the mixture's seed must be >= 0, got {seed}", "seed")
        self.set_epoch(0)

    @property
    def probabilities(self) -> List[float]:
        """Per part, the probability that an index draws it (the weights normalised)."""
        total = sum(self.weights)
        return [w / total for w in self.weights]

    def epoch_mapping(self, epoch: int) -> Tuple[np.ndarray, np.ndarray]:
        """``(part int64[epoch_size], item int64[epoch_size])``: index ``i`` of ``epoch`` is item
        ``item[i]`` of part ``part[i]``."""
        rng = np.random.default_rng([self.seed, int(epoch), 0, _MIXTURE_STREAM])
        part = rng.choice(len(self.datasets), size=self.epoch_size, p=self.probabilities).astype(np.int64)
        item = np.empty(self.epoch_size, np.int64)
        for k, length in enumerate(self.lengths):
            where = np.flatnonzero(part == k)
            item[where] = rng.permutation(length)[np.arange(len(where)) % length]
        return part, item

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        self._part, self._item = self.epoch_mapping(self.epoch)

    def __len__(self) -> int:
        return self.epoch_size

    def locate(self, index: int) -> Tuple[int, int]:
        if not -self.epoch_size <= index < self.epoch_size:
            raise IndexError(f"index {index} out of range for a mixture of {self.epoch_size} items per epoch")
        return int(self._part[index]), int(self._item[index])

    def summary(self) -> Dict[str, Any]:
        """The mixture in numbers (JSON-ready, for logs and model cards): per part its name, length,
        weight, expected share of an epoch, expected draws per epoch and passes over the part."""
        parts = []
        for name, length, weight, p, derived in zip(self.names, self.lengths, self.weights, self.probabilities,
                                                    self.part_masks_derived):
            parts.append({"name": name, "length": length, "weight": weight, "share": p,
                          "expected_per_epoch": p * self.epoch_size, "expected_passes": p * self.epoch_size / length,
                          "masks_derived": derived})
        return {"kind": "mixed", "epoch_size": self.epoch_size, "seed": self.seed, "categories": self.categories,
                "parts": parts}


class ConcatenatedDataset(_Parts):
    """The parts one after another (a ``mixed`` validation split: every part evaluated once, in order)."""

    def __init__(self, datasets: Sequence[Sequence[Sample]], names: Optional[Sequence[str]] = None):
        super().__init__(datasets, names)
        self._ends = np.cumsum(self.lengths).tolist()

    def __len__(self) -> int:
        return self._ends[-1]

    def locate(self, index: int) -> Tuple[int, int]:
        total = len(self)
        if not -total <= index < total:
            raise IndexError(f"index {index} out of range for {total} images")
        index %= total
        part = bisect.bisect_right(self._ends, index)
        return part, index - (self._ends[part - 1] if part else 0)

    def summary(self) -> Dict[str, Any]:
        parts = [{"name": n, "length": length, "masks_derived": m}
                 for n, length, m in zip(self.names, self.lengths, self.part_masks_derived)]
        return {"kind": "concatenated", "length": len(self), "categories": self.categories, "parts": parts}


def format_mixture_summary(summary: Mapping[str, Any]) -> str:
    """:meth:`MixedDataset.summary` as text (one line per part), e.g. for a log or a model card."""
    lines = [f"a mixture of {len(summary['parts'])} datasets, {summary['epoch_size']} images per epoch "
             f"(seed {summary['seed']}):"]
    for part in summary["parts"]:
        derived = f", masks derived from boxes ({part['masks_derived']})" if part.get("masks_derived") else ""
        lines.append(f"  {part['name']}: {part['length']} images, weight {part['weight']:g}, "
                     f"{100 * part['share']:.1f}% of each epoch (~{part['expected_per_epoch']:.0f} images, "
                     f"{part['expected_passes']:.2f} passes){derived}")
    return "\n".join(lines)


def dataset_categories(dataset: Any, num_classes: Optional[int] = None) -> List[str]:
    """Category names of a dataset (``dataset.categories``), else ``class1..classN``."""
    cats = getattr(dataset, "categories", None)
    if cats:
        return [c if isinstance(c, str) else str(c.get("name", c)) if isinstance(c, dict) else str(c) for c in cats]
    return [f"class{i + 1}" for i in range(num_classes or 1)]


def _records_of(dataset: Any) -> Optional[List[Mapping[str, Any]]]:
    """Annotation records (boxes, width, height) without decoding images, where the dataset has them."""
    records = getattr(dataset, "records", None)
    if records is not None:
        return list(records)
    parts = getattr(dataset, "datasets", None)  # a mixture of datasets
    if parts is not None:
        out: List[Mapping[str, Any]] = []
        for part in parts:
            sub = _records_of(part)
            if sub is None:
                return None
            out.extend(sub)
        return out
    return None


def training_box_sizes(dataset: Sequence[Sample], min_size: Any, max_size: float, sample_limit: int = 64) -> np.ndarray:
    """``sqrt(w * h)`` of the training boxes after the model's resize (``min_size`` may be a tuple of
    multi-scale choices: their mean is used).

    Annotation records are read without decoding images; a dataset without them (the synthetic
    generator) is sampled: its first ``sample_limit`` items.
    """
    from pomona.ops.levels import resize_scale

    short = float(np.mean(min_size)) if isinstance(min_size, (list, tuple)) else float(min_size)
    records = _records_of(dataset)
    if records is None:
        records = []
        for i in range(min(len(dataset), sample_limit)):
            s = dataset[i]
            records.append({"boxes": s.instances.boxes, "width": s.width, "height": s.height})
    sizes = []
    for r in records:
        b = np.asarray(r["boxes"], np.float64).reshape(-1, 4)
        if len(b):
            scale = resize_scale(float(r["height"]), float(r["width"]), short, float(max_size))
            sizes.append(np.sqrt(np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)) * scale)
    return np.concatenate(sizes) if sizes else np.zeros(0)


def check_dataset_fits(dataset: Sequence[Sample], transform: Any, training: bool, key: str = "data.train") -> None:
    """Refuse, before any image is decoded, a dataset with images the model cannot take at its input
    size (:func:`pomona.engine.input_size.check_image_fits`: a side under 4 px after the resize, e.g.
    a 10000x10 image at 320), naming the first such files. Reads annotation records only; a dataset
    without them (the synthetic generator) is checked image by image where it is used.

    Raises:
        ModelError: ``key`` and the dataset's source named, with how many images fail and which.
    """
    from pomona.engine.input_size import check_image_fits

    records = _records_of(dataset)
    if records is None or transform is None or not hasattr(transform, "min_size") \
            or getattr(transform, "fixed_size", None):
        return
    choices = transform.min_size if isinstance(transform.min_size, (list, tuple)) else (transform.min_size,)
    min_size = min(choices) if training else choices[-1]
    failing: List[Tuple[str, PomonaError]] = []  # (file name, its error)
    for record in records:
        try:
            check_image_fits(int(record["height"]), int(record["width"]), min_size, transform.max_size)
        except PomonaError as exc:
            failing.append((str(record.get("file_name", "?")), exc))
    if failing:
        names = ", ".join(name for name, _ in failing[:3]) + (", ..." if len(failing) > 3 else "")
        source = getattr(dataset, "source", None)
        raise ModelError(f"{len(failing)} of {len(records)} images cannot be resized for the model ({names}); "
                         f"{failing[0][0]}: {failing[0][1].problem}", f"{key} ({source})" if source else key)


def derived_scale_ranges(model: Any, dataset: Sequence[Sample]) -> List[Tuple[float, float]]:
    """Scale ranges for a SOLOv2 from its training data (:func:`pomona.ops.levels.derive_scale_ranges`)."""
    from pomona.ops.levels import derive_scale_ranges

    transform = model.transform
    sizes = training_box_sizes(dataset, transform.min_size, transform.max_size)
    if len(sizes) == 0:
        raise EmptyDatasetError("scale_ranges: auto found no boxes in the training data", "model.kwargs.scale_ranges")
    return derive_scale_ranges(sizes, len(model.scale_ranges))
