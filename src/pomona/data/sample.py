"""The one annotated-sample type every dataset reader produces and every model consumes."""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence

import numpy as np

from pomona.camera import Intrinsics
from pomona.errors import AnnotationError

__all__ = ["Instances", "Sample", "AnnotatedDataset"]


@dataclasses.dataclass
class Instances:
    """The objects annotated in one image.

    Attributes:
        boxes: ``float32[N, 4]`` as ``x1, y1, x2, y2`` in pixels of the image.
        labels: ``int64[N]`` indices into the dataset's ``categories`` (0-based, no background).
        masks: ``bool[N, H, W]`` visible masks, or ``None`` for box-only annotations.
        attributes: one dict per instance for everything else (``iscrowd``, ``area``,
            ``mask_derived`` for masks made from boxes, 3D truth of synthetic apples, ...).
    """

    boxes: np.ndarray
    labels: np.ndarray
    masks: Optional[np.ndarray] = None
    attributes: List[Dict[str, Any]] = dataclasses.field(default_factory=list)

    def __post_init__(self) -> None:
        self.boxes = np.asarray(self.boxes, np.float32).reshape(-1, 4)
        self.labels = np.asarray(self.labels, np.int64).reshape(-1)
        n = len(self.boxes)
        if len(self.labels) != n:
            raise AnnotationError(f"{n} boxes but {len(self.labels)} labels")
        if self.masks is not None:
            self.masks = np.asarray(self.masks, bool)
            if self.masks.ndim != 3 or len(self.masks) != n:
                raise AnnotationError(f"{n} boxes but masks of shape {self.masks.shape}")
        if not self.attributes:
            self.attributes = [{} for _ in range(n)]
        elif len(self.attributes) != n:
            raise AnnotationError(f"{n} boxes but {len(self.attributes)} attribute records")

    def __len__(self) -> int:
        return len(self.boxes)

    @classmethod
    def empty(cls, height: int = 0, width: int = 0, with_masks: bool = False) -> "Instances":
        masks = np.zeros((0, height, width), bool) if with_masks else None
        return cls(np.zeros((0, 4), np.float32), np.zeros((0,), np.int64), masks, [])

    def select(self, keep: Sequence[int] | np.ndarray) -> "Instances":
        keep = np.asarray(keep)
        if keep.dtype == bool:
            keep = np.flatnonzero(keep)
        elif keep.size == 0:  # an empty list is float64 to numpy, which cannot index
            keep = keep.astype(np.int64)
        return Instances(
            self.boxes[keep],
            self.labels[keep],
            None if self.masks is None else self.masks[keep],
            [self.attributes[i] for i in keep],
        )


@dataclasses.dataclass
class Sample:
    """One annotated image, with depth and intrinsics when the data has them.

    Attributes:
        image: ``uint8[H, W, 3]`` RGB.
        instances: the annotations.
        depth: ``float32[H, W]`` metres (0 = no depth) or ``None``.
        intrinsics: of the colour camera, or ``None``.
        image_id: stable integer id (COCO image id where the data came from COCO).
        file_name: the image's path relative to the dataset's image root.
        meta: anything else the reader knows (source file, scene parameters, ...).
    """

    image: np.ndarray
    instances: Instances
    depth: Optional[np.ndarray] = None
    intrinsics: Optional[Intrinsics] = None
    image_id: int = 0
    file_name: str = ""
    meta: Dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    @property
    def width(self) -> int:
        return int(self.image.shape[1])


class AnnotatedDataset(Sequence[Sample]):
    """A sequence of samples decoded lazily: images and masks are read on ``__getitem__``.

    Readers build it from a list of per-image records and a loader that turns one record
    into a :class:`Sample`; cheap metadata (sizes, boxes) stays available through
    :attr:`records` for ``data info`` without decoding any image.

    Args:
        categories: class names, index = label.
        records: one dict per image with at least ``file_name``, ``width``, ``height``, ``image_id``
            and ``boxes`` (``float32[N, 4]``) and ``labels``; readers may add more.
        loader: ``record -> Sample``.
        source: the file or folder it came from (for messages).
        has_masks: whether instances carry masks.
        masks_derived: a description when masks were derived from boxes (e.g. ``"ellipse"``).
    """

    def __init__(
        self,
        categories: Sequence[str],
        records: Sequence[Dict[str, Any]],
        loader: Callable[[Dict[str, Any]], Sample],
        source: Any = None,
        has_masks: bool = False,
        masks_derived: Optional[str] = None,
    ):
        self.categories = list(categories)
        self.records = list(records)
        self._loader = loader
        self.source = source
        self.has_masks = has_masks
        self.masks_derived = masks_derived

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, index):  # type: ignore[override]
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(len(self)))]
        return self._loader(self.records[index])

    def __iter__(self) -> Iterator[Sample]:
        for record in self.records:
            yield self._loader(record)

    def instances(self, index: int) -> Instances:
        """The annotations of image ``index``, decoded without reading the image where the
        reader can (its loader has ``load_instances(record)``), else from the full sample."""
        load = getattr(self._loader, "load_instances", None)
        if callable(load):
            return load(self.records[index])
        return self[index].instances

    def subset(self, indices: Sequence[int]) -> "AnnotatedDataset":
        return AnnotatedDataset(
            self.categories, [self.records[i] for i in indices], self._loader, self.source, self.has_masks,
            self.masks_derived,
        )

    def __repr__(self) -> str:
        return (
            f"AnnotatedDataset({len(self)} images, categories={self.categories}, "
            f"masks={'derived:' + self.masks_derived if self.masks_derived else self.has_masks}, source={self.source})"
        )
