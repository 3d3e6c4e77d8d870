"""Write RGB-D frames as a librealsense recording, without a camera (pyrealsense2 ``software_device``
+ ``recorder``): for tests, benchmarks and replaying synthetic scenes through the RealSense path.

pyrealsense2 2.59 records ROS 2 ``.db3`` files only (the recorder refuses other endings).
"""

from __future__ import annotations

import os
import time
from typing import Any, Iterable

import numpy as np

from pomona.data.frame import RGBDFrame
from pomona.errors import ConfigError, SourceError

__all__ = ["write_realsense_recording"]

_RS_DISTORTION = {"none": "none", "brown_conrady": "brown_conrady", "inverse_brown_conrady": "inverse_brown_conrady",
                  "modified_brown_conrady": "modified_brown_conrady"}


def _rs_intrinsics(rs: Any, intr: Any) -> Any:
    out = rs.intrinsics()
    out.width, out.height = intr.width, intr.height
    out.fx, out.fy, out.ppx, out.ppy = intr.fx, intr.fy, intr.cx, intr.cy
    out.model = getattr(rs.distortion, _RS_DISTORTION[intr.model])
    out.coeffs = [float(c) for c in intr.coeffs]
    return out


def write_realsense_recording(path: "os.PathLike[str] | str", frames: Iterable[RGBDFrame], depth_scale: float = 0.001,
                              fps: int = 30, pace_s: float = 0.005) -> int:
    """Record ``frames`` (all of one size, with intrinsics and depth) as a RealSense ``.db3``.

    The colour stream is rgb8, the depth stream z16 in ``depth_scale`` metres per unit (stored as
    the depth sensor's ``depth_units`` option), both with the frame's intrinsics and an identity
    extrinsic (aligning depth to colour then moves pixels only by librealsense's rasterisation and
    lens-model round trip). Frame ``i`` gets frame number ``i`` and the frame's timestamp (or
    ``i / fps``). ``pace_s`` spaces the frames so that the recorder's queue keeps up; the file is
    read back to check that every frame was kept. Returns the number of frames written.
    """
    import pyrealsense2 as rs

    path = os.fspath(path)
    if not path.endswith(".db3"):
        raise ConfigError("pyrealsense2 2.59 records .db3 files only", path)
    frames = iter(frames)
    first = next(frames, None)
    if first is None or first.depth is None or first.intrinsics is None:
        raise ConfigError("a recording needs at least one frame with depth and intrinsics", path)
    device = rs.software_device()
    depth_sensor, colour_sensor = device.add_sensor("Depth"), device.add_sensor("Color")
    intr = _rs_intrinsics(rs, first.intrinsics)
    profiles = {}
    for sensor, kind, fmt, bpp, uid in ((depth_sensor, rs.stream.depth, rs.format.z16, 2, 0),
                                        (colour_sensor, rs.stream.color, rs.format.rgb8, 3, 1)):
        stream = rs.video_stream()
        stream.type, stream.index, stream.uid, stream.fmt, stream.bpp = kind, 0, uid, fmt, bpp
        stream.width, stream.height, stream.fps, stream.intrinsics = first.width, first.height, int(fps), intr
        profiles[kind] = sensor.add_video_stream(stream)
    depth_sensor.add_read_only_option(rs.option.depth_units, float(depth_scale))
    identity = rs.extrinsics()
    identity.rotation, identity.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
    profiles[rs.stream.depth].register_extrinsics_to(profiles[rs.stream.color], identity)
    recorder = rs.recorder(path, device)
    sink = rs.frame_queue(64)
    for sensor, kind in ((depth_sensor, rs.stream.depth), (colour_sensor, rs.stream.color)):
        sensor.open(profiles[kind])
        sensor.start(sink)
    count = 0
    try:
        for index, frame in enumerate(_chain(first, frames)):
            if frame.rgb.shape != first.rgb.shape or frame.depth is None:
                raise ConfigError(f"frame {index} differs in size from the first or has no depth", path)
            units = np.round(frame.depth / depth_scale)
            if units.max(initial=0) > 65535:
                raise ConfigError(f"depth beyond {65535 * depth_scale:g} m does not fit z16 at this scale", path)
            stamp_ms = 1e3 * (frame.timestamp if frame.timestamp is not None else index / fps)
            for sensor, kind, pixels, bpp in ((depth_sensor, rs.stream.depth, units.astype(np.uint16), 2),
                                              (colour_sensor, rs.stream.color, np.ascontiguousarray(frame.rgb), 3)):
                video = rs.software_video_frame()
                video.pixels, video.bpp, video.stride = pixels, bpp, frame.width * bpp
                video.timestamp, video.frame_number = stamp_ms, index
                video.domain = rs.timestamp_domain.system_time
                video.profile = profiles[kind].as_video_stream_profile()
                sensor.on_video_frame(video)
            count += 1
            time.sleep(pace_s)
    finally:
        for sensor in (depth_sensor, colour_sensor):
            sensor.stop()
            sensor.close()
        del recorder  # the recorder writes and closes the file when released
    if not os.path.isfile(path):  # pragma: no cover - librealsense failure
        raise SourceError("pyrealsense2's recorder wrote no file", path)
    recorded = _recorded_colour_frames(path)
    if recorded != count:  # the recorder drops frames when its queue overflows
        raise SourceError(f"the recorder kept {recorded} of {count} frames; write with a larger pace_s", path)
    return count


def _recorded_colour_frames(path: str) -> int:
    from pomona.sources.rosbag import open_reader

    reader = open_reader(path)
    try:
        return sum(c.msgcount for c in reader.connections
                   if "/Color_" in c.topic and c.topic.endswith(("/image/data", "/image/data/compressed")))
    finally:
        reader.close()


def _chain(first: RGBDFrame, rest: Iterable[RGBDFrame]):
    yield first
    yield from rest
