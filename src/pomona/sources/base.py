"""The frame-source interface and :func:`open_source`, which picks a source from a spec string.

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

__all__ = ["FrameSource", "SourceStats", "open_source", "is_realsense_recording"]

#: file endings of recordings (ROS 1 bags, ROS 2 sqlite3 / mcap storage).
RECORDING_EXTENSIONS = (".bag", ".db3", ".mcap")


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


def bag_topics(path: "os.PathLike[str] | str") -> Dict[str, str]:
    """``{topic: message type}`` of a ROS 1 / ROS 2 bag (via ``rosbags``; no ROS needed)."""
    from pomona.sources.rosbag import open_reader

    reader = open_reader(path)
    try:
        return {c.topic: c.msgtype for c in reader.connections}
    finally:
        reader.close()


def is_realsense_recording(topics: Dict[str, str]) -> bool:
    """librealsense's recorder writes ``/file_version`` and ``/device_<n>/sensor_<m>/...`` topics."""
    return "/file_version" in topics and any(t.startswith("/device_0/sensor_") for t in topics)


def open_source(spec: "os.PathLike[str] | str", **options: Any) -> FrameSource:
    """The frame source for ``spec``.

    ``spec`` is one of:

    - ``"realsense"`` (or ``"realsense:<serial>"``): a live camera; options ``width``, ``height``,
      ``fps`` (:class:`~pomona.sources.realsense.RealSenseSource`);
    - a RealSense recording (``.bag`` of older SDKs or ``.db3`` of librealsense >= 2.57, told
      apart from ROS bags by its ``/device_0/...`` topics);
    - a ROS 1 ``.bag`` or ROS 2 bag (folder with ``metadata.yaml``, ``.db3`` or ``.mcap``); options
      ``color_topic``, ``depth_topic``, ``info_topic``, ``sync_tolerance`` (seconds), ``intrinsics``,
      ``depth_scale`` (:class:`~pomona.sources.rosbag.RosbagSource`);
    - a frame folder (:func:`pomona.data.io.read_frame_folder`); options ``intrinsics``,
      ``depth_unit``.

    Options a source does not take are refused (``ConfigError``) rather than ignored.
    """
    text = os.fspath(spec)
    if text == "realsense" or text.startswith("realsense:"):
        from pomona.sources.realsense import RealSenseSource

        serial = text.split(":", 1)[1] if ":" in text else None
        return RealSenseSource(serial=serial, **_only(options, RealSenseSource.OPTIONS, "a live RealSense", text))
    if not os.path.exists(text):
        raise SourceError("no such file or folder (expected 'realsense', a recording, a bag or a frame folder)", text)
    if os.path.isdir(text) and not _is_ros2_bag_folder(text):
        from pomona.sources.folder import FolderSource

        return FolderSource(text, **_only(options, FolderSource.OPTIONS, "a frame folder", text))
    if os.path.isfile(text) and not text.lower().endswith(RECORDING_EXTENSIONS):
        raise SourceError(f"not a recording (expected one of {', '.join(RECORDING_EXTENSIONS)} or a folder)", text)
    topics = bag_topics(text)
    if is_realsense_recording(topics):
        from pomona.sources.realsense import RealSensePlayback

        return RealSensePlayback(text, **_only(options, RealSensePlayback.OPTIONS, "a RealSense recording", text))
    from pomona.sources.rosbag import RosbagSource

    return RosbagSource(text, **_only(options, RosbagSource.OPTIONS, "a ROS bag", text))


def _is_ros2_bag_folder(path: str) -> bool:
    return os.path.isfile(os.path.join(path, "metadata.yaml"))


def _only(options: Dict[str, Any], allowed: tuple, kind: str, spec: str) -> Dict[str, Any]:
    from pomona.errors import ConfigError

    given = {k: v for k, v in options.items() if v is not None}
    extra = sorted(set(given) - set(allowed))
    if extra:
        raise ConfigError(f"{kind} takes no option(s) {', '.join(extra)} (it takes {', '.join(allowed)})", spec)
    return given
