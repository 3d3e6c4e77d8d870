"""Picks the frame source for a spec string: ``"realsense"``, a recording, a bag or a frame folder.

Apart from :mod:`pomona.sources.base` (the interface) so that the interface imports none of the
sources that implement it.
"""

from __future__ import annotations

import os
from typing import Any, Dict

from pomona.errors import SourceError
from pomona.sources.base import FrameSource

__all__ = ["open_source", "bag_topics", "is_realsense_recording", "RECORDING_EXTENSIONS"]

#: file endings of recordings (ROS 1 bags, ROS 2 sqlite3 / mcap storage).
RECORDING_EXTENSIONS = (".bag", ".db3", ".mcap")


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
