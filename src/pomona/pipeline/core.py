"""The one loop: frames x mask source -> picking records -> sinks."""

from __future__ import annotations

import re
import time
from typing import Any, Dict, Iterable, List, Optional, Sequence, Union

from pomona.data.frame import RGBDFrame
from pomona.localize import LocalizeConfig
from pomona.pipeline.inputs import as_item
from pomona.pipeline.masks import MaskSource
from pomona.pipeline.record import InputFrame, PickingRecord, frame_stem, make_record
from pomona.pipeline.sinks import Sink

__all__ = ["Pipeline", "NO_DEPTH_NOTE"]

#: said once per run when frames came without depth
NO_DEPTH_NOTE = ("no depth was given ({count} of {frames} frame(s)): apples are segmented and checked in 2-D "
                 "(circle, occlusion, centre on the apple), but no 3D picking point, fruit centre or size is "
                 "reported; every apple that passes the 2-D checks is not pickable with reason no_valid_depth")


class Pipeline:
    """Frames x a mask source -> :class:`~pomona.pipeline.PickingRecord` per frame -> sinks.

    Args:
        masks: the mask source (:class:`~pomona.pipeline.Predictor`, :class:`~pomona.pipeline.FileMasks`,
            :class:`~pomona.pipeline.TruthMasks`, or anything with ``name`` and ``masks_of(item)``).
        localize_config: how apples are localized (default: :class:`~pomona.localize.LocalizeConfig`,
            robust); a :class:`Predictor` given without one lends its own ``localize_config``.
        sinks: where records go, in this order (see :mod:`pomona.pipeline.sinks`).
        rle: put each apple's mask as COCO RLE into the record (``apples[i]["mask"]``).

    Use :meth:`process` per frame (a robot node: one frame in, one record out, no files), or
    :meth:`run` over an iterable of frames (each record also goes to every sink). Each record
    gets a file-name stem (the frame id, else the source's stem), made unique among the records
    :meth:`write` hands to the sinks (repeats get ``_1``, ``_2``...). :attr:`stats` counts what ran; :meth:`notes` says what a user
    should know about the run (e.g. that no depth was given), once.
    """

    def __init__(self, masks: MaskSource, localize_config: Optional[LocalizeConfig] = None,
                 sinks: Sequence[Sink] = (), *, rle: bool = True):
        if localize_config is None:
            localize_config = getattr(masks, "localize_config", None) or LocalizeConfig()
        self.masks = masks
        self.localize_config = localize_config
        self.sinks: List[Sink] = list(sinks)
        self.rle = bool(rle)
        self.stats: Dict[str, Any] = {"frames": 0, "frames_without_depth": 0, "apples": 0, "pickable": 0,
                                      "time_s": {"model": 0.0, "localize": 0.0, "io": 0.0}}
        self._stems: Dict[str, int] = {}

    def process(self, frame: Union[RGBDFrame, InputFrame]) -> PickingRecord:
        """One frame (an :class:`~pomona.data.frame.RGBDFrame`, or an
        :class:`~pomona.pipeline.InputFrame` with its source and truth) -> its record. Writes nothing."""
        item = as_item(frame)
        found = self.masks.masks_of(item)
        record = make_record(item, found, self.localize_config, rle=self.rle)
        record.stem = _file_stem(frame_stem(item))
        timings = record.data["timings_ms"]
        spent = self.stats["time_s"]
        spent["model"] += (timings["preprocess"] + timings["model"] + timings["postprocess"]) / 1e3
        spent["localize"] += timings["localize"] / 1e3
        self.stats["frames"] += 1
        self.stats["frames_without_depth"] += int(item.frame.depth is None)
        self.stats["apples"] += record.data["num_apples"]
        self.stats["pickable"] += record.data["num_pickable"]
        return record

    def write(self, record: PickingRecord) -> None:
        """Hand ``record`` to every sink, in order (its ``stem`` made unique among those written)."""
        tick = time.perf_counter()
        count = self._stems.get(record.stem, 0)
        self._stems[record.stem] = count + 1
        if count:
            record.stem = f"{record.stem}_{count}"
        for sink in self.sinks:
            sink.write(record)
        self.stats["time_s"]["io"] += time.perf_counter() - tick

    def run(self, frames: Iterable[Union[RGBDFrame, InputFrame]], progress: Optional[bool] = False,
            total: Optional[int] = None) -> Dict[str, Any]:
        """:meth:`process` and :meth:`write` every frame, then close the sinks.

        ``progress``: a tqdm bar (``None``: only on a terminal). Returns :attr:`stats` plus
        ``wall_s``, ``fps`` and ``per_frame_ms`` (model = pre-processing + forward +
        post-processing, localize, io = reading frames and writing sinks).
        """
        from tqdm import tqdm

        start = time.perf_counter()
        iterator = iter(frames)
        bar = tqdm(total=total, unit="frame", disable=None if progress is None else not progress)
        try:
            while True:
                tick = time.perf_counter()
                frame = next(iterator, None)
                self.stats["time_s"]["io"] += time.perf_counter() - tick
                if frame is None:
                    break
                self.write(self.process(frame))
                bar.update(1)
        finally:
            bar.close()
            self.close()
        wall = time.perf_counter() - start
        count = self.stats["frames"]
        spent = self.stats["time_s"]
        return {**self.stats, "wall_s": wall, "fps": count / wall if wall > 0 else 0.0,
                "per_frame_ms": {k: 1e3 * v / max(count, 1) for k, v in spent.items()}}

    def close(self) -> None:
        """Close every sink (a COCO results file is written now)."""
        for sink in self.sinks:
            close = getattr(sink, "close", None)  # a plain writer may have no close()
            if callable(close):
                close()

    def notes(self) -> List[str]:
        """What a user should know about the frames processed so far (each said once)."""
        out = []
        if self.stats["frames_without_depth"]:
            out.append(NO_DEPTH_NOTE.format(count=self.stats["frames_without_depth"], frames=self.stats["frames"]))
        return out

    def __enter__(self) -> "Pipeline":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _file_stem(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "frame"
