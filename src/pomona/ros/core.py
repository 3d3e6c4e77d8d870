"""The ROS-independent half of the picking node: frames in, picking results out, in real time.

A ROS adapter (:mod:`pomona.ros.rospy_node` for ROS 1; a ROS 2 one would be the same size) owns
the subscriptions, the colour/depth synchronisation, the publishers and the clock. It hands
:class:`PickingCore` three kinds of calls from its callback threads:

* :meth:`PickingCore.on_color` / :meth:`PickingCore.on_depth` for every raw message (counted, so
  a silent topic can be named in the logs),
* :meth:`PickingCore.on_camera_info` for ``sensor_msgs/CameraInfo``,
* :meth:`PickingCore.on_pair` for each synchronised colour + depth pair.

The core keeps **one** pending pair (:class:`LatestSlot`): a pair that arrives while the model is
busy replaces the waiting one, which is counted as dropped, so the node never queues and always
works on the newest frame. A worker thread decodes the pair into an
:class:`~pomona.data.frame.RGBDFrame` (frame id and stamp from the colour header), runs the
injected per-frame function (``process(frame) -> result`` with ``.data`` (the
``pomona.picking/1`` dict), ``.apples`` and ``.masks``: :func:`pipeline_process`, i.e. the one
frame pipeline's :meth:`~pomona.pipeline.Pipeline.process`) and gives a :class:`FrameOutput` to the adapter's
``publish``. It keeps per-stage latency and delay statistics (:meth:`PickingCore.snapshot`, the
node's diagnostics) and says in the log, once, what a user must fix: no CameraInfo yet (frames
are skipped and the node waits), depth of another size than colour, a camera that stopped (and
that it came back), an encoding it cannot read.

Nothing here imports a ROS package; messages are read by attribute (ROS 1 and ROS 2 messages of
``sensor_msgs`` have the same fields except the stamp, see :func:`stamp_seconds`).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
import traceback
from collections import deque
from typing import Any, Callable, Deque, Dict, Generic, List, Optional, Set, TypeVar

import numpy as np

from pomona.data.frame import RGBDFrame
from pomona.errors import CameraError, ConfigError, DataError, PomonaError, SizeMismatchError

__all__ = [
    "REALSENSE_TOPICS",
    "DEFAULT_SLOP_S",
    "NodeConfig",
    "LatestSlot",
    "StageStats",
    "FrameOutput",
    "PickingCore",
    "stamp_seconds",
    "frame_from_messages",
    "pipeline_process",
]

#: the topics of the RealSense ROS driver (``realsense2_camera`` with ``align_depth:=true``).
REALSENSE_TOPICS = {
    "color_topic": "/camera/color/image_raw",
    "depth_topic": "/camera/aligned_depth_to_color/image_raw",
    "info_topic": "/camera/color/camera_info",
}
#: largest colour-depth stamp difference of a synchronised pair, seconds. Below half the frame
#: period of 30 fps (16.7 ms), so a colour image never pairs with the neighbour of its depth
#: image; the RealSense driver's aligned depth carries (nearly) the colour stamp.
DEFAULT_SLOP_S = 0.010

T = TypeVar("T")


@dataclasses.dataclass
class NodeConfig:
    """What the node subscribes to and how it behaves in time.

    Attributes:
        color_topic, depth_topic, info_topic: input topics (defaults: :data:`REALSENSE_TOPICS`).
        slop_s: approximate-time synchronisation slop, seconds (:data:`DEFAULT_SLOP_S`).
        sync_queue_size: messages per topic the synchroniser keeps while looking for a partner.
        depth_scale: metres per unit of integer (16UC1) depth; 32FC1 depth is metres.
        stall_timeout_s: no synchronised pair for this long after frames flowed: "camera stopped".
        info_log_period_s: how often "waiting for CameraInfo" is repeated while it is missing.
        overlay: publish the overlay image (drawn only while someone subscribes).
        overlay_panel: the overlay with its side panel (legend and one row per apple), else plain.
        output_ns: namespace of the output topics (``"~"``: the node's private namespace).
        diagnostics_period_s: how often diagnostics are published.
        latency_window: frames over which latency statistics are taken.
    """

    color_topic: str = REALSENSE_TOPICS["color_topic"]
    depth_topic: str = REALSENSE_TOPICS["depth_topic"]
    info_topic: str = REALSENSE_TOPICS["info_topic"]
    slop_s: float = DEFAULT_SLOP_S
    sync_queue_size: int = 10
    depth_scale: float = 0.001
    stall_timeout_s: float = 2.0
    info_log_period_s: float = 5.0
    overlay: bool = True
    overlay_panel: bool = True
    output_ns: str = "~"
    diagnostics_period_s: float = 1.0
    latency_window: int = 100

    def __post_init__(self) -> None:
        for name in ("color_topic", "depth_topic", "info_topic"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value.strip():
                raise ConfigError(f"{name} must be a topic name, got {value!r}", name)
        positive = {"slop_s": self.slop_s, "depth_scale": self.depth_scale, "stall_timeout_s": self.stall_timeout_s,
                    "info_log_period_s": self.info_log_period_s, "diagnostics_period_s": self.diagnostics_period_s}
        for name, value in positive.items():
            if not isinstance(value, (int, float)) or not np.isfinite(value) or value <= 0:
                raise ConfigError(f"{name} must be a positive number, got {value!r}", name)
        for name in ("sync_queue_size", "latency_window"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"{name} must be a whole number >= 1, got {value!r}", name)
        if len({self.color_topic, self.depth_topic, self.info_topic}) != 3:
            raise ConfigError("colour, depth and camera_info topics must differ "
                              f"({self.color_topic}, {self.depth_topic}, {self.info_topic})", "topics")


class LatestSlot(Generic[T]):
    """A one-item, keep-newest buffer between a producer (the synchroniser) and a consumer.

    :meth:`put` never blocks: an item not yet taken is replaced and counted in :attr:`dropped`.
    :meth:`get` waits for an item (or :meth:`close`, or the timeout).
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: Optional[T] = None
        self._full = False
        self._closed = False
        self.dropped = 0
        self.put_count = 0

    def put(self, item: T) -> bool:
        """Store ``item``; True when it replaced one that was never taken (a dropped frame)."""
        with self._cond:
            if self._closed:
                return False
            replaced = self._full
            self.dropped += int(replaced)
            self.put_count += 1
            self._item, self._full = item, True
            self._cond.notify()
            return replaced

    def get(self, timeout: Optional[float] = None) -> Optional[T]:
        """The newest item (and the slot is empty again), or None after ``timeout`` s or on close."""
        with self._cond:
            if not self._full and not self._closed:
                self._cond.wait(timeout)
            if not self._full:
                return None
            item, self._item, self._full = self._item, None, False
            return item

    def close(self) -> None:
        """Wake the consumer; later :meth:`put` calls are ignored."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed

    def __len__(self) -> int:
        return int(self._full)


class StageStats:
    """Rolling per-stage durations in ms: mean, median and max over the last ``window`` frames."""

    def __init__(self, window: int = 100):
        self.window = int(window)
        self._values: Dict[str, Deque[float]] = {}
        self._lock = threading.Lock()

    def add(self, stage: str, ms: float) -> None:
        with self._lock:
            self._values.setdefault(stage, deque(maxlen=self.window)).append(float(ms))

    def add_all(self, timings_ms: Dict[str, float]) -> None:
        for stage, ms in timings_ms.items():
            self.add(stage, ms)

    def summary(self) -> Dict[str, Dict[str, float]]:
        """``{stage: {"mean", "p50", "max", "last", "count"}}`` in ms."""
        with self._lock:
            items = {k: np.asarray(v, float) for k, v in self._values.items() if v}
        return {k: {"mean": float(v.mean()), "p50": float(np.median(v)), "max": float(v.max()),
                    "last": float(v[-1]), "count": int(v.size)} for k, v in items.items()}


@dataclasses.dataclass
class FrameOutput:
    """One processed frame, handed to the adapter's ``publish``.

    ``header`` is the input colour message's header (frame id and stamp for every output);
    ``timings_ms`` holds the stages so far (``wait``: in the slot, ``decode``, and the record's
    ``preprocess`` / ``model`` / ``postprocess`` / ``localize``); ``publish`` adds its own stages
    to it (e.g. ``overlay``, ``publish``), which the core then records.
    """

    header: Any
    frame: RGBDFrame
    data: Dict[str, Any]
    apples: List[Any]
    masks: np.ndarray
    arrival: float
    timings_ms: Dict[str, float]


@dataclasses.dataclass
class _Pending:
    color: Any
    depth: Any
    arrival: float


def stamp_seconds(stamp: Any) -> float:
    """A ROS 1 (``secs``/``nsecs``) or ROS 2 (``sec``/``nanosec``) stamp in seconds."""
    if hasattr(stamp, "secs"):
        return int(stamp.secs) + 1e-9 * int(stamp.nsecs)
    return int(stamp.sec) + 1e-9 * int(stamp.nanosec)


def frame_from_messages(color_msg: Any, depth_msg: Any, intrinsics: Any, depth_scale: float,
                        color_topic: str = "colour", depth_topic: str = "depth",
                        info_topic: str = "camera_info") -> RGBDFrame:
    """A colour ``sensor_msgs/Image`` + aligned depth ``Image`` + intrinsics -> :class:`RGBDFrame`.

    Colour: rgb8, bgr8, rgba8, bgra8, mono8; depth: 16UC1 / mono16 (``depth_scale`` m per unit)
    or 32FC1 metres (the decoders of :mod:`pomona.sources.rosbag`, shared with bag reading).
    ``frame_id`` and ``timestamp`` come from the colour header.

    Raises:
        SizeMismatchError: depth or intrinsics of another size than colour (naming the topics).
        ImageReadError, DepthError: an encoding that cannot be read.
    """
    from pomona.sources.rosbag import decode_color, decode_depth

    rgb = decode_color(color_msg, source=color_topic)
    depth = decode_depth(depth_msg, depth_scale, source=depth_topic)
    if depth.shape != rgb.shape[:2]:
        raise SizeMismatchError(
            f"depth is {depth.shape[1]}x{depth.shape[0]} but colour ({color_topic}) is {rgb.shape[1]}x{rgb.shape[0]}; "
            "subscribe to depth aligned to colour (realsense2_camera with align_depth:=true publishes "
            "/camera/aligned_depth_to_color/image_raw)", depth_topic)
    if intrinsics.size != (rgb.shape[1], rgb.shape[0]):
        w, h = intrinsics.size
        raise SizeMismatchError(f"CameraInfo is for {w}x{h} but colour ({color_topic}) is "
                                f"{rgb.shape[1]}x{rgb.shape[0]}", info_topic)
    header = color_msg.header
    return RGBDFrame(rgb, depth, intrinsics, frame_id=str(header.frame_id), timestamp=stamp_seconds(header.stamp))


def pipeline_process(masks: Any, localize_config: Any = None) -> Callable[[RGBDFrame], Any]:
    """The per-frame function of the one frame pipeline: :meth:`pomona.pipeline.Pipeline.process`
    over the mask source ``masks`` (a :class:`~pomona.pipeline.Predictor`, or anything with
    ``name`` and ``masks_of(item)``), so the node's records are those of ``pomona predict``."""
    from pomona.pipeline import Pipeline

    return Pipeline(masks, localize_config).process


class PickingCore:
    """Synchronised frames -> the per-frame function -> ``publish``, newest frame first, never queueing.

    Args:
        process: ``frame -> result`` with ``.data`` / ``.apples`` / ``.masks`` (see the module docstring).
        publish: ``publish(FrameOutput)``, called in the worker thread; it may add stages to
            ``output.timings_ms``.
        config: the :class:`NodeConfig`.
        log: a :class:`logging.Logger`-like object (``info`` / ``warning`` / ``error``); the ROS
            adapter passes the ROS logger.
        clock: monotonic seconds (arrival and delay times).
        stamp_clock: seconds on the clock of the message stamps (ROS time), for the age of a
            frame when it is published.
    """

    def __init__(self, process: Callable[[RGBDFrame], Any], publish: Callable[[FrameOutput], None],
                 config: Optional[NodeConfig] = None, log: Any = None,
                 clock: Callable[[], float] = time.monotonic, stamp_clock: Callable[[], float] = time.time):
        self.process = process
        self.publish = publish
        self.config = config or NodeConfig()
        self.log = log or logging.getLogger("pomona.ros")
        self.clock = clock
        self.stamp_clock = stamp_clock
        self.slot: LatestSlot[_Pending] = LatestSlot()
        self.stages = StageStats(self.config.latency_window)
        self.counts: Dict[str, int] = {"color": 0, "depth": 0, "camera_info": 0, "synchronised": 0, "processed": 0,
                                       "published": 0, "errors": 0, "stalls": 0, "resumed": 0, "stamp_jumps_back": 0}
        self.skipped: Dict[str, int] = {}
        self.intrinsics: Any = None
        self._info_key: Any = None
        self._said: Set[Any] = set()
        self._lock = threading.Lock()
        self._thread: Optional[threading.Thread] = None
        self._started = clock()
        self._last_arrival: Dict[str, Optional[float]] = {"color": None, "depth": None, "pair": None}
        self._last_stamp: Optional[float] = None
        self._stalled = False
        self._said_waiting_first = False
        self._last_info_wait_log: Optional[float] = None
        self._output_times: Deque[float] = deque(maxlen=self.config.latency_window + 1)
        self.last_problem: Optional[str] = None

    # ------------------------------------------------------------------ callbacks (adapter threads)
    def on_color(self, msg: Any = None) -> None:
        self._count("color")

    def on_depth(self, msg: Any = None) -> None:
        self._count("depth")

    def on_camera_info(self, msg: Any) -> None:
        """Keep the intrinsics of the newest valid CameraInfo (parsed again only when it changes)."""
        from pomona.camera import Intrinsics

        self._count("camera_info")
        key = (tuple(getattr(msg, "K", getattr(msg, "k", ())) or ()), tuple(getattr(msg, "D", getattr(msg, "d", ())) or ()),
               getattr(msg, "distortion_model", None), getattr(msg, "width", None), getattr(msg, "height", None))
        if key == self._info_key:
            return
        try:
            intrinsics = Intrinsics.from_camera_info(msg, source=self.config.info_topic)
        except CameraError as exc:
            self._once(("bad_info", exc.problem), "error", f"{exc}; the node keeps waiting for a valid CameraInfo")
            return
        first = self.intrinsics is None
        self.intrinsics, self._info_key = intrinsics, key
        self.log.info(f"{'CameraInfo' if first else 'new CameraInfo'} from {self.config.info_topic}: "
                      f"{intrinsics.width}x{intrinsics.height}, fx {intrinsics.fx:.1f} fy {intrinsics.fy:.1f} "
                      f"cx {intrinsics.cx:.1f} cy {intrinsics.cy:.1f}, distortion {intrinsics.model}")

    def on_pair(self, color_msg: Any, depth_msg: Any) -> None:
        """A synchronised pair: into the one-item slot (replacing, and dropping, one not yet taken)."""
        now = self.clock()
        with self._lock:
            self.counts["synchronised"] += 1
            stamp = stamp_seconds(color_msg.header.stamp)
            if self._last_stamp is not None and stamp < self._last_stamp - self.config.slop_s:
                self.counts["stamp_jumps_back"] += 1
                self.log.warning(f"{self.config.color_topic}: the stamp jumped back by {self._last_stamp - stamp:.3f} s "
                                 "(camera restarted or a bag looped); carrying on with the new stamps")
            self._last_stamp = stamp
            if self._stalled:
                self._stalled = False
                self.counts["resumed"] += 1
                gap = now - (self._last_arrival["pair"] or now)
                self.log.info(f"frames are back on {self.config.color_topic} after {gap:.1f} s")
            self._last_arrival["pair"] = now
        self.slot.put(_Pending(color_msg, depth_msg, now))

    # ------------------------------------------------------------------ worker
    def start(self) -> None:
        """Start the worker thread (idempotent)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._work, name="pomona-ros-worker", daemon=True)
            self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        """Stop taking frames; the frame being processed is finished and published first."""
        self.slot.close()
        if self._thread is not None:
            self._thread.join(timeout)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _work(self) -> None:
        poll = min(0.25, self.config.stall_timeout_s / 4)
        while not self.slot.closed:
            pending = self.slot.get(timeout=poll)
            if pending is None:
                self.check_stall()
                continue
            self.handle(pending.color, pending.depth, pending.arrival)
            self.check_stall()

    def handle(self, color_msg: Any, depth_msg: Any, arrival: Optional[float] = None) -> Optional[FrameOutput]:
        """Decode, process and publish one pair now (the worker's step; callable directly in tests).

        Returns the :class:`FrameOutput` published, or None when the pair was skipped (the reason
        is counted in :attr:`skipped` and said in the log).
        """
        arrival = self.clock() if arrival is None else arrival
        start = self.clock()
        timings = {"wait": 1e3 * (start - arrival)}
        if self.intrinsics is None:
            self._skip("no_camera_info")
            self._say_waiting_for_info(start)
            return None
        cfg = self.config
        try:
            frame = frame_from_messages(color_msg, depth_msg, self.intrinsics, cfg.depth_scale,
                                        cfg.color_topic, cfg.depth_topic, cfg.info_topic)
        except SizeMismatchError as exc:
            self._skip("size_mismatch")
            self._once(("size", exc.problem), "error", f"{exc}; skipping such frames")
            return None
        except DataError as exc:
            self._skip("bad_message")
            self._once(("decode", exc.problem), "error", f"{exc}; skipping such frames")
            return None
        decoded = self.clock()
        timings["decode"] = 1e3 * (decoded - start)
        try:
            result = self.process(frame)
        except PomonaError as exc:
            self._skip("error")
            self.counts["errors"] += 1
            self._once(("process", str(exc)), "error", f"frame at t={frame.timestamp:.6f}: {exc}")
            return None
        except Exception as exc:  # a bug must not stop a robot's node; it is logged with its traceback
            self._skip("error")
            self.counts["errors"] += 1
            self._once(("crash", type(exc).__name__, str(exc)), "error",
                       f"frame at t={frame.timestamp:.6f}: unexpected {type(exc).__name__}: {exc}\n"
                       + traceback.format_exc())
            return None
        self.counts["processed"] += 1
        for stage, ms in (result.data.get("timings_ms") or {}).items():
            timings[stage] = float(ms)
        output = FrameOutput(color_msg.header, frame, result.data, list(result.apples), result.masks, arrival, timings)
        try:
            self.publish(output)
        except Exception as exc:  # e.g. the node shutting down under us
            self.counts["errors"] += 1
            self._once(("publish", type(exc).__name__, str(exc)), "error", f"cannot publish: {exc}")
            return None
        done = self.clock()
        self.counts["published"] += 1
        output.timings_ms["delay"] = 1e3 * (done - arrival)
        if frame.timestamp is not None:
            output.timings_ms["stamp_age"] = 1e3 * (self.stamp_clock() - frame.timestamp)
        self.stages.add_all(output.timings_ms)
        self._output_times.append(done)
        return output

    # ------------------------------------------------------------------ health
    def check_stall(self, now: Optional[float] = None) -> None:
        """Say (once per episode) that frames stopped coming, naming the silent topic."""
        now = self.clock() if now is None else now
        timeout = self.config.stall_timeout_s
        cfg = self.config
        with self._lock:
            last_pair = self._last_arrival["pair"]
            if last_pair is None:
                if not self._said_waiting_first and now - self._started > timeout:
                    self._said_waiting_first = True
                    self.log.warning(f"no synchronised frame after {now - self._started:.1f} s: "
                                     f"{self._silence(now)}")
                return
            if self._stalled or now - last_pair <= timeout:
                return
            self._stalled = True
            self.counts["stalls"] += 1
        self.log.warning(f"no synchronised frame for {now - last_pair:.1f} s (camera stopped?): {self._silence(now)}; "
                         f"waiting for {cfg.color_topic} to come back")

    def _silence(self, now: float) -> str:
        cfg = self.config

        def ago(role: str, topic: str) -> str:
            when = self._last_arrival[role]
            return f"nothing on {topic}" if when is None else f"last message on {topic} {now - when:.1f} s ago"

        parts = [ago("color", cfg.color_topic), ago("depth", cfg.depth_topic)]
        recent = [r for r in ("color", "depth") if self._last_arrival[r] is not None
                  and now - self._last_arrival[r] < cfg.stall_timeout_s]
        text = ", ".join(parts)
        if len(recent) == 2:
            text += (f"; both arrive but no colour-depth pair is within the slop of {1e3 * cfg.slop_s:g} ms "
                     "(raise slop, or check that depth is aligned to colour)")
        elif self.counts["color"] == 0 and self.counts["depth"] == 0:
            text += " (check the topic names with `rostopic list`)"
        return text

    def _say_waiting_for_info(self, now: float) -> None:
        period = self.config.info_log_period_s
        if self._last_info_wait_log is None or now - self._last_info_wait_log >= period:
            self._last_info_wait_log = now
            got = self.counts["camera_info"]
            why = "" if got == 0 else f" ({got} message(s) received, none valid)"
            self.last_problem = f"waiting for CameraInfo on {self.config.info_topic}"
            self.log.warning(f"no valid CameraInfo on {self.config.info_topic} yet{why}: frames are skipped until it "
                             f"arrives ({self.skipped.get('no_camera_info', 0)} so far); is the camera driver "
                             "publishing it (`rostopic echo -n 1 " + self.config.info_topic + "`)?")

    def snapshot(self) -> Dict[str, Any]:
        """Counters, skip reasons, per-stage latency (ms) and throughput: the node's diagnostics.

        ``dropped`` counts synchronised pairs replaced while the model was busy; ``stages``
        holds ``wait`` (in the slot), ``decode``, the record's model and localize stages, the
        adapter's publishing stages, ``delay`` (pair arrival -> published) and ``stamp_age``
        (header stamp -> published, on the stamp clock).
        """
        times = list(self._output_times)
        fps = (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 and times[-1] > times[0] else 0.0
        state = "ok"
        if self._stalled:
            state = "stalled"
        elif self.intrinsics is None and self.skipped.get("no_camera_info"):
            state = "waiting for camera_info"
        elif self.counts["synchronised"] == 0 and self.counts["processed"] == 0:
            state = "waiting for frames"
        return {"state": state, **self.counts, "dropped": self.slot.dropped, "skipped": dict(self.skipped),
                "pending": len(self.slot), "fps": fps, "stages": self.stages.summary(), "last_problem": self.last_problem}

    # ------------------------------------------------------------------ helpers
    def _count(self, role: str) -> None:
        with self._lock:
            self.counts[role] += 1
            if role in self._last_arrival:
                self._last_arrival[role] = self.clock()

    def _skip(self, reason: str) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + 1

    def _once(self, key: Any, level: str, message: str) -> None:
        """Log ``message`` the first time ``key`` occurs (a bad stream says it once, not 30 times a second)."""
        self.last_problem = message.splitlines()[0]
        if key in self._said:
            return
        self._said.add(key)
        getattr(self.log, level)(message)
