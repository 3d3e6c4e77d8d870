"""Mask sources: where a frame's instance masks come from.

A mask source has a ``name`` (the ``model`` entry of the records) and
``masks_of(item: InputFrame) -> FrameMasks``. Three kinds:

* a model: :class:`~pomona.pipeline.Predictor` (any inference path, any checkpoint or ONNX file,
  see :func:`~pomona.pipeline.load_predictor`);
* masks from files: :class:`FileMasks` (a label PNG, or an annotated dataset matched by file name);
* the ground truth that came with the frame: :class:`TruthMasks` (an annotated dataset as input,
  or the synthetic scenes of the demo).

:func:`open_masks` turns a ``--masks`` value into one of the last two.
"""

from __future__ import annotations

import os
from typing import Any, Dict, List, Optional, Protocol, Tuple, Union, runtime_checkable

import numpy as np

from pomona.errors import ImageReadError
from pomona.pipeline.record import FrameMasks, InputFrame

__all__ = ["MaskSource", "FileMasks", "TruthMasks", "ExternalMasks", "open_masks"]

PathLike = Union[str, "os.PathLike[str]"]


@runtime_checkable
class MaskSource(Protocol):
    """Anything that gives the masks of a frame (see the module docstring)."""

    @property
    def name(self) -> str: ...

    def masks_of(self, item: InputFrame) -> FrameMasks: ...


class TruthMasks:
    """The ground-truth masks that ride along with each frame (``item.truth``).

    Args:
        name: the ``model`` entry of the records (``"masks:gt"``).
    """

    def __init__(self, name: str = "masks:gt"):
        self._name = name

    @property
    def name(self) -> str:
        return self._name

    def masks_of(self, item: InputFrame) -> FrameMasks:
        truth = item.truth
        if truth is None or truth.masks is None:
            raise ImageReadError("--masks gt needs an annotated dataset with masks as input", item.source)
        labels = None if truth.labels is None else np.asarray(truth.labels, np.int64).reshape(-1) + 1
        return FrameMasks(truth.masks, None, None, labels, name=self.name, info={"path": "gt"})


class FileMasks:
    """Masks that come from a file instead of a model (another tool's output, or annotations).

    ``source`` is a label PNG (one id per instance, 0 = background; mask ``i`` is the ``i``-th
    smallest id; for a single input frame) or an annotated dataset (e.g. a COCO json), whose
    images are matched to frames by file name (with or without folder and colour suffix), then
    by frame id; a dataset of one image serves any single frame.
    """

    def __init__(self, source: PathLike):
        self.source = os.fspath(source)
        self._label_ids: List[int] = []
        self._label_masks: Optional[np.ndarray] = None
        self._dataset = None
        self._used_label_png = False
        if self.source == "gt":
            return
        if not os.path.exists(self.source):
            raise ImageReadError("masks file not found", self.source)
        if self.source.lower().endswith(".png"):
            from pomona.data.formats import read_label_image
            from pomona.data.limits import check_instances

            labels = read_label_image(self.source)
            self._label_ids = [int(i) for i in np.unique(labels) if i != 0]
            check_instances(len(self._label_ids), labels.shape[0], labels.shape[1], self.source)
            self._label_masks = np.zeros((len(self._label_ids),) + labels.shape, bool)
            for k, label in enumerate(self._label_ids):
                self._label_masks[k] = labels == label
        else:
            from pomona.data.formats import load_dataset

            self._dataset = load_dataset(self.source)
            self._by_name: Dict[str, int] = {}
            for i, record in enumerate(self._dataset.records):
                name = str(record["file_name"])
                self._by_name.setdefault(name, i)
                self._by_name.setdefault(os.path.basename(name), i)
                self._by_name.setdefault(_strip_colour_suffix(os.path.splitext(os.path.basename(name))[0]), i)

    @property
    def name(self) -> str:
        return "masks:gt" if self.source == "gt" else f"masks:{os.path.basename(self.source)}"

    def masks_of(self, item: InputFrame) -> FrameMasks:
        masks, scores, description = self.masks_for(item)
        return FrameMasks(masks, scores, None, None, name=self.name, info=description)

    def masks_for(self, item: InputFrame) -> Tuple[np.ndarray, Optional[np.ndarray], Dict[str, Any]]:
        """-> (``bool[N, H, W]`` masks, scores or ``None``, a description for the JSON)."""
        if self.source == "gt":
            found = TruthMasks().masks_of(item)
            return found.masks, None, {"path": "gt"}
        if self._label_masks is not None:
            if self._used_label_png:
                raise ImageReadError(
                    "a label PNG holds the masks of one frame, but several frames were given", self.source
                )
            self._used_label_png = True
            return self._label_masks, None, {"path": self.source, "label_ids": self._label_ids}
        index = self._match(item)
        record = self._dataset.records[index]
        instances = self._dataset.instances(index)  # the masks, without reading the image again
        if instances.masks is None:
            raise ImageReadError(f"the annotations of {record['file_name']} carry no masks", self.source)
        return instances.masks, None, {"path": self.source, "image": str(record["file_name"])}

    def _match(self, item: InputFrame) -> int:
        names = [item.file_name or "", os.path.basename(item.file_name or "")]
        names.append(_strip_colour_suffix(os.path.splitext(os.path.basename(item.file_name or ""))[0]))
        names.append(item.frame.frame_id or "")
        for name in names:
            if name and name in self._by_name:
                return self._by_name[name]
        if len(self._dataset.records) == 1:
            return 0
        raise ImageReadError(f"no image in the masks file matches the frame {item.frame.frame_id!r}", self.source)


#: the name this class had in ``pomona.predict`` (``ExternalMasks("gt")`` still means the ground truth)
ExternalMasks = FileMasks


def open_masks(spec: PathLike) -> Union[TruthMasks, FileMasks]:
    """A ``--masks`` value as a mask source: ``"gt"`` -> :class:`TruthMasks`, else :class:`FileMasks`."""
    return TruthMasks() if os.fspath(spec) == "gt" else FileMasks(spec)


def _strip_colour_suffix(stem: str) -> str:
    from pomona.data.io import COLOR_SUFFIXES

    for suffix in COLOR_SUFFIXES:
        if stem.endswith(suffix) and len(stem) > len(suffix):
            return stem[: -len(suffix)]
    return stem
