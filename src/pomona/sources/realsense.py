"""Intel RealSense: a live camera and librealsense recordings, through one pyrealsense2 pipeline.

Both give depth aligned to colour (``rs.align(rs.stream.color)``), the colour stream's intrinsics
(:meth:`Intrinsics.from_realsense`) and depth in metres with the depth sensor's own scale
(``depth_sensor.get_depth_scale()``; 1 mm on D400s, 0.25 mm on the L515). A recording is played
as fast as it is read (``set_real_time(False)``), once; its end is the playback stopping.
"""

from __future__ import annotations

import os
from typing import Any, Iterator, Optional

import numpy as np

from pomona.data.frame import RGBDFrame
from pomona.errors import SourceError
from pomona.sources.base import FrameSource

__all__ = ["RealSenseSource", "RealSensePlayback"]

#: how long to wait for a frameset before a live camera counts as stalled / a recording as ended.
LIVE_TIMEOUT_MS = 5000
PLAYBACK_TIMEOUT_MS = 2000
POLL_MS = 20
END_DRAIN_MS = 500  # after the playback stopped, wait this long for frames still in the pipeline


def _rs():
    try:
        import pyrealsense2 as rs
    except ImportError:  # pragma: no cover - depends on the install
        raise SourceError("RealSense input needs pyrealsense2 (pip install 'pomona[camera]')", "realsense") from None
    return rs


class _RealSensePipeline(FrameSource):
    """What a live camera and a recording share: start, align, convert, stop."""

    sync_tolerance_ms = 20.0

    def _start(self, config: Any, playback: bool = False) -> None:
        rs = _rs()
        self.pipeline = rs.pipeline()
        try:
            if playback:
                # resolve first: the pipeline starts the device resolved here, so the playback is
                # switched off real time before its first frame (pausing after start races with it)
                resolved = config.resolve(rs.pipeline_wrapper(self.pipeline))
                resolved.get_device().as_playback().set_real_time(False)
            self.profile = self.pipeline.start(config)
        except RuntimeError as exc:
            raise SourceError(f"cannot start the RealSense pipeline ({exc})", self.spec) from None
        self._started = True
        device = self.profile.get_device()
        try:
            self.depth_scale = float(device.first_depth_sensor().get_depth_scale())
        except RuntimeError as exc:
            self.close()
            raise SourceError(f"the device has no depth sensor with a depth scale ({exc})", self.spec) from None
        from pomona.camera import Intrinsics

        try:
            colour = self.profile.get_stream(rs.stream.color).as_video_stream_profile()
        except RuntimeError:
            self.close()
            raise SourceError("no colour stream (pomona needs colour and depth)", self.spec) from None
        self.intrinsics = Intrinsics.from_realsense(colour.get_intrinsics(), source=self.spec)
        self.align = rs.align(rs.stream.color)
        self.stats.chosen = {"depth_scale": self.depth_scale, "color": str(colour)}

    def _framesets(self) -> Iterator[Any]:  # pragma: no cover - abstract
        raise NotImplementedError

    def _frames(self) -> Iterator[RGBDFrame]:
        rs = _rs()
        last = (None, None)
        for frameset in self._framesets():
            aligned = self.align.process(frameset)
            colour, depth = aligned.get_color_frame(), aligned.get_depth_frame()
            if not colour or not depth:
                self.stats.skip("incomplete_frameset")
                continue
            # the pipeline repeats the latest frame of a stream while the other one updates: yield
            # each colour frame once, with a depth frame not used before
            numbers = (colour.get_frame_number(), depth.get_frame_number())
            if numbers[0] == last[0]:
                continue
            if numbers[1] == last[1]:  # a new colour frame without a new depth frame
                self.stats.skip("unmatched_color")
                continue
            if abs(colour.get_timestamp() - depth.get_timestamp()) > self.sync_tolerance_ms:
                self.stats.skip("unmatched_color")
                continue
            last = numbers
            yield self._to_frame(colour, depth, rs)

    def _to_frame(self, colour: Any, depth: Any, rs: Any) -> RGBDFrame:
        image = np.asanyarray(colour.get_data())
        fmt = colour.get_profile().format()
        if fmt == rs.format.bgr8:
            image = image[..., ::-1]
        elif fmt in (rs.format.rgba8, rs.format.bgra8):
            image = image[..., [2, 1, 0]] if fmt == rs.format.bgra8 else image[..., :3]
        elif fmt != rs.format.rgb8:
            raise SourceError(f"unsupported RealSense colour format {fmt} (use rgb8 or bgr8)", self.spec)
        metres = np.asanyarray(depth.get_data()).astype(np.float32) * np.float32(self.depth_scale)
        # copy: the arrays view librealsense's frame buffers, which are recycled once released
        return RGBDFrame(np.array(image, order="C"), metres, self.intrinsics,
                         frame_id=f"{colour.get_frame_number():06d}", timestamp=colour.get_timestamp() / 1e3)

    def close(self) -> None:
        if getattr(self, "_started", False):
            self._started = False
            try:
                self.pipeline.stop()
            except RuntimeError:  # already stopped by the end of a recording
                pass


class RealSenseSource(_RealSensePipeline):
    """A live RealSense camera: colour ``width x height`` rgb8 and depth z16 at ``fps``.

    ``serial`` picks one of several cameras. Timestamps are the colour frames' (ms -> s).
    """

    name = "realsense"
    OPTIONS = ("width", "height", "fps", "max_frames")

    def __init__(self, serial: Optional[str] = None, width: int = 640, height: int = 480, fps: int = 30,
                 max_frames: Optional[int] = None):
        super().__init__("realsense" if serial is None else f"realsense:{serial}")
        rs = _rs()
        config = rs.config()
        if serial:
            config.enable_device(serial)
        config.enable_stream(rs.stream.color, int(width), int(height), rs.format.rgb8, int(fps))
        config.enable_stream(rs.stream.depth, int(width), int(height), rs.format.z16, int(fps))
        self.max_frames = max_frames
        self._start(config)

    @property
    def length(self) -> Optional[int]:
        return self.max_frames

    def _framesets(self) -> Iterator[Any]:
        count = 0
        while self.max_frames is None or count < self.max_frames:
            ok, frameset = self.pipeline.try_wait_for_frames(LIVE_TIMEOUT_MS)
            if not ok:
                raise SourceError(f"no frames from the camera for {LIVE_TIMEOUT_MS / 1e3:g} s", self.spec)
            count += 1
            yield frameset


class RealSensePlayback(_RealSensePipeline):
    """A librealsense recording (``.db3`` from SDK >= 2.57, ``.bag`` from older ones), played once."""

    name = "realsense-recording"
    OPTIONS = ()

    def __init__(self, path: Any):
        super().__init__(path)
        if not os.path.isfile(self.spec):
            raise SourceError("RealSense recording not found", self.spec)
        rs = _rs()
        config = rs.config()
        try:
            config.enable_device_from_file(self.spec, repeat_playback=False)
        except RuntimeError as exc:
            raise SourceError(f"pyrealsense2 {getattr(rs, '__version__', '')} cannot open the RealSense recording "
                              f"({exc})", self.spec) from None
        self._start(config, playback=True)
        self.playback = self.profile.get_device().as_playback()
        self._length = self._count_colour_frames()

    def _count_colour_frames(self) -> Optional[int]:
        try:
            from pomona.sources.rosbag import open_reader

            reader = open_reader(self.spec)
            counts = [c.msgcount for c in reader.connections
                      if "/Color_" in c.topic and c.topic.endswith(("/image/data", "/image/data/compressed"))]
            reader.close()
        except Exception:  # the count is a nicety for the progress bar
            return None
        return int(counts[0]) if len(counts) == 1 else None

    @property
    def length(self) -> Optional[int]:
        return self._length

    def _framesets(self) -> Iterator[Any]:
        rs = _rs()
        waited_ms, colours = 0, set()
        while True:
            ok, frameset = self.pipeline.try_wait_for_frames(POLL_MS)
            if ok:
                waited_ms = 0
                colour = frameset.get_color_frame()
                if colour:
                    colours.add(colour.get_frame_number())
                yield frameset
                continue
            waited_ms += POLL_MS
            # the end of a recording is its playback stopping; frames may still be on their way
            # through the pipeline then, so wait for as many colour frames as the file holds
            # (polling, rather than waiting out one long timeout at every end of file)
            stopped = self.playback.current_status() == rs.playback_status.stopped
            expected = self._length if self._length is not None else len(colours)
            if stopped and (len(colours) >= expected or waited_ms >= END_DRAIN_MS):
                return
            if waited_ms >= PLAYBACK_TIMEOUT_MS:
                raise SourceError(f"the recording stalled after {self.stats.frames} frames; it may be "
                                  "truncated", self.spec)
