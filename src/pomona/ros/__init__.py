"""pomona in a live ROS graph: RGB-D topics in, picking poses, markers, overlay and JSON out.

Two halves, so that a ROS 2 node is a thin adapter over the same core:

* :mod:`pomona.ros.core` (no ROS import): the keep-newest one-frame slot, the worker that turns
  a synchronised colour + depth pair into a frame, runs the per-frame function and hands the
  result to ``publish``, dropped-frame counting, per-stage latency and delay statistics, and
  the once-only log lines for what a user must fix (no CameraInfo, depth of another size, a
  camera that stopped); :mod:`pomona.ros.outputs` (no ROS import): poses, markers, images and
  JSON from a record, with builders that take the message classes; :mod:`pomona.ros.params`:
  the parameter table of the command line, ROS parameters and launch files.
* :mod:`pomona.ros.rospy_node`: the ROS 1 adapter (rospy, message_filters), tested against a
  real ``rosmaster``; :mod:`pomona.ros.replay` publishes frames as the RealSense driver would.

A ROS 2 adapter would subscribe with ``message_filters`` (rclpy has the same
``ApproximateTimeSynchronizer``), call the same :class:`~pomona.ros.core.PickingCore` callbacks,
build its messages with the same :mod:`pomona.ros.outputs` builders and pass ``rclpy``'s logger
and clock; it is not shipped because rclpy cannot be installed and tested here.

Run it with ``pomona ros-node`` or ``python -m pomona.ros`` (same arguments).
"""

from pomona.ros.core import (
    DEFAULT_SLOP_S,
    REALSENSE_TOPICS,
    FrameOutput,
    LatestSlot,
    NodeConfig,
    PickingCore,
    frame_from_messages,
    pipeline_process,
    stamp_seconds,
)

__all__ = [
    "DEFAULT_SLOP_S",
    "REALSENSE_TOPICS",
    "NodeConfig",
    "LatestSlot",
    "PickingCore",
    "FrameOutput",
    "frame_from_messages",
    "stamp_seconds",
    "pipeline_process",
]
