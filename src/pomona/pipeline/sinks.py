"""Sinks: where picking records go.

A sink has ``write(record: PickingRecord) -> None`` and ``close() -> None``; the pipeline calls
them in the order given, so a sink may add entries to ``record.data`` for the ones after it (the
demo adds its ``truth`` section that way). Four kinds:

* :class:`JsonFileSink` — ``<dir>/<stem>.json`` per frame, written atomically;
* :class:`JsonLinesSink` — one record per line of a JSON Lines file, flushed as written;
* :class:`CocoResultsSink` — one COCO results file (``bbox`` xywh, ``score``, ``category_id``,
  ``segmentation`` RLE) that ``pycocotools`` ``COCO.loadRes`` reads, written atomically on close;
* :class:`OverlaySink` — the Fig. 12 overlay PNG per frame (:mod:`pomona.visualize.overlay`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Dict, List, Optional, Protocol, Union, runtime_checkable

import numpy as np

from pomona.pipeline.record import PickingRecord
from pomona.utils.io import atomic_write_text

__all__ = ["Sink", "JsonFileSink", "JsonLinesWriter", "JsonLinesSink", "CocoResultsSink", "OverlaySink"]

PathLike = Union[str, "os.PathLike[str]"]


@runtime_checkable
class Sink(Protocol):
    """Anything that takes records (see the module docstring)."""

    def write(self, record: PickingRecord) -> None: ...

    def close(self) -> None: ...


class JsonFileSink:
    """``<out_dir>/<record.stem>.json`` per frame (indented, atomic). ``paths`` lists what was written."""

    def __init__(self, out_dir: PathLike):
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.paths: List[str] = []

    def write(self, record: PickingRecord) -> None:
        path = self.out_dir / f"{record.stem}.json"
        atomic_write_text(path, json.dumps(record.data, indent=2) + "\n")
        self.paths.append(os.fspath(path))

    def close(self) -> None:
        pass


class JsonLinesWriter:
    """One JSON dict per line, flushed as written: a crash or Ctrl-C keeps every record before it.

    Unlike the per-frame files this is not written atomically (a stream has no end to wait for);
    a reader should ignore a last line without its newline.
    """

    def __init__(self, path: PathLike):
        self.path = os.fspath(path)
        parent = os.path.dirname(os.path.abspath(self.path))
        os.makedirs(parent, exist_ok=True)
        self._file = open(self.path, "w", encoding="utf-8")
        self.count = 0

    def write(self, record: Union[Dict[str, Any], PickingRecord]) -> None:
        data = record.data if isinstance(record, PickingRecord) else record
        self._file.write(json.dumps(data, separators=(",", ":")) + "\n")
        self._file.flush()
        self.count += 1

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()

    def __enter__(self) -> "JsonLinesWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


#: the sink name of :class:`JsonLinesWriter` (it takes records and plain dicts alike)
JsonLinesSink = JsonLinesWriter


class CocoResultsSink:
    """The detections of every frame as one COCO results file, written (atomically) on :meth:`close`.

    ``image_id`` is the dataset's id of the frame when it came from an annotated dataset, else
    the frame's position in the run (1, 2, ...); ``category_id`` the record's (1-based) label.
    ``pycocotools``' ``COCO(gt).loadRes(path)`` reads the file, and ``COCOeval`` scores it the
    way ``pomona val`` scores the same model (test: ``tests/test_pipeline.py``).
    """

    def __init__(self, path: PathLike):
        self.path = Path(path)
        self.results: List[Dict[str, Any]] = []
        self._count = 0
        self._closed = False

    def write(self, record: PickingRecord) -> None:
        from pomona.ops.masks import mask_to_rle

        self._count += 1
        image_id = record.item.image_id if record.item.image_id is not None else self._count
        scores = record.scores if record.scores is not None else [1.0] * len(record.masks)
        for i, apple in enumerate(record.data["apples"][: len(record.masks)]):  # the source's masks, not split parts
            x1, y1, x2, y2 = (float(v) for v in record.boxes[i])
            rle = apple.get("mask") or mask_to_rle(record.masks[i])
            self.results.append({"image_id": int(image_id), "category_id": int(record.labels[i]),
                                 "bbox": [x1, y1, x2 - x1, y2 - y1], "score": float(scores[i]),
                                 "segmentation": dict(rle)})

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            atomic_write_text(self.path, json.dumps(self.results))


class OverlaySink:
    """The Fig. 12 overlay of each frame as ``<out_dir>/<record.stem><suffix>.png``.

    Args:
        out_dir: the folder.
        suffix: after the stem (``"_overlay"`` beside per-frame JSON; ``""`` in an overlay folder).
        tint: tint the masks under the outlines.
        truth: draw the frame's ground-truth masks beside the predictions when it has them (and
            they are not the predictions themselves, as with ``--masks gt``).
        panel: append the legend and table panel (:func:`pomona.visualize.overlay.draw_overlay`).
    """

    def __init__(self, out_dir: PathLike, suffix: str = "_overlay", tint: bool = True, truth: bool = True,
                 panel: bool = True):
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.suffix, self.tint, self.truth, self.panel = suffix, tint, truth, panel
        self.paths: List[str] = []

    def write(self, record: PickingRecord) -> None:
        from pomona.visualize.overlay import write_overlay

        path = self.out_dir / f"{record.stem}{self.suffix}.png"
        truth = None
        gt = getattr(record.item.truth, "masks", None)
        if self.truth and gt is not None and (record.data.get("mask_source") or {}).get("path") != "gt":
            gt = np.asarray(gt, bool)
            truth = gt if gt.shape[1:] == (record.frame.height, record.frame.width) else None
        write_overlay(record.frame, record.apples, path, record.masks if self.tint and len(record.masks) else None,
                      truth=truth, panel=self.panel)
        self.paths.append(os.fspath(path))

    def close(self) -> None:
        pass


def last_path(sink: Optional[Any]) -> Optional[str]:
    """The file ``sink`` wrote last, or None."""
    paths = getattr(sink, "paths", None)
    return paths[-1] if paths else None
