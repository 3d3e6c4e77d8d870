"""The ROS 1 (rospy) adapter of the picking node: subscriptions, synchronisation, publishers.

Inputs (defaults: the RealSense driver, :data:`~pomona.ros.core.REALSENSE_TOPICS`): colour and
aligned depth ``sensor_msgs/Image``, paired by header stamp with ``message_filters``'
``ApproximateTimeSynchronizer`` (slop :data:`~pomona.ros.core.DEFAULT_SLOP_S`), and the colour
``sensor_msgs/CameraInfo`` (subscribed apart: a camera that sends it once, or late, still works).
Outputs, in the output namespace (default ``~``, the node's own), each with the colour image's
frame id and stamp:

======================  ===============================  ==========================================
``~picking_poses``      ``geometry_msgs/PoseArray``      pickable apples, first to pick first;
                                                         orientation: +x along the approach
``~markers``            ``visualization_msgs/MarkerArray`` a sphere per apple (fruit size, colour by
                                                         reason) and a text (order or reason)
``~overlay``            ``sensor_msgs/Image`` (rgb8)     the overlay with its side panel (drawn
                                                         only while someone subscribes)
``~picking``            ``std_msgs/String``              the full ``pomona.picking/1`` record, JSON
``/diagnostics``        ``diagnostic_msgs/DiagnosticArray`` counters, drops, per-stage latency, delay
======================  ===============================  ==========================================

The ROS 1 Python packages of Debian (``python3-rospy`` ...) are built for the system Python;
:func:`import_ros1` finds them from a virtual environment too (appending their folder to the end
of ``sys.path``, so they never shadow the environment's numpy, OpenCV or torch). ``cv_bridge`` is
not used: images are decoded and encoded by pomona (Debian's ``cv_bridge`` is compiled against
numpy 1 and does not load beside numpy 2).
"""

from __future__ import annotations

import dataclasses
import os
import signal
import sys
import threading
import time
from typing import Any, Callable, Dict, List, Optional

from pomona.errors import ConfigError, SourceError
from pomona.ros.core import FrameOutput, NodeConfig, PickingCore
from pomona.ros.outputs import image_message, json_text, marker_array_message, pose_array_message

__all__ = ["DEBIAN_PACKAGES", "RosUnavailableError", "Ros1", "import_ros1", "RospyPickingNode", "run_node",
           "wait_for_master"]

#: what ``apt-get install`` needs on Debian 12 / Ubuntu for the node (and ``rosmaster`` to test it).
DEBIAN_PACKAGES = ("python3-rospy", "python3-rosmaster", "python3-message-filters", "python3-sensor-msgs",
                   "python3-geometry-msgs", "python3-visualization-msgs", "python3-diagnostic-msgs",
                   "python3-std-msgs")
#: where ROS 1 Python packages live when they are not on ``sys.path`` (Debian's packages, a
#: ROS Noetic install); ``POMONA_ROS_PYTHONPATH`` (``os.pathsep``-separated) replaces the list.
ROS_PYTHON_DIRS = ("/usr/lib/python3/dist-packages", "/opt/ros/noetic/lib/python3/dist-packages")
#: rospy's receive buffer per subscription; its 64 KiB default delays large images by seconds.
IMAGE_BUFFER_BYTES = 1 << 25
OUTPUT_TOPICS = {"poses": "picking_poses", "markers": "markers", "overlay": "overlay", "picking": "picking"}
DIAGNOSTICS_TOPIC = "/diagnostics"
DIAGNOSTICS_NAME = "pomona: picking node"


class RosUnavailableError(ConfigError):
    """The ROS 1 Python packages cannot be imported."""


@dataclasses.dataclass
class Ros1:
    """The imported ROS 1 modules and message classes (one place, so tests can skip on it)."""

    rospy: Any
    message_filters: Any
    Image: Any
    CameraInfo: Any
    Header: Any
    PoseArray: Any
    Pose: Any
    MarkerArray: Any
    Marker: Any
    String: Any
    DiagnosticArray: Any
    DiagnosticStatus: Any
    KeyValue: Any
    added_path: Optional[str] = None


def _import() -> Ros1:
    import message_filters
    import rospy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import Pose, PoseArray
    from sensor_msgs.msg import CameraInfo, Image
    from std_msgs.msg import Header, String
    from visualization_msgs.msg import Marker, MarkerArray

    return Ros1(rospy, message_filters, Image, CameraInfo, Header, PoseArray, Pose, MarkerArray, Marker, String,
                DiagnosticArray, DiagnosticStatus, KeyValue)


def import_ros1() -> Ros1:
    """Import rospy, message_filters and the message packages the node uses.

    When they are not importable, the first folder of ``POMONA_ROS_PYTHONPATH`` (or
    :data:`ROS_PYTHON_DIRS`) that holds ``rospy`` is appended to ``sys.path`` and the import is
    tried again; appended last, it cannot shadow a package the environment has itself.

    Raises:
        RosUnavailableError: naming the Debian packages to install.
    """
    try:
        return _import()
    except ImportError as exc:
        first_error = exc
    env = os.environ.get("POMONA_ROS_PYTHONPATH")
    candidates = env.split(os.pathsep) if env else list(ROS_PYTHON_DIRS)
    for folder in candidates:
        if folder and os.path.isdir(os.path.join(folder, "rospy")) and folder not in sys.path:
            sys.path.append(folder)
            try:
                ros = _import()
            except ImportError as exc:
                first_error = exc
                continue
            ros.added_path = folder
            return ros
    raise RosUnavailableError(
        f"the ROS 1 Python packages are not installed ({first_error}); on Debian 12 / Ubuntu: "
        f"sudo apt-get install {' '.join(DEBIAN_PACKAGES)} (or source a ROS Noetic setup.bash; "
        "POMONA_ROS_PYTHONPATH names other folders to look in)", "rospy")


class _RosLog:
    """The core's logger interface on rospy's logging (so messages reach /rosout and the console)."""

    def __init__(self, rospy: Any):
        self.info, self.warning, self.error = rospy.loginfo, rospy.logwarn, rospy.logerr


class RospyPickingNode:
    """The picking node on an initialised rospy node (``rospy.init_node`` already called).

    Args:
        process: the per-frame function (``frame -> result``, see :mod:`pomona.ros.core`).
        config: the :class:`~pomona.ros.core.NodeConfig`.
        ros: the :class:`Ros1` modules (default: :func:`import_ros1`).

    :meth:`start` starts the worker and the diagnostics timer; :meth:`close` stops them and
    unregisters every subscription and publisher (so several nodes can be made one after the
    other in a process, as the tests do).
    """

    def __init__(self, process: Callable[[Any], Any], config: Optional[NodeConfig] = None, ros: Optional[Ros1] = None):
        self.ros = ros or import_ros1()
        rospy = self.ros.rospy
        if not rospy.core.is_initialized():
            raise ConfigError("rospy.init_node() must be called before a RospyPickingNode is made (run_node does it)")
        self.config = cfg = config or NodeConfig()
        self.core = PickingCore(process, self._publish, cfg, log=_RosLog(rospy), stamp_clock=rospy.get_time)
        self.topics = {key: self._output_name(name) for key, name in OUTPUT_TOPICS.items()}
        r = self.ros
        self._pubs = {
            "poses": rospy.Publisher(self.topics["poses"], r.PoseArray, queue_size=10),
            "picking": rospy.Publisher(self.topics["picking"], r.String, queue_size=10),
            "markers": rospy.Publisher(self.topics["markers"], r.MarkerArray, queue_size=2),
            "overlay": rospy.Publisher(self.topics["overlay"], r.Image, queue_size=2),
            "diagnostics": rospy.Publisher(DIAGNOSTICS_TOPIC, r.DiagnosticArray, queue_size=2),
        }
        mf = r.message_filters
        self._color = mf.Subscriber(cfg.color_topic, r.Image, queue_size=cfg.sync_queue_size,
                                    buff_size=IMAGE_BUFFER_BYTES)
        self._depth = mf.Subscriber(cfg.depth_topic, r.Image, queue_size=cfg.sync_queue_size,
                                    buff_size=IMAGE_BUFFER_BYTES)
        self._color.registerCallback(self.core.on_color)
        self._depth.registerCallback(self.core.on_depth)
        self._sync = mf.ApproximateTimeSynchronizer([self._color, self._depth], cfg.sync_queue_size, cfg.slop_s)
        self._sync.registerCallback(self.core.on_pair)
        self._info = rospy.Subscriber(cfg.info_topic, r.CameraInfo, self.core.on_camera_info, queue_size=1)
        self._timer: Any = None
        self.node_name = rospy.get_name()

    def _output_name(self, name: str) -> str:
        ns = self.config.output_ns
        if ns in ("", "~"):
            return "~" + name
        return ns.rstrip("/") + "/" + name

    # ------------------------------------------------------------------ life cycle
    def start(self) -> "RospyPickingNode":
        self.core.start()
        rospy = self.ros.rospy
        self._timer = rospy.Timer(rospy.Duration(self.config.diagnostics_period_s), self._diagnostics)
        return self

    def close(self, timeout: float = 10.0) -> None:
        """Finish the frame in progress, publish final diagnostics, unregister everything."""
        if self._timer is not None:
            self._timer.shutdown()
            self._timer = None
        for sub in (self._color, self._depth):
            sub.sub.unregister()
        self._info.unregister()
        self.core.stop(timeout)
        try:
            self._diagnostics()
        except Exception:  # the master may already be gone
            pass
        for pub in self._pubs.values():
            pub.unregister()

    def __enter__(self) -> "RospyPickingNode":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def stats(self) -> Dict[str, Any]:
        """:meth:`~pomona.ros.core.PickingCore.snapshot`."""
        return self.core.snapshot()

    # ------------------------------------------------------------------ outputs (worker thread)
    def _header(self, source: Any) -> Any:
        header = self.ros.Header()
        header.stamp, header.frame_id = source.stamp, source.frame_id
        return header

    def _publish(self, out: FrameOutput) -> None:
        r = self.ros
        start = time.perf_counter()
        self._pubs["poses"].publish(pose_array_message(out.data, self._header(out.header), r.PoseArray, r.Pose))
        self._pubs["picking"].publish(r.String(data=json_text(out.data)))
        self._pubs["markers"].publish(marker_array_message(out.data, self._header(out.header), r.MarkerArray, r.Marker))
        tick = time.perf_counter()
        out.timings_ms["publish"] = 1e3 * (tick - start)
        overlay_ms = 0.0
        if self.config.overlay and self._pubs["overlay"].get_num_connections() > 0:
            from pomona.localize import resize_masks
            from pomona.visualize import draw_overlay

            frame = out.frame
            masks = resize_masks(out.masks, frame.height, frame.width) if len(out.masks) else None
            picture = draw_overlay(frame, out.apples, masks, panel=self.config.overlay_panel)
            self._pubs["overlay"].publish(image_message(picture, self._header(out.header), r.Image))
            overlay_ms = 1e3 * (time.perf_counter() - tick)
        out.timings_ms["overlay"] = overlay_ms

    def _diagnostics(self, event: Any = None) -> None:
        r = self.ros
        snap = self.core.snapshot()
        status = r.DiagnosticStatus()
        status.name = DIAGNOSTICS_NAME
        status.hardware_id = self.node_name
        status.level = status.OK if snap["state"] == "ok" else status.WARN
        status.message = snap["state"] if not snap["last_problem"] or snap["state"] == "ok" else \
            f"{snap['state']}: {snap['last_problem']}"[:500]
        values = {k: snap[k] for k in ("synchronised", "processed", "published", "dropped", "pending", "errors",
                                       "color", "depth", "camera_info", "stalls", "resumed", "stamp_jumps_back")}
        values["fps"] = round(snap["fps"], 2)
        values.update({f"skipped_{k}": v for k, v in sorted(snap["skipped"].items())})
        for stage, s in sorted(snap["stages"].items()):
            values[f"{stage}_ms_mean"] = round(s["mean"], 2)
            values[f"{stage}_ms_max"] = round(s["max"], 2)
        status.values = [r.KeyValue(key=str(k), value=str(v)) for k, v in values.items()]
        msg = r.DiagnosticArray()
        msg.header.stamp = r.rospy.Time.now()
        msg.status = [status]
        self._pubs["diagnostics"].publish(msg)


# ---------------------------------------------------------------------- the command-line node
def wait_for_master(ros: Ros1, stop: threading.Event, log_every_s: float = 10.0) -> bool:
    """Wait until the ROS master answers (True) or ``stop`` is set (False), saying so now and then."""
    import rosgraph

    uri = rosgraph.get_master_uri()
    said = None
    while not stop.is_set():
        if rosgraph.is_master_online(uri):
            return True
        now = time.monotonic()
        if said is None or now - said >= log_every_s:
            said = now
            print(f"pomona ros-node: waiting for the ROS master at {uri} (start roscore, or set ROS_MASTER_URI)",
                  file=sys.stderr, flush=True)
        stop.wait(0.5)
    return False


def run_node(build: Callable[[Callable[[str, Any], Any]], Any], ros_args: List[str], name: str = "pomona") -> Dict[str, Any]:
    """Run the node until SIGINT / SIGTERM or a ROS shutdown; returns the final statistics.

    ``build(get_param)`` is called once rospy is initialised, with ``get_param(name, default)``
    reading the node's private parameters; it returns ``(process, NodeConfig)`` (and may load
    a model, which takes seconds). ``ros_args`` are ROS remappings and ``_param:=value`` items
    (roslaunch adds ``__name:=`` and ``__log:=``). The worker finishes the frame in progress
    before the node unregisters and exits.
    """
    ros = import_ros1()
    rospy = ros.rospy
    stop = threading.Event()
    caught: List[int] = []

    def on_signal(signum: int, _frame: Any) -> None:
        caught.append(signum)
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    node: Optional[RospyPickingNode] = None
    try:
        if not wait_for_master(ros, stop):
            return {"state": "stopped before the master came up", "signal": caught[:1]}
        rospy.init_node(name, argv=[name, *ros_args], disable_signals=True)
        if ros.added_path:
            rospy.loginfo(f"ROS 1 Python packages from {ros.added_path} (appended to sys.path)")
        process, config = build(lambda key, default: rospy.get_param("~" + key, default))
        if stop.is_set():
            return {"state": "stopped while loading", "signal": caught[:1]}
        node = RospyPickingNode(process, config, ros).start()
        rospy.loginfo(f"pomona ros-node: {config.color_topic} + {config.depth_topic} (slop {1e3 * config.slop_s:g} ms) "
                      f"+ {config.info_topic} -> {', '.join(node.topics.values())}")
        while not stop.wait(0.2):
            if rospy.is_shutdown():
                break
    except (OSError, ConnectionError) as exc:
        raise SourceError(f"lost the ROS master ({exc})", "ROS_MASTER_URI") from None
    finally:
        stats: Dict[str, Any] = {}
        if node is not None:
            node.close()
            stats = node.stats()
            why = f"signal {caught[0]}" if caught else "ROS shutdown"
            rospy.loginfo(f"pomona ros-node: stopping on {why}: {stats['processed']} frame(s) processed, "
                          f"{stats['dropped']} dropped while busy, skipped {stats['skipped'] or 'none'}")
        if rospy.core.is_initialized():
            rospy.signal_shutdown("pomona ros-node stopped")
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    stats["signal"] = caught[:1]
    return stats
