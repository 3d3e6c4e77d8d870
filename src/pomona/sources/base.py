"""The frame-source interface every source implements (:func:`~pomona.sources.open_source`,
in :mod:`pomona.sources.factory`, picks a source from a spec string).

A source is an iterable of :class:`RGBDFrame` (colour ``uint8[H, W, 3]`` RGB, depth ``float32[H, W]``
metres registered to colour, the colour camera's intrinsics, a timestamp in seconds), with a
length when it is known and a context manager that closes the device or file::

    with open_source("field_day.bag", color_topic="/camera/color/image_raw") as source:
        for frame in source:
            ...
        print(source.stats.skipped)
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Dict, Iterator, Optional

from pomona.data.frame import RGBDFrame
from pomona.errors import SourceError

__all__ = ["FrameSource", "SourceStats"]


@dataclasses.dataclass
class SourceStats:
    """What a source did besides yielding frames (filled in while iterating).

    ``skipped`` counts frames dropped per reason (``"unmatched_color"``, ``"unmatched_depth"``,
    ``"bad_message"``, ...); ``chosen`` records decisions such as the topics used.
    """

    frames: int = 0
    skipped: Dict[str, int] = dataclasses.field(default_factory=dict)
    chosen: Dict[str, Any] = dataclasses.field(default_factory=dict)
    warnings: list = dataclasses.field(default_factory=list)

    def skip(self, reason: str, warning: Optional[str] = None) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + 1
        if warning is not None:
            self.warnings.append(warning)

    def to_dict(self) -> Dict[str, Any]:
        return dataclasses.asdict(self)


class FrameSource:
    """Base of every source: iterate for frames, ``len()`` when known, ``with`` to close.

    Subclasses implement :meth:`_frames` (a generator of :class:`RGBDFrame`) and, when they hold a
    device or file, :meth:`close`. ``length`` is the number of frames the source expects to yield
    (``None`` when unknown, e.g. a live camera); frames dropped for a reason are counted in
    :attr:`stats` and make the yield shorter than ``length``.
    """

    name: str = "source"

    def __init__(self, spec: Any):
        self.spec = os.fspath(spec) if isinstance(spec, os.PathLike) else spec
        self.stats = SourceStats()

    @property
    def length(self) -> Optional[int]:
        return None

    def __len__(self) -> int:
        # len() must return an int; callers that accept unknown lengths use ``.length``
        if self.length is None:
            raise TypeError(f"the length of {self.name} source {self.spec!r} is not known")
        return self.length

    def __iter__(self) -> Iterator[RGBDFrame]:
        for frame in self._frames():
            self.stats.frames += 1
            yield frame

    def _frames(self) -> Iterator[RGBDFrame]:  # pragma: no cover - abstract
        raise NotImplementedError

    def close(self) -> None:
        """Release the device or file (idempotent)."""

    def __enter__(self) -> "FrameSource":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def describe(self) -> Dict[str, Any]:
        """A JSON-ready summary: kind, spec, length and stats."""
        return {"source": self.name, "spec": os.fspath(self.spec), "length": self.length, **self.stats.to_dict()}
