"""Samples -> model inputs: the (tensor, target) adapter, collate, dataset building, sampling.

The engine trains on any ``Sequence[Sample]``: a dataset read by a format reader, the synthetic
generator streamed on the fly, or anything a ``factory`` returns.
"""

from __future__ import annotations

import importlib
from typing import Any, Callable, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from pomona.data.sample import Sample
from pomona.errors import ConfigError, EmptyDatasetError

__all__ = [
    "sample_to_tensors",
    "collate",
    "build_dataset",
    "AugmentedDataset",
    "ShardedBatchSampler",
    "dataset_categories",
    "take_first",
    "training_box_sizes",
    "derived_scale_ranges",
]


def sample_to_tensors(sample: Sample, min_box_size: float = 1.0) -> Tuple[torch.Tensor, Dict[str, torch.Tensor]]:
    """One sample -> (image ``float32[3, H, W]`` in 0..1, target dict of the model contract).

    Target: ``boxes float32[N, 4]``, ``labels int64[N]`` (1-based), ``masks uint8[N, H, W]`` (when the
    sample has masks), ``image_id int64[]``. Instances with a box thinner than ``min_box_size``
    pixels are dropped (torchvision's detectors reject degenerate boxes).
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
        self.epoch = int(epoch)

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


def build_dataset(spec: Optional[Mapping[str, Any]], key: str = "data.train") -> Optional[Sequence[Sample]]:
    """Build the dataset a ``data.train`` / ``data.val`` config section describes (None if unset)."""
    if spec is None or spec.get("source") is None:
        return None
    source = spec["source"]
    kwargs = dict(spec.get("kwargs") or {})
    if source == "folder":
        try:
            from pomona.data.formats import load_dataset
        except ImportError as exc:
            raise ConfigError(f"dataset readers are not available ({exc})", key) from None
        dataset = load_dataset(spec["path"], **kwargs)
    elif source == "synthetic":
        dataset = _synthetic_dataset(kwargs, key)
    elif source == "factory":
        dataset = _import_callable(spec["factory"], f"{key}.factory")(**kwargs)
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


def derived_scale_ranges(model: Any, dataset: Sequence[Sample]) -> List[Tuple[float, float]]:
    """Scale ranges for a SOLOv2 from its training data (:func:`pomona.ops.levels.derive_scale_ranges`)."""
    from pomona.ops.levels import derive_scale_ranges

    transform = model.transform
    sizes = training_box_sizes(dataset, transform.min_size, transform.max_size)
    if len(sizes) == 0:
        raise EmptyDatasetError("scale_ranges: auto found no boxes in the training data", "model.kwargs.scale_ranges")
    return derive_scale_ranges(sizes, len(model.scale_ranges))
