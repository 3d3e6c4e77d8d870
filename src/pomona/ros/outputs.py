"""Picking records -> the node's output messages: poses, markers, the overlay image, the JSON string.

The geometry is decided here, once, in plain numbers (:func:`picking_poses`, :func:`apple_markers`);
the ``*_message`` builders only copy them into message objects. They take the message classes
as arguments, so the same builders serve ROS 1 (``rospy``/genpy classes) and ROS 2 (``rclpy``
classes): ``geometry_msgs``, ``visualization_msgs``, ``sensor_msgs/Image`` and ``std_msgs/String``
have the same fields in both.

Conventions (REP 103/105, the camera's optical frame: x right, y down, z forward; metres):

* a picking pose's position is the apple's ``picking_point`` (on the visible fruit surface); its
  orientation turns the pose's +x axis onto the apple's ``approach`` direction (the gripper's
  travel towards the fruit), with the smallest such rotation (roll about the approach axis is
  not defined by one RGB-D view; 0 here); RViz draws the pose arrow along +x, i.e. along the
  approach;
* the :class:`~geometry_msgs.msg.PoseArray` holds the pickable apples only, first to pick first
  (the record's ``picking_order``);
* markers: per apple with a 3D position a sphere at its ``fruit_centre`` (the picking point when
  there is no centre) with the fruit's diameter, coloured by reason as in the overlay's legend
  (:data:`REASON_RGBA`), and a text above it (``#<order>`` for a pickable apple, else the reason). Each array starts with a
  DELETEALL marker, so apples of the previous frame disappear.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from pomona.visualize.overlay import STYLES

__all__ = [
    "REASON_RGBA",
    "MARKER_NAMESPACES",
    "quaternion_from_direction",
    "picking_poses",
    "MarkerSpec",
    "apple_markers",
    "pose_array_message",
    "marker_array_message",
    "image_message",
    "json_text",
]

#: RGBA (0..1) of an apple's marker by its reason (None = pickable): the colours of the overlay's
#: legend (:data:`pomona.visualize.overlay.STYLES`, Okabe-Ito); the text marker names the reason
#: where two reasons share a colour.
REASON_RGBA: Dict[Optional[str], Tuple[float, float, float, float]] = {
    reason: (style.rgb[0] / 255.0, style.rgb[1] / 255.0, style.rgb[2] / 255.0, 0.8) for reason, style in STYLES.items()
}
UNKNOWN_REASON_RGBA = (1.0, 1.0, 0.0, 0.8)
MARKER_NAMESPACES = ("pomona_apples", "pomona_labels")
TEXT_HEIGHT_M = 0.025
DEFAULT_DIAMETER_M = 0.075  # pomona.localize.TYPICAL_DIAMETER_M, for an apple whose size is unknown

Vec3 = Tuple[float, float, float]
Quat = Tuple[float, float, float, float]


def quaternion_from_direction(direction: Sequence[float]) -> Quat:
    """``(x, y, z, w)`` of the smallest rotation taking +x onto ``direction`` (any length > 0).

    Opposite to +x the rotation is half a turn about +z. Raises ValueError for a zero or
    non-finite direction.
    """
    d = np.asarray(direction, float).reshape(3)
    norm = float(np.linalg.norm(d))
    if not np.isfinite(norm) or norm == 0.0:
        raise ValueError(f"direction must be a finite non-zero vector, got {d.tolist()}")
    d = d / norm
    w = 1.0 + d[0]  # 1 + cos(angle between +x and d)
    if w < 1e-9:
        return (0.0, 0.0, 1.0, 0.0)
    q = np.array([0.0, -d[2], d[1], w])  # (+x cross d, 1 + +x . d), then normalised
    q /= np.linalg.norm(q)
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def picking_poses(record: Dict[str, Any]) -> List[Tuple[Vec3, Quat]]:
    """``[(position, orientation)]`` of the pickable apples of a ``pomona.picking/1`` record, in
    picking order (see the module docstring). An apple without an approach faces along +z."""
    apples = {a["index"]: a for a in record.get("apples", [])}
    out = []
    for index in record.get("picking_order", []):
        apple = apples[index]
        if not apple.get("pickable") or apple.get("picking_point") is None:
            continue
        point = tuple(float(c) for c in apple["picking_point"])
        approach = apple.get("approach") or (0.0, 0.0, 1.0)
        out.append((point, quaternion_from_direction(approach)))
    return out


@dataclasses.dataclass
class MarkerSpec:
    """One RViz marker in plain numbers: ``kind`` ``"sphere"`` or ``"text"``."""

    kind: str
    ns: str
    id: int
    position: Vec3
    scale: Vec3
    rgba: Tuple[float, float, float, float]
    text: str = ""


def apple_markers(record: Dict[str, Any]) -> List[MarkerSpec]:
    """A sphere (fruit size, colour by reason) and a text (order or reason) per apple with a 3D
    position, in apple order; marker ids are the apple indices."""
    out: List[MarkerSpec] = []
    for apple in record.get("apples", []):
        centre = apple.get("fruit_centre") or apple.get("picking_point")
        if centre is None:
            continue
        centre = tuple(float(c) for c in centre)
        diameter = float(apple.get("diameter_m") or DEFAULT_DIAMETER_M)
        reason = apple.get("reason")
        rgba = REASON_RGBA.get(reason, UNKNOWN_REASON_RGBA)
        index = int(apple["index"])
        out.append(MarkerSpec("sphere", MARKER_NAMESPACES[0], index, centre, (diameter,) * 3, rgba))
        text = f"#{apple['order']}" if apple.get("pickable") and apple.get("order") is not None else (reason or "")
        above = (centre[0], centre[1] - diameter / 2 - TEXT_HEIGHT_M, centre[2])  # optical frame: y points down
        out.append(MarkerSpec("text", MARKER_NAMESPACES[1], index, above, (0.0, 0.0, TEXT_HEIGHT_M),
                              (1.0, 1.0, 1.0, 1.0), text))
    return out


def pose_array_message(record: Dict[str, Any], header: Any, PoseArray: Any, Pose: Any) -> Any:
    """A ``geometry_msgs/PoseArray`` of :func:`picking_poses` with the input's ``header``."""
    msg = PoseArray()
    msg.header = header
    for (x, y, z), (qx, qy, qz, qw) in picking_poses(record):
        pose = Pose()
        pose.position.x, pose.position.y, pose.position.z = x, y, z
        pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = qx, qy, qz, qw
        msg.poses.append(pose)
    return msg


def marker_array_message(record: Dict[str, Any], header: Any, MarkerArray: Any, Marker: Any) -> Any:
    """A ``visualization_msgs/MarkerArray``: DELETEALL, then :func:`apple_markers` with ``header``."""
    msg = MarkerArray()
    clear = Marker()
    clear.header = header
    clear.action = Marker.DELETEALL
    msg.markers.append(clear)
    kinds = {"sphere": Marker.SPHERE, "text": Marker.TEXT_VIEW_FACING}
    for spec in apple_markers(record):
        marker = Marker()
        marker.header = header
        marker.ns, marker.id, marker.type, marker.action = spec.ns, spec.id, kinds[spec.kind], Marker.ADD
        marker.pose.position.x, marker.pose.position.y, marker.pose.position.z = spec.position
        marker.pose.orientation.w = 1.0
        marker.scale.x, marker.scale.y, marker.scale.z = spec.scale
        marker.color.r, marker.color.g, marker.color.b, marker.color.a = spec.rgba
        marker.text = spec.text
        msg.markers.append(marker)
    return msg


def image_message(rgb: np.ndarray, header: Any, Image: Any) -> Any:
    """A ``sensor_msgs/Image`` (rgb8) of ``uint8[H, W, 3]`` RGB with ``header``."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    msg = Image()
    msg.header = header
    msg.height, msg.width = int(rgb.shape[0]), int(rgb.shape[1])
    msg.encoding = "rgb8"
    msg.is_bigendian = 0
    msg.step = 3 * msg.width
    msg.data = rgb.tobytes()
    return msg


def json_text(record: Dict[str, Any]) -> str:
    """The record as compact JSON (the payload of one ``std_msgs/String``)."""
    return json.dumps(record, separators=(",", ":"), default=_plain)


def _plain(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")
