"""The picking node in a real ROS 1 graph: a ``rosmaster`` on a free localhost port, synthetic RGB-D frames
with exact truth published as the RealSense driver would, and the node's outputs read back.

Skipped (with the reason) where the Debian ROS 1 packages are absent; ``.ci/run`` installs them. One rospy
node per process: this test process is one node ("pomona_test") that publishes frames, subscribes to the
outputs and, for most tests, hosts the picking node itself (so a mask source can be made slow); the replay
publishers that are killed and restarted, and the ``python -m pomona.ros`` node with the built-in model, are
subprocesses.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from pomona.ros.rospy_node import DEBIAN_PACKAGES, RosUnavailableError, import_ros1

try:
    ROS = import_ros1()
except RosUnavailableError as exc:
    pytest.skip(f"ROS 1 Python packages absent ({exc.problem.split(';')[0]}); install with apt-get install "
                f"{' '.join(DEBIAN_PACKAGES)}", allow_module_level=True)

from pomona.cli import main  # noqa: E402
from pomona.localize import LocalizeConfig  # noqa: E402
from pomona.pipeline import FrameMasks, iter_input_frames  # noqa: E402
from pomona.ros.core import NodeConfig, pipeline_process, stamp_seconds  # noqa: E402
from pomona.ros.outputs import picking_poses  # noqa: E402
from pomona.ros.replay import FramePublisher  # noqa: E402
from pomona.ros.rospy_node import DIAGNOSTICS_NAME, RospyPickingNode  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")
SRC = Path(__file__).resolve().parents[1] / "src"
NUM_FRAMES = 3
SIZE = (320, 240)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(condition, timeout=60.0, poll=0.02):
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(poll)
    return True


@pytest.fixture(scope="module")
def rosmaster(tmp_path_factory):
    """A real rosmaster on a free localhost port for this module (ROS_MASTER_URI points at it); torn down after."""
    import rosgraph

    port = free_port()
    home = tmp_path_factory.mktemp("ros_home")
    env = {"ROS_MASTER_URI": f"http://127.0.0.1:{port}", "ROS_HOSTNAME": "127.0.0.1", "ROS_HOME": str(home),
           "ROS_LOG_DIR": str(home / "log")}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    os.environ.pop("ROS_IP", None)
    exe = shutil.which("rosmaster")
    command = [exe] if exe else [sys.executable, "-c", "import rosmaster; rosmaster.rosmaster_main()"]
    child_env = dict(os.environ)
    if not exe and ROS.added_path:
        child_env["PYTHONPATH"] = ROS.added_path
    master = subprocess.Popen(command + ["--core", "-p", str(port)], env=child_env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE)
    try:
        if not wait_until(lambda: rosgraph.is_master_online(env["ROS_MASTER_URI"]) or master.poll() is not None, 60):
            pytest.fail("rosmaster did not come up in 60 s")
        if master.poll() is not None:
            pytest.fail(f"rosmaster exited: {master.stderr.read().decode(errors='replace')[-2000:]}")
        yield env["ROS_MASTER_URI"]
    finally:
        master.send_signal(signal.SIGINT)
        try:
            master.wait(15)
        except subprocess.TimeoutExpired:
            master.kill()
            master.wait()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@pytest.fixture(scope="module")
def ros(rosmaster):
    """This process as one rospy node (rospy allows one per process)."""
    ROS.rospy.init_node("pomona_test", anonymous=True, disable_signals=True)
    yield ROS
    ROS.rospy.signal_shutdown("tests done")


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """Synthetic RGB-D scenes with exact truth, written as a dataset (PNG colour, 16-bit mm depth, COCO masks)."""
    from pomona.data.synthetic import write_synthetic

    out = tmp_path_factory.mktemp("scenes")
    write_synthetic(out, num=NUM_FRAMES, seed=3, size=SIZE)
    return out


@pytest.fixture(scope="module")
def frames(scenes):
    """The frames exactly as `pomona predict` reads them, with their truth masks."""
    return list(iter_input_frames([scenes / "annotations.json"]))


class PixelTruth:
    """A mask source that knows each frame's true masks by its pixels (what arrives over ROS is the image)."""

    name = "masks:gt"

    def __init__(self, frames, slow=None):
        self.by_pixels = {hashlib.sha1(item.frame.rgb.tobytes()).hexdigest(): item.truth for item in frames}
        self.slow = slow

    def masks_of(self, item):
        if self.slow is not None:
            self.slow(item.frame)
        truth = self.by_pixels[hashlib.sha1(item.frame.rgb.tobytes()).hexdigest()]
        return FrameMasks(truth.masks, labels=np.asarray(truth.labels, np.int64) + 1, name=self.name,
                          info={"path": "gt"})


def truth_masks(frames, slow=None):
    return pipeline_process(PixelTruth(frames, slow), LocalizeConfig())


def topics(ns):
    return {"color_topic": f"/{ns}/camera/color/image_raw",
            "depth_topic": f"/{ns}/camera/aligned_depth_to_color/image_raw",
            "info_topic": f"/{ns}/camera/color/camera_info"}


class Collector:
    """Messages of one topic, in arrival order."""

    def __init__(self, ros, topic, kind, hardware_id=None):
        self.messages = []

        def keep(message):  # diagnostics: only those of one node
            if hardware_id is None or any(s.hardware_id == hardware_id for s in message.status):
                self.messages.append(message)

        self.sub = ros.rospy.Subscriber(topic, kind, keep, queue_size=100)

    def by_stamp(self):
        def header(m):  # a MarkerArray has none of its own: its markers carry the input's
            return m.markers[0].header if hasattr(m, "markers") else m.header

        return {(header(m).stamp.secs, header(m).stamp.nsecs): m for m in self.messages}

    def close(self):
        self.sub.unregister()


class Records(Collector):
    def __init__(self, ros, topic):
        super().__init__(ros, topic, ros.String)

    def records(self):
        return [json.loads(m.data) for m in self.messages]


def offline_records(args, out):
    """`pomona predict ARGS --out OUT` -> {frame id: record}, the reference the node must reproduce."""
    assert main(["predict", *args, "--out", str(out), "--no-overlay", "--json"]) == 0
    return {p.stem: json.loads(p.read_text()) for p in sorted(out.glob("*.json"))}


PER_FRAME_KEYS = ("frame_id", "timestamp", "timings_ms")  # the input's names and stamps, and the clock


def assert_same_record(got, want, tol, path="record"):
    """Every entry of the two records equal, numbers within ``tol`` (depth decoded from 16UC1 over ROS and
    read from a PNG offline may differ in the last float32 bit)."""
    if path == "record.intrinsics" and want["model"] == "none" and not any(got["coeffs"]):
        # the replay sends "no distortion" as the RealSense driver does: plumb_bob with zero coefficients
        got = {**got, "model": "none"}
    if isinstance(want, dict):
        skip = PER_FRAME_KEYS if path == "record" else ()
        assert set(got) - set(skip) == set(want) - set(skip), path
        for key in set(want) - set(skip):
            assert_same_record(got[key], want[key], tol, f"{path}.{key}")
    elif isinstance(want, list):
        assert len(got) == len(want), path
        for i, (a, b) in enumerate(zip(got, want)):
            assert_same_record(a, b, tol, f"{path}[{i}]")
    elif isinstance(want, float) and not isinstance(got, bool):
        assert got == pytest.approx(want, abs=tol), path
    else:
        assert got == want, path


def assert_poses_equal_record(pose_array, record, tol):
    want = picking_poses(record)
    assert len(pose_array.poses) == len(want) == record["num_pickable"]
    for pose, (position, quaternion) in zip(pose_array.poses, want):
        p, q = pose.position, pose.orientation
        assert [p.x, p.y, p.z] == pytest.approx(list(position), abs=tol)
        assert [q.x, q.y, q.z, q.w] == pytest.approx(list(quaternion), abs=1e-6)


def replay_process(scenes, ns, *args):
    """`python -m pomona.ros.replay` of the scenes on the topics of ``ns``: a camera driver that can die."""
    command = [sys.executable, "-m", "pomona.ros.replay", str(scenes / "annotations.json"), "--wait", "60", *args]
    for key, topic in topics(ns).items():
        command += ["--" + key.replace("_", "-"), topic]
    env = dict(os.environ, PYTHONPATH=str(SRC), OMP_NUM_THREADS="1")
    return subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def published_stamps(stdout_text):
    return [(r["secs"], r["nsecs"]) for r in map(json.loads, stdout_text.splitlines()) if r]


# ---------------------------------------------------------------------------- tests
def test_poses_equal_offline_predict_with_stamps_and_frame_ids(ros, scenes, frames, tmp_path):
    want = offline_records(["--masks", "gt", str(scenes / "annotations.json")], tmp_path / "offline")
    config = NodeConfig(**topics("t1"), output_ns="/t1/pomona")
    records = Records(ros, "/t1/pomona/picking")
    poses = Collector(ros, "/t1/pomona/picking_poses", ros.PoseArray)
    markers = Collector(ros, "/t1/pomona/markers", ros.MarkerArray)
    overlay = Collector(ros, "/t1/pomona/overlay", ros.Image)
    publisher = FramePublisher(ros, topics("t1"), frame_id="t1_color_optical_frame")
    node = RospyPickingNode(truth_masks(frames), config, ros).start()
    try:
        assert publisher.wait_for_subscribers(30)
        outputs = [node._pubs[k] for k in ("poses", "picking", "markers", "overlay")]
        assert wait_until(lambda: all(p.get_num_connections() for p in outputs), 30)
        publisher.publish_info(frames[0].frame.intrinsics)  # CameraInfo travels on its own connection:
        assert wait_until(lambda: node.core.intrinsics is not None, 30)  # have it before the first frame
        sent = []
        for item in frames:  # one at a time: each frame is processed (drops are the next test)
            sent.append((item.frame.frame_id, publisher.publish(item.frame)))
            assert wait_until(lambda: len(overlay.messages) == len(sent), 120), json.dumps(node.stats())
        assert wait_until(lambda: len(records.messages) == len(poses.messages) == len(markers.messages) == len(sent))
        stats = node.stats()
    finally:
        node.close()
        publisher.close()
        for c in (records, poses, markers, overlay):
            c.close()
    assert stats["processed"] == NUM_FRAMES and stats["dropped"] == 0 and stats["skipped"] == {}
    got_poses, got_markers, got_overlay = poses.by_stamp(), markers.by_stamp(), overlay.by_stamp()
    pickable = 0
    for (stem, header), record in zip(sent, records.records()):
        key = (header.stamp.secs, header.stamp.nsecs)
        assert record["timestamp"] == pytest.approx(stamp_seconds(header.stamp), abs=1e-6)
        assert record["frame_id"] == "t1_color_optical_frame"
        assert_same_record(record, want[stem], tol=1e-6)
        for message in (got_poses[key], got_markers[key].markers[0], got_overlay[key]):
            assert message.header.frame_id == "t1_color_optical_frame"  # frame id and stamp of the input
        assert_poses_equal_record(got_poses[key], want[stem], tol=1e-6)
        pickable += want[stem]["num_pickable"]
        spheres = [m for m in got_markers[key].markers if m.ns == "pomona_apples"]
        with_3d = [a for a in want[stem]["apples"] if a["fruit_centre"] is not None]
        assert [m.id for m in spheres] == [a["index"] for a in with_3d]
        assert [m.scale.x for m in spheres] == pytest.approx([a["diameter_m"] or 0.075 for a in with_3d])
        image = got_overlay[key]  # the frame, then the side panel (legend and one row per apple) to its right
        assert image.width > SIZE[0] and (image.height, image.encoding, image.step) == (SIZE[1], "rgb8", 3 * image.width)
    assert pickable > 0  # the scenes hold pickable apples, so poses were really compared


def test_missing_camera_info_waits_then_frames_flow(ros, frames):
    config = NodeConfig(**topics("t2"), output_ns="/t2/pomona", info_log_period_s=0.2)
    records = Records(ros, "/t2/pomona/picking")
    no_info = FramePublisher(ros, topics("t2"), info=False)
    node = RospyPickingNode(truth_masks(frames), config, ros).start()
    try:
        assert no_info.wait_for_subscribers(30)
        frame = frames[0].frame
        for _ in range(3):
            no_info.publish(frame)
            time.sleep(0.05)
        assert wait_until(lambda: node.stats()["skipped"].get("no_camera_info", 0) >= 1)
        assert node.stats()["state"] == "waiting for camera_info" and not records.messages
        info = ros.rospy.Publisher(config.info_topic, ros.CameraInfo, queue_size=1, latch=True)
        from pomona.ros.replay import camera_info_message

        info.publish(camera_info_message(frame.intrinsics, ros.Header(frame_id="cam"), ros.CameraInfo))
        assert wait_until(lambda: node.core.intrinsics is not None, 30)
        header = no_info.publish(frame)
        assert wait_until(lambda: records.messages, 120)
        assert records.records()[-1]["timestamp"] == pytest.approx(stamp_seconds(header.stamp), abs=1e-6)
    finally:
        node.close()
        no_info.close()
        records.close()


def test_a_model_slower_than_the_camera_drops_old_frames_and_keeps_the_newest(ros, scenes, frames):
    config = NodeConfig(**topics("t3"), output_ns="/t3/pomona", diagnostics_period_s=0.2)
    gate, entered = threading.Event(), []

    def slow(frame):  # the first frame stays in the "model" until every frame has been sent
        entered.append(frame.timestamp)
        if len(entered) == 1:
            gate.wait(120)

    poses = Collector(ros, "/t3/pomona/picking_poses", ros.PoseArray)
    node = RospyPickingNode(truth_masks(frames, slow), config, ros).start()
    # subscribed after the node made its publisher: earlier tests' nodes in this process published
    # /diagnostics too, and rospy does not reconnect a subscriber to a publisher re-made in its own process
    diagnostics = Collector(ros, "/diagnostics", ros.DiagnosticArray)
    count = 8
    try:
        camera = replay_process(scenes, "t3", "--rate", "30", "--loop", "--count", str(count))
        out, err = camera.communicate(timeout=300)
        assert camera.returncode == 0, err[-3000:]
        stamps = published_stamps(out)
        assert len(stamps) == count
        assert wait_until(lambda: node.stats()["synchronised"] == count, 30), node.stats()
        gate.set()
        assert wait_until(lambda: len(poses.messages) == 2, 120)
        time.sleep(0.5)  # a third output would be a bug; give it the chance to show
        stats = node.stats()
        # frames that came before the first CameraInfo are skipped (rarely: the publisher waits for its
        # subscribers); every other frame but the one in the model and the newest was dropped
        dropped = count - 2 - stats["skipped"].get("no_camera_info", 0)
        assert wait_until(lambda: any(_dropped(m) == dropped for m in diagnostics.messages), 30), \
            [_dropped(m) for m in diagnostics.messages[-3:]]
    finally:
        gate.set()
        node.close()
        poses.close()
        diagnostics.close()
    out_stamps = [(m.header.stamp.secs, m.header.stamp.nsecs) for m in poses.messages]
    first = stamps.index(out_stamps[0])
    assert out_stamps == [stamps[first], stamps[-1]]  # the one in the model, then the newest; none in between
    assert stats["dropped"] == dropped >= 1 and stats["processed"] == 2 and stats["pending"] == 0
    assert set(stats["skipped"]) <= {"no_camera_info"}  # synchronised = processed + dropped + skipped
    assert stats["stages"]["wait"]["count"] == 2 and stats["stages"]["delay"]["max"] > 0


def _value(diagnostic_array, key):
    for status in diagnostic_array.status:
        if status.name == DIAGNOSTICS_NAME:
            return int({kv.key: kv.value for kv in status.values}[key])
    return None


def _dropped(diagnostic_array):
    return _value(diagnostic_array, "dropped")


def test_a_camera_that_dies_and_restarts_mid_run(ros, scenes, frames):
    config = NodeConfig(**topics("t4"), output_ns="/t4/pomona", stall_timeout_s=2.0)
    poses = Collector(ros, "/t4/pomona/picking_poses", ros.PoseArray)
    node = RospyPickingNode(truth_masks(frames), config, ros).start()
    try:
        first = replay_process(scenes, "t4", "--rate", "10", "--loop")
        assert wait_until(lambda: len(poses.messages) >= 2, 300), first.stderr.read() if first.poll() else ""
        first.kill()  # the driver crashes: no goodbye to the master
        first.wait()
        assert wait_until(lambda: node.stats()["state"] == "stalled", 30)
        before = len(poses.messages)
        second = replay_process(scenes, "t4", "--rate", "10", "--count", "3")
        out, err = second.communicate(timeout=300)
        assert second.returncode == 0, err[-3000:]
        restarted = published_stamps(out)
        assert wait_until(lambda: (poses.messages[-1].header.stamp.secs, poses.messages[-1].header.stamp.nsecs)
                          == restarted[-1], 120)
        stats = node.stats()
    finally:
        node.close()
        poses.close()
    assert stats["stalls"] >= 1 and stats["resumed"] == stats["stalls"] and stats["state"] == "ok"
    after = [(m.header.stamp.secs, m.header.stamp.nsecs) for m in poses.messages[before:]]
    assert set(after) <= set(restarted) and after[-1] == restarted[-1]  # the newest frame is never dropped
    assert stats["processed"] == len(poses.messages)


@pytest.mark.slow
def test_cli_node_with_the_builtin_model_equals_pomona_predict_and_stops_on_sigint(ros, scenes, frames, tmp_path):
    want = offline_records([str(scenes / "annotations.json")], tmp_path / "offline")
    remapped = {**topics("t5"), "color_topic": "/t5/remapped/rgb"}  # a ROS remapping reaches the node
    command = [sys.executable, "-m", "pomona.ros", "--output-ns", "/t5/pomona", "--name", "pomona_t5",
               "--no-overlay", "--json", "_stall_timeout:=30.0", f"{topics('t5')['color_topic']}:=/t5/remapped/rgb"]
    for key, topic in topics("t5").items():
        command += ["--" + key.replace("_", "-"), topic]
    env = dict(os.environ, PYTHONPATH=str(SRC), OMP_NUM_THREADS="1")
    node = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    records = Records(ros, "/t5/pomona/picking")
    poses = Collector(ros, "/t5/pomona/picking_poses", ros.PoseArray)
    diagnostics = Collector(ros, "/diagnostics", ros.DiagnosticArray, hardware_id="/pomona_t5")
    publisher = FramePublisher(ros, remapped)
    try:
        assert publisher.wait_for_subscribers(300), node.stderr.read() if node.poll() is not None else "no node"
        assert wait_until(lambda: records.sub.get_num_connections() and poses.sub.get_num_connections(), 60)
        # CameraInfo travels on its own connection: the node has it (says /diagnostics) before the first frame
        while not any(_value(m, "camera_info") for m in diagnostics.messages):
            assert node.poll() is None, node.communicate()[1][-3000:]
            publisher.publish_info(frames[0].frame.intrinsics)
            time.sleep(0.5)
        sent = []
        for item in frames[:2]:
            sent.append((item.frame.frame_id, publisher.publish(item.frame)))
            assert wait_until(lambda: len(records.messages) == len(sent), 300)
        assert wait_until(lambda: len(poses.messages) == len(sent))
        assert ros.rospy.get_param("/pomona_t5/stall_timeout") == 30.0  # a _param:= argument reached the node
        node.send_signal(signal.SIGINT)
        out, err = node.communicate(timeout=60)
    finally:
        if node.poll() is None:
            node.kill()
        publisher.close()
        for c in (records, poses, diagnostics):
            c.close()
    assert node.returncode == 0, err[-3000:]
    summary = json.loads(out[re.search(r"^\{$", out, re.M).start():])  # after rospy's INFO lines (stdout)
    assert summary["processed"] == 2 and summary["signal"] == [signal.SIGINT]
    assert "stopping on signal 2" in out
    got_poses = poses.by_stamp()
    for (stem, header), record in zip(sent, records.records()):
        assert_same_record(record, want[stem], tol=1e-5)
        assert_poses_equal_record(got_poses[(header.stamp.secs, header.stamp.nsecs)], want[stem], tol=1e-5)


def test_the_launch_example_resolves_to_the_node_with_valid_parameters(tmp_path):
    from pomona.ros.params import resolve

    roslaunch = shutil.which("roslaunch")
    if roslaunch is None:
        pytest.skip("roslaunch is absent (apt-get install python3-roslaunch)")
    examples = Path(__file__).resolve().parents[1] / "examples" / "ros"
    env = dict(os.environ, ROS_PACKAGE_PATH=str(examples), ROS_HOME=str(tmp_path))
    command = subprocess.run([roslaunch, "--args", "/pomona", "pomona_ros", "pomona.launch", "camera:=cam1"],
                             env=env, capture_output=True, text=True, timeout=120)
    assert command.returncode == 0, command.stderr
    script = examples / "pomona_ros" / "scripts" / "pomona_node"
    assert str(script) in command.stdout and "__name:=pomona" in command.stdout
    dumped = subprocess.run([roslaunch, "--dump-params", "pomona_ros", "pomona.launch", "camera:=cam1"],
                            env=env, capture_output=True, text=True, timeout=120)
    assert dumped.returncode == 0, dumped.stderr
    import yaml

    params = {k.split("/")[-1]: v for k, v in yaml.safe_load(dumped.stdout).items()}
    values = resolve({}, lambda name, default: params.get(name, default))  # every value has the right type
    assert values["color_topic"] == "/cam1/color/image_raw" and values["slop"] == 0.01
    assert values["model"] == "builtin" and values["input_size"] == ""
    help_text = subprocess.run([sys.executable, str(script), "--help"], env=dict(os.environ, PYTHONPATH=str(SRC)),
                               capture_output=True, text=True, timeout=120)
    assert help_text.returncode == 0 and "--color-topic" in help_text.stdout
