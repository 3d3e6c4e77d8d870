"""Publish RGB-D frames as the RealSense ROS driver would: try the node without a camera.

``python -m pomona.ros.replay INPUT... [--rate HZ] [--loop]`` reads colour + depth frames (frame
folders, annotated datasets such as ``pomona synth`` output, single images with ``--depth``; see
:func:`pomona.pipeline.iter_input_frames`) and publishes each as ``rgb8`` colour, ``16UC1``
millimetre depth aligned to colour and a ``CameraInfo``, all three with one stamp (the ROS time
of publishing) and one frame id, on the driver's topics. Every published frame is reported as
one JSON line on stdout (``index``, ``secs``, ``nsecs``, ``source``), so a test or a benchmark
knows which stamp carried which frame.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from typing import Any, Callable, Dict, Iterable, Optional

import numpy as np

from pomona.data.frame import RGBDFrame
from pomona.errors import CameraError, ConfigError, PomonaError
from pomona.ros.core import REALSENSE_TOPICS

__all__ = ["camera_info_message", "depth_message", "FramePublisher", "main"]

#: distortion models as ROS names them (CameraInfo.distortion_model)
ROS_DISTORTION = {"none": "plumb_bob", "brown_conrady": "plumb_bob"}
DEFAULT_FRAME_ID = "camera_color_optical_frame"


def camera_info_message(intrinsics: Any, header: Any, CameraInfo: Any) -> Any:
    """A ``sensor_msgs/CameraInfo`` of :class:`~pomona.camera.Intrinsics` (ROS 1 field names)."""
    if intrinsics.model not in ROS_DISTORTION:
        raise CameraError(f"distortion model {intrinsics.model!r} has no CameraInfo equivalent "
                          "(plumb_bob is OpenCV's brown_conrady)", "intrinsics")
    msg = CameraInfo()
    msg.header = header
    msg.width, msg.height = int(intrinsics.width), int(intrinsics.height)
    msg.distortion_model = ROS_DISTORTION[intrinsics.model]
    msg.D = [float(c) for c in intrinsics.coeffs]
    fx, fy, cx, cy = (float(v) for v in (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy))
    msg.K = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
    msg.R = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    msg.P = [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    return msg


def depth_message(depth_m: np.ndarray, header: Any, Image: Any) -> Any:
    """A ``16UC1`` millimetre ``sensor_msgs/Image`` (the RealSense driver's encoding) of metres."""
    mm = np.clip(np.round(np.asarray(depth_m, np.float64) * 1000.0), 0, 65535).astype("<u2")
    msg = Image()
    msg.header = header
    msg.height, msg.width = int(mm.shape[0]), int(mm.shape[1])
    msg.encoding = "16UC1"
    msg.is_bigendian = 0
    msg.step = 2 * msg.width
    msg.data = mm.tobytes()
    return msg


class FramePublisher:
    """Publishers of the three driver topics on an initialised rospy node.

    ``publish(frame)`` sends colour, depth (when ``frame.depth`` is not None) and CameraInfo
    (unless ``info=False``) with one header and returns it.
    """

    def __init__(self, ros: Any, topics: Optional[Dict[str, str]] = None, frame_id: str = DEFAULT_FRAME_ID,
                 info: bool = True):
        self.ros = ros
        topics = {**REALSENSE_TOPICS, **(topics or {})}
        rospy = ros.rospy
        self.frame_id = frame_id
        self.info = info
        self.color = rospy.Publisher(topics["color_topic"], ros.Image, queue_size=10)
        self.depth = rospy.Publisher(topics["depth_topic"], ros.Image, queue_size=10)
        self.camera_info = rospy.Publisher(topics["info_topic"], ros.CameraInfo, queue_size=10)

    def wait_for_subscribers(self, timeout: float, stop: Optional[threading.Event] = None) -> bool:
        """Wait until colour, depth (and CameraInfo, when published) each have a subscriber, so
        the first frames are not lost."""
        end = time.monotonic() + timeout
        publishers = [self.color, self.depth] + ([self.camera_info] if self.info else [])
        while time.monotonic() < end and not (stop is not None and stop.is_set()):
            if all(pub.get_num_connections() > 0 for pub in publishers):
                return True
            time.sleep(0.05)
        return False

    def publish_info(self, intrinsics: Any, stamp: Any = None) -> Any:
        """A CameraInfo alone (e.g. before the first frame, so that no frame waits for it)."""
        header = self.ros.Header()
        header.stamp = stamp if stamp is not None else self.ros.rospy.Time.now()
        header.frame_id = self.frame_id
        self.camera_info.publish(camera_info_message(intrinsics, header, self.ros.CameraInfo))
        return header

    def publish(self, frame: RGBDFrame, stamp: Any = None) -> Any:
        from pomona.ros.outputs import image_message

        r = self.ros
        header = r.Header()
        header.stamp = stamp if stamp is not None else r.rospy.Time.now()
        header.frame_id = self.frame_id
        if self.info and frame.intrinsics is not None:
            self.camera_info.publish(camera_info_message(frame.intrinsics, header, r.CameraInfo))
        self.color.publish(image_message(frame.rgb, header, r.Image))
        if frame.depth is not None:
            self.depth.publish(depth_message(frame.depth, header, r.Image))
        return header

    def close(self) -> None:
        for pub in (self.color, self.depth, self.camera_info):
            pub.unregister()


def replay(frames: Iterable[RGBDFrame], publisher: FramePublisher, rate_hz: float,
           stop: Optional[threading.Event] = None,
           on_published: Optional[Callable[[int, RGBDFrame, Any], None]] = None) -> int:
    """Publish ``frames`` at ``rate_hz`` (0: as fast as possible); returns how many went out."""
    period = 1.0 / rate_hz if rate_hz > 0 else 0.0
    count = 0
    next_time = time.monotonic()
    for frame in frames:
        if stop is not None and stop.is_set():
            break
        delay = next_time - time.monotonic()
        if delay > 0 and (stop.wait(delay) if stop is not None else time.sleep(delay)):
            break
        header = publisher.publish(frame)
        if on_published is not None:
            on_published(count, frame, header)
        count += 1
        next_time += period
    return count


def main(argv: Optional[list] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pomona.ros.replay", description=__doc__.split("\n\n")[0])
    parser.add_argument("inputs", nargs="+", metavar="INPUT", help="frame folder(s), dataset(s) or colour image(s)")
    parser.add_argument("--depth", action="append", metavar="D", help="depth image for an image INPUT")
    parser.add_argument("--intrinsics", metavar="J", help="intrinsics JSON of the colour camera")
    parser.add_argument("--rate", type=float, default=10.0, help="frames per second (0: as fast as possible)")
    parser.add_argument("--loop", action="store_true", help="start again after the last frame")
    parser.add_argument("--count", type=int, default=None, help="stop after N frames")
    parser.add_argument("--frame-id", default=DEFAULT_FRAME_ID, help="header frame id")
    parser.add_argument("--no-info", action="store_true", help="publish no CameraInfo")
    parser.add_argument("--wait", type=float, default=10.0, help="seconds to wait for subscribers first")
    for key, topic in REALSENSE_TOPICS.items():
        parser.add_argument("--" + key.replace("_", "-"), default=topic, help=f"default {topic}")
    args, ros_args = parser.parse_known_args(argv)
    try:
        return _run(args, ros_args)
    except PomonaError as exc:
        print(f"pomona replay: error: {exc}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace, ros_args: list) -> int:
    from pomona.pipeline import iter_input_frames
    from pomona.ros.rospy_node import import_ros1, wait_for_master

    if args.rate < 0:
        raise ConfigError(f"--rate must be >= 0, got {args.rate}", "--rate")
    ros = import_ros1()
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    frames = [item.frame for item in iter_input_frames(args.inputs, args.depth, args.intrinsics)]
    if not wait_for_master(ros, stop):
        return 0
    ros.rospy.init_node("pomona_replay", argv=["pomona_replay", *ros_args], anonymous=True, disable_signals=True)
    topics = {k: getattr(args, k) for k in REALSENSE_TOPICS}
    publisher = FramePublisher(ros, topics, args.frame_id, info=not args.no_info)
    publisher.wait_for_subscribers(args.wait, stop)

    def report(index: int, frame: RGBDFrame, header: Any) -> None:
        print(json.dumps({"index": index, "secs": header.stamp.secs, "nsecs": header.stamp.nsecs,
                          "frame_id": frame.frame_id}), flush=True)

    def sequence():
        emitted = 0
        while True:
            for frame in frames:
                if args.count is not None and emitted >= args.count:
                    return
                emitted += 1
                yield frame
            if not args.loop:
                return

    try:
        replay(sequence(), publisher, args.rate, stop, report)
        time.sleep(0.2)  # let the last messages leave before the connections close
    finally:
        publisher.close()
        ros.rospy.signal_shutdown("replay done")
    return 0


if __name__ == "__main__":
    sys.exit(main())
