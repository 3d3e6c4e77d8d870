"""pomona.ros without ROS: the keep-newest slot, the worker's skips and logs, poses, markers, params, the CLI.

Messages are plain objects with the fields of ``sensor_msgs`` (built by pomona's own encoders), so
these run everywhere; tests/test_ros_node.py runs the same code against a real rosmaster.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
import types
from pathlib import Path

import numpy as np
import pytest

from pomona.data.frame import RGBDFrame
from pomona.errors import ConfigError, PomonaError
from pomona.localize import localize
from pomona.pipeline import FrameMasks
from pomona.ros.core import LatestSlot, NodeConfig, PickingCore, pipeline_process, stamp_seconds
from pomona.ros.outputs import (REASON_RGBA, apple_markers, marker_array_message, picking_poses,
                                pose_array_message, quaternion_from_direction)
from pomona.ros.params import PARAMS, resolve
from pomona.ros.replay import camera_info_message, depth_message

sys.path.insert(0, str(Path(__file__).parent))
from test_localize import ray_trace  # noqa: E402

from pomona.camera import Intrinsics  # noqa: E402

INTR = Intrinsics(320, 240, fx=305.0, fy=302.5, cx=159.0, cy=121.5)  # small frames: fast tests
SPHERES = [((0.05, -0.02, 0.60), 0.035), ((-0.12, 0.06, 0.85), 0.040), ((0.15, 0.10, 0.70), 0.038)]


# ---------------------------------------------------------------------------- message stand-ins
class Msg(types.SimpleNamespace):
    """Any message: attributes set by the encoders under test."""


class Stamp:
    def __init__(self, secs, nsecs):
        self.secs, self.nsecs = secs, nsecs


def header(t, frame_id="camera_color_optical_frame"):
    return Msg(stamp=Stamp(int(t), int(round((t - int(t)) * 1e9))), frame_id=frame_id)


def messages(frame: RGBDFrame, t: float, depth=None):
    from pomona.ros.outputs import image_message

    h = header(t)
    return (image_message(frame.rgb, h, Msg), depth_message(frame.depth if depth is None else depth, h, Msg),
            camera_info_message(frame.intrinsics, h, Msg))


def scene():
    depth, masks = ray_trace(INTR, SPHERES)
    depth = (np.round(depth * 1000) / 1000).astype(np.float32)  # what 16UC1 millimetres carry
    rgb = np.zeros((INTR.height, INTR.width, 3), np.uint8)
    for k, m in enumerate(masks):
        rgb[m] = (200, 30 + 40 * k, 30)
    return RGBDFrame(rgb, depth, INTR, frame_id="x"), masks


def wait_until(condition, timeout=30.0):
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


class FixedMasks:
    """A mask source (pomona.pipeline's protocol) that gives the same masks for every frame."""

    name = "masks:test"

    def __init__(self, masks):
        self.masks = masks

    def masks_of(self, item):
        return FrameMasks(self.masks, name=self.name)


def masks_process(masks):
    return pipeline_process(FixedMasks(masks))


class ListLog:
    def __init__(self):
        self.lines = []

    def info(self, m):
        self.lines.append(("info", m))

    def warning(self, m):
        self.lines.append(("warning", m))

    def error(self, m):
        self.lines.append(("error", m))

    def said(self, level, text):
        return [m for lv, m in self.lines if lv == level and text in m]


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def make_core(process, published, **config):
    log, clock = ListLog(), FakeClock()
    core = PickingCore(process, published.append, NodeConfig(**config), log=log, clock=clock,
                       stamp_clock=lambda: 0.0)
    return core, log, clock


# ---------------------------------------------------------------------------- the slot
def test_latest_slot_keeps_the_newest_and_counts_the_replaced():
    slot = LatestSlot()
    assert slot.get(timeout=0.01) is None
    assert [slot.put(i) for i in range(4)] == [False, True, True, True]
    assert slot.dropped == 3 and len(slot) == 1
    assert slot.get(timeout=0) == 3 and len(slot) == 0
    assert slot.put(4) is False and slot.dropped == 3  # a taken item is not a drop


def test_latest_slot_close_wakes_a_waiting_consumer():
    slot = LatestSlot()
    got = []
    consumer = threading.Thread(target=lambda: got.append(slot.get(timeout=30)))
    consumer.start()
    slot.close()
    consumer.join(5)
    assert not consumer.is_alive() and got == [None]
    assert slot.put(1) is False and slot.get(timeout=0) is None


# ---------------------------------------------------------------------------- poses and markers
def quat_to_matrix(q):
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@pytest.mark.parametrize("direction", [(0, 0, 1), (1, 0, 0), (-1, 0, 0), (0.1, -0.2, 0.97), (0, -3, 0),
                                       (-1, 1e-12, 0), (0.3, 0.4, -0.5)])
def test_quaternion_turns_x_onto_the_direction(direction):
    q = quaternion_from_direction(direction)
    assert np.linalg.norm(q) == pytest.approx(1.0)
    rot = quat_to_matrix(q)
    assert rot @ rot.T == pytest.approx(np.eye(3), abs=1e-12)
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    assert rot @ [1.0, 0.0, 0.0] == pytest.approx(d, abs=1e-9)


@pytest.mark.parametrize("bad", [(0, 0, 0), (np.nan, 0, 1)])
def test_quaternion_of_no_direction_is_refused(bad):
    with pytest.raises(ValueError, match="direction"):
        quaternion_from_direction(bad)


def test_poses_are_the_pickable_apples_in_picking_order():
    frame, masks = scene()
    result = masks_process(masks)(frame)
    apples = localize(masks, frame)
    pickable = sorted((a for a in apples if a.pickable), key=lambda a: a.order)
    assert len(pickable) >= 2 and len(pickable) < len(apples) + 1
    poses = picking_poses(result.data)
    assert [p for p, _ in poses] == [pytest.approx(a.picking_point) for a in pickable]
    for (_, q), a in zip(poses, pickable):
        assert quat_to_matrix(q) @ [1, 0, 0] == pytest.approx(np.asarray(a.approach), abs=1e-9)
    msg = pose_array_message(result.data, "H", lambda: Msg(poses=[]), lambda: Msg(position=Msg(), orientation=Msg()))
    assert msg.header == "H" and [(p.position.x, p.position.y, p.position.z) for p in msg.poses] == \
        [pytest.approx(a.picking_point) for a in pickable]


def test_poses_skip_apples_that_are_not_pickable():
    record = {"picking_order": [1], "apples": [
        {"index": 0, "pickable": False, "reason": "occluded", "picking_point": [0, 0, 1], "approach": [0, 0, 1]},
        {"index": 1, "pickable": True, "reason": None, "picking_point": [0.1, 0.2, 0.9], "approach": [0, 0, 1]}]}
    assert [p for p, _ in picking_poses(record)] == [(0.1, 0.2, 0.9)]
    assert picking_poses({"picking_order": [], "apples": []}) == []


def test_markers_have_fruit_size_reason_colour_and_text():
    record = {"apples": [
        {"index": 0, "pickable": True, "reason": None, "order": 0, "fruit_centre": [0.0, 0.0, 0.6],
         "picking_point": [0.0, 0.0, 0.56], "diameter_m": 0.08},
        {"index": 1, "pickable": False, "reason": "occluded", "order": None, "fruit_centre": [0.1, 0.0, 0.7],
         "picking_point": [0.1, 0.0, 0.66], "diameter_m": 0.07},
        {"index": 2, "pickable": False, "reason": "no_valid_depth", "order": None, "fruit_centre": None,
         "picking_point": None, "diameter_m": None}]}
    specs = apple_markers(record)
    spheres = [s for s in specs if s.kind == "sphere"]
    texts = [s for s in specs if s.kind == "text"]
    assert [s.id for s in spheres] == [0, 1] and [s.id for s in texts] == [0, 1]  # no 3D, no marker
    assert spheres[0].scale == (0.08,) * 3 and spheres[0].position == (0.0, 0.0, 0.6)
    assert spheres[0].rgba == REASON_RGBA[None] and spheres[1].rgba == REASON_RGBA["occluded"]
    assert spheres[0].rgba != spheres[1].rgba
    from pomona.localize import REASONS

    assert set(REASON_RGBA) == {None, *REASONS}  # every reason has the colour of its overlay legend entry
    assert [t.text for t in texts] == ["#0", "occluded"]
    assert texts[0].position[1] < spheres[0].position[1]  # above: the optical frame's y points down

    class Marker(Msg):
        DELETEALL, SPHERE, TEXT_VIEW_FACING, ADD = 3, 2, 9, 0

        def __init__(self):
            super().__init__(pose=Msg(position=Msg(), orientation=Msg()), scale=Msg(), color=Msg(), text="")

    msg = marker_array_message(record, "H", lambda: Msg(markers=[]), Marker)
    assert msg.markers[0].action == Marker.DELETEALL  # apples of the last frame disappear
    assert [m.type for m in msg.markers[1:]] == [Marker.SPHERE, Marker.TEXT_VIEW_FACING] * 2
    assert msg.markers[1].scale.x == 0.08 and msg.markers[2].text == "#0"


# ---------------------------------------------------------------------------- the worker
def test_frames_carry_stamp_and_frame_id_and_equal_offline_localization():
    frame, masks = scene()
    seen, published = [], []
    core, log, _ = make_core(lambda f: (seen.append(f), masks_process(masks)(f))[1], published)
    color, depth, info = messages(frame, 1234.5)
    core.on_camera_info(info)
    out = core.handle(color, depth)
    assert out is published[0] and out.header is color.header
    got = seen[0]
    assert got.frame_id == "camera_color_optical_frame" and got.timestamp == pytest.approx(1234.5)
    assert np.array_equal(got.rgb, frame.rgb) and np.allclose(got.depth, frame.depth, atol=1e-6)
    want = localize(masks, frame)
    assert [a["picking_point"] for a in out.data["apples"]] == \
        [None if a.picking_point is None else pytest.approx(a.picking_point, abs=1e-6) for a in want]
    assert set(out.timings_ms) >= {"wait", "decode", "localize", "delay", "stamp_age"}


def test_missing_camera_info_waits_with_a_clear_log():
    frame, masks = scene()
    published = []
    core, log, clock = make_core(masks_process(masks), published, info_log_period_s=5.0)
    color, depth, info = messages(frame, 1.0)
    for _ in range(3):
        assert core.handle(color, depth) is None
        clock.t += 1.0
    said = log.said("warning", "/camera/color/camera_info")
    assert len(said) == 1 and "skipped until it arrives" in said[0]  # said once per period, not per frame
    clock.t += 5.0
    core.handle(color, depth)
    assert len(log.said("warning", "no valid CameraInfo")) == 2
    assert core.skipped == {"no_camera_info": 4} and core.snapshot()["state"] == "waiting for camera_info"
    core.on_camera_info(info)
    assert log.said("info", "CameraInfo from /camera/color/camera_info: 320x240")
    assert core.handle(color, depth) is not None and published


def test_depth_of_another_size_is_one_clear_error():
    frame, masks = scene()
    published = []
    core, log, _ = make_core(masks_process(masks), published)
    color, _, info = messages(frame, 1.0)
    core.on_camera_info(info)
    small = depth_message(np.ones((120, 160), np.float32), header(1.0), Msg)
    for _ in range(3):
        assert core.handle(color, small) is None
    errors = log.said("error", "depth is 160x120 but colour")
    assert len(errors) == 1 and "aligned_depth_to_color" in errors[0]
    assert core.skipped == {"size_mismatch": 3} and not published


def test_camera_info_of_another_size_is_one_clear_error():
    frame, masks = scene()
    core, log, _ = make_core(masks_process(masks), [])
    color, depth, _ = messages(frame, 1.0)
    core.on_camera_info(camera_info_message(INTR.scaled(640, 480), header(1.0), Msg))
    for _ in range(2):
        assert core.handle(color, depth) is None
    assert len(log.said("error", "CameraInfo is for 640x480 but colour")) == 1


def test_unreadable_encoding_and_failing_model_are_said_once_and_the_node_goes_on():
    frame, masks = scene()
    calls = []

    def process(f):
        calls.append(f)
        if len(calls) <= 2:
            raise PomonaError("the model ran out of memory", "model")
        return masks_process(masks)(f)

    published = []
    core, log, _ = make_core(process, published)
    color, depth, info = messages(frame, 1.0)
    core.on_camera_info(info)
    bad = Msg(**{**vars(color), "encoding": "yuv422"})
    assert core.handle(bad, depth) is None and core.handle(bad, depth) is None
    assert len(log.said("error", "unsupported colour encoding 'yuv422'")) == 1
    assert core.handle(color, depth) is None and core.handle(color, depth) is None
    assert len(log.said("error", "ran out of memory")) == 1
    assert core.handle(color, depth) is not None and len(published) == 1
    assert core.skipped == {"bad_message": 2, "error": 2} and core.counts["errors"] == 2


def test_a_busy_worker_takes_only_the_newest_pair():
    frame, masks = scene()
    release = threading.Event()
    stamps = []

    def slow(f):  # a model slower than the camera: blocks until the test lets it go
        stamps.append(f.timestamp)
        release.wait(30)
        return masks_process(masks)(f)

    published = []
    core = PickingCore(slow, published.append, NodeConfig(), log=ListLog())
    msgs = [messages(frame, 10.0 + i) for i in range(6)]
    core.on_camera_info(msgs[0][2])
    core.start()
    try:
        core.on_pair(*msgs[0][:2])
        assert wait_until(lambda: stamps)
        for c, d, _ in msgs[1:]:
            core.on_pair(c, d)  # arrive while frame 0 is in the model
        release.set()
        assert wait_until(lambda: len(published) == 2)
    finally:
        core.stop()
    assert stamps == [pytest.approx(10.0), pytest.approx(15.0)]  # 1..4 replaced by newer ones
    assert core.snapshot()["dropped"] == 4 and core.counts["synchronised"] == 6 and len(published) == 2


def test_a_camera_that_stops_and_comes_back_is_said_once_each():
    frame, masks = scene()
    core, log, clock = make_core(masks_process(masks), [], stall_timeout_s=2.0)
    color, depth, info = messages(frame, 1.0)
    core.check_stall()
    clock.t += 3.0
    core.check_stall()
    assert len(log.said("warning", "no synchronised frame after 3.0 s")) == 1
    assert "check the topic names" in log.said("warning", "no synchronised frame after")[0]
    core.on_color(color)
    core.on_depth(depth)
    core.on_pair(color, depth)
    clock.t += 2.5
    core.check_stall()
    core.check_stall()
    stopped = log.said("warning", "camera stopped?")
    assert len(stopped) == 1 and "last message on /camera/color/image_raw 2.5 s ago" in stopped[0]
    assert core.snapshot()["state"] == "stalled"
    core.on_pair(*messages(frame, 5.0)[:2])
    assert log.said("info", "frames are back on /camera/color/image_raw after 2.5 s")
    assert core.counts["stalls"] == 1 and core.counts["resumed"] == 1 and core.snapshot()["state"] != "stalled"
    core.on_pair(*messages(frame, 1.0)[:2])  # a restarted camera whose clock began again
    assert core.counts["stamp_jumps_back"] == 1 and log.said("warning", "jumped back by 4.000 s")


def test_stamps_of_ros1_and_ros2():
    assert stamp_seconds(Stamp(12, 500_000_000)) == 12.5
    assert stamp_seconds(Msg(sec=3, nanosec=250_000_000)) == 3.25


# ---------------------------------------------------------------------------- configuration
def test_node_config_refuses_nonsense():
    with pytest.raises(ConfigError, match="slop_s must be a positive number"):
        NodeConfig(slop_s=0)
    with pytest.raises(ConfigError, match="topics must differ"):
        NodeConfig(depth_topic="/camera/color/image_raw")
    with pytest.raises(ConfigError, match="sync_queue_size"):
        NodeConfig(sync_queue_size=0)


def test_params_flag_beats_ros_parameter_beats_default():
    params = {"slop": 0.03, "overlay": "false", "depth_topic": "/cam/depth"}
    values = resolve({"depth_topic": "/flag/depth"}, lambda name, default: params.get(name, default))
    assert values["depth_topic"] == "/flag/depth" and values["slop"] == 0.03 and values["overlay"] is False
    assert values["color_topic"] == "/camera/color/image_raw" and values["model"] == "builtin"
    assert set(values) == {p.name for p in PARAMS}
    with pytest.raises(ConfigError, match="~queue_size: expected a whole number"):
        resolve({}, lambda name, default: 2.5 if name == "queue_size" else default)
    with pytest.raises(ConfigError, match="~method: expected one of paper, robust"):
        resolve({"method": "magic"})


def test_cli_help_imports_neither_rospy_nor_torch():
    code = ("import sys; from pomona.cli import build_parser; p = build_parser(); "
            "p.parse_args(['ros-node', '--slop', '0.02']); "
            "print(sorted(m for m in ('rospy', 'torch', 'message_filters') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_cli_refuses_arguments_that_are_not_ros_arguments(capsys):
    from pomona.cli import main

    assert main(["ros-node", "stray"]) == 2
    assert "NAME:=VALUE" in capsys.readouterr().err


def test_node_localization_defaults_are_those_of_pomona_predict():
    from pomona.localize import LocalizeConfig
    from pomona.ros.params import localize_config

    assert localize_config(resolve({})) == LocalizeConfig()


def test_ci_installs_the_debian_packages_the_node_names():
    from pomona.ros.rospy_node import DEBIAN_PACKAGES

    ci = (Path(__file__).resolve().parents[1] / ".ci" / "run").read_text()
    assert all(package in ci for package in DEBIAN_PACKAGES)
