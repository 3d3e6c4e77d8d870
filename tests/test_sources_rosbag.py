"""ROS 1 / ROS 2 bags written here with rosbags' writers are read back by RosbagSource frame by frame."""

from __future__ import annotations

import os
import types

import cv2
import numpy as np
import pytest

pytest.importorskip("rosbags")
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from pomona.camera import Intrinsics  # noqa: E402
from pomona.data.synthetic.dataset import generate_scene  # noqa: E402
from pomona.errors import ImageReadError, SizeMismatchError, SourceError  # noqa: E402
from pomona.sources import open_source  # noqa: E402
from pomona.sources.folder import FolderSource  # noqa: E402
from pomona.sources.rosbag import RosbagSource, decode_color, decode_depth  # noqa: E402

W, H = 64, 48
COLOR, DEPTH, INFO = "/camera/color/image_raw", "/camera/aligned_depth_to_color/image_raw", "/camera/color/camera_info"
DIST = [0.05, -0.01, 0.001, 0.0005, 0.002]


def scenes(n):
    return [generate_scene(i, seed=3, size=(W, H)) for i in range(n)]


class BagWriter:
    """Messages into a ROS 1 bag or a ROS 2 bag folder, serialised with the rosbags typestore."""

    def __init__(self, path, ros, storage="sqlite3"):
        self.ros = ros
        self.store = get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.ROS2_HUMBLE)
        if ros == 1:
            from rosbags.rosbag1 import Writer

            self.writer = Writer(path)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
            self.writer = Writer(path, version=9, storage_plugin=plugin)
        self.writer.open()
        self.conns = {}
        self.T = self.store.types

    def header(self, stamp):
        sec = int(np.floor(stamp))
        time = self.T["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((stamp - sec) * 1e9)))
        if self.ros == 1:
            return self.T["std_msgs/msg/Header"](seq=0, stamp=time, frame_id="camera")
        return self.T["std_msgs/msg/Header"](stamp=time, frame_id="camera")

    def write(self, topic, msg, stamp):
        msgtype = msg.__msgtype__
        if topic not in self.conns:
            self.conns[topic] = self.writer.add_connection(topic, msgtype, typestore=self.store)
        raw = self.store.serialize_ros1(msg, msgtype) if self.ros == 1 else self.store.serialize_cdr(msg, msgtype)
        self.writer.write(self.conns[topic], int(stamp * 1e9), bytes(raw))

    def image(self, topic, stamp, array, encoding):
        array = np.ascontiguousarray(array)
        h, w = array.shape[:2]
        msg = self.T["sensor_msgs/msg/Image"](
            header=self.header(stamp), height=h, width=w, encoding=encoding, is_bigendian=0,
            step=array.strides[0], data=array.reshape(-1).view(np.uint8),
        )
        self.write(topic, msg, stamp)

    def compressed(self, topic, stamp, payload, fmt):
        msg = self.T["sensor_msgs/msg/CompressedImage"](
            header=self.header(stamp), format=fmt, data=np.frombuffer(payload, np.uint8)
        )
        self.write(topic, msg, stamp)

    def info(self, topic, stamp, intr, dist=DIST):
        k = np.array([intr.fx, 0, intr.cx, 0, intr.fy, intr.cy, 0, 0, 1], np.float64)
        p = np.array([intr.fx, 0, intr.cx, 0, 0, intr.fy, intr.cy, 0, 0, 0, 1, 0], np.float64)
        roi = self.T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        names = ("D", "K", "R", "P") if self.ros == 1 else ("d", "k", "r", "p")
        fields = dict(zip(names, (np.array(dist, np.float64), k, np.eye(3).reshape(-1), p)))
        msg = self.T["sensor_msgs/msg/CameraInfo"](
            header=self.header(stamp), height=intr.height, width=intr.width, distortion_model="plumb_bob",
            binning_x=0, binning_y=0, roi=roi, **fields,
        )
        self.write(topic, msg, stamp)

    def close(self):
        self.writer.close()


def write_bag(path, ros, frames, colour="rgb8", depth="16UC1", stamps=None, depth_stamps=None, info=True,
              depth_size=None, storage="sqlite3"):
    """Bag of ``frames`` (synthetic Samples); returns the expected (rgb, depth metres, stamp) per frame."""
    bag = BagWriter(path, ros, storage)
    stamps = [100.0 + i / 30 for i in range(len(frames))] if stamps is None else stamps
    depth_stamps = stamps if depth_stamps is None else depth_stamps
    expected = []
    if info:
        bag.info(INFO, stamps[0] - 0.01, frames[0].intrinsics)
    for sample, t, td in zip(frames, stamps, depth_stamps):
        rgb = sample.image
        if colour == "rgb8":
            bag.image(COLOR, t, rgb, "rgb8")
        elif colour == "png":
            bag.compressed(COLOR, t, cv2.imencode(".png", rgb[..., ::-1])[1].tobytes(), "rgb8; png compressed bgr8")
        else:
            bag.image(COLOR, t, rgb, colour)
        d = sample.depth
        if depth_size is not None:
            d = cv2.resize(d, depth_size, interpolation=cv2.INTER_NEAREST)
        if depth == "16UC1":
            units = np.round(d * 1000).astype(np.uint16)
            bag.image(DEPTH, td, units, "16UC1")
            want = units.astype(np.float32) * np.float32(0.001)
        else:
            metres = d.astype(np.float32).copy()
            metres[::7, ::5] = np.nan  # no reading, as ROS drivers write it
            bag.image(DEPTH, td, metres, "32FC1")
            want = np.where(np.isnan(metres), 0, metres).astype(np.float32)
        expected.append((rgb, want, t))
    bag.close()
    return expected


@pytest.mark.parametrize("ros,colour,depth", [(1, "rgb8", "16UC1"), (2, "png", "32FC1"), (2, "rgb8", "16UC1"),
                                              (1, "png", "32FC1")])
def test_bag_frames_read_back_pixel_exact(tmp_path, ros, colour, depth):
    frames = scenes(3)
    path = tmp_path / ("b.bag" if ros == 1 else "b2")
    expected = write_bag(path, ros, frames, colour, depth)
    with open_source(path) as source:
        assert isinstance(source, RosbagSource) and source.length == 3
        got = list(source)
        assert source.stats.chosen["color_topic"] == f"{COLOR} (discovered)"
        assert source.stats.chosen["depth_topic"] == f"{DEPTH} (discovered)"
        assert source.stats.chosen["info_topic"] == f"{INFO} (discovered)"
    assert len(got) == 3 and source.stats.skipped == {}
    intr = frames[0].intrinsics
    for frame, (rgb, want, stamp) in zip(got, expected):
        np.testing.assert_array_equal(frame.rgb, rgb)
        np.testing.assert_array_equal(frame.depth, want)
        assert frame.timestamp == pytest.approx(stamp, abs=1e-9)
        assert frame.intrinsics.model == "brown_conrady"
        assert frame.intrinsics.coeffs == pytest.approx(DIST)
        assert (frame.intrinsics.fx, frame.intrinsics.cy) == pytest.approx((intr.fx, intr.cy))
        assert frame.intrinsics.size == (W, H)


def test_ros2_bare_db3_and_named_topics(tmp_path):
    frames = scenes(2)
    expected = write_bag(tmp_path / "r2", 2, frames)
    (db3,) = [p for p in os.listdir(tmp_path / "r2") if p.endswith(".db3")]
    with open_source(tmp_path / "r2" / db3, color_topic=COLOR, depth_topic=DEPTH, info_topic=INFO) as source:
        got = list(source)
        assert source.stats.chosen["color_topic"] == f"{COLOR} (given)"
    np.testing.assert_array_equal(got[1].rgb, expected[1][0])


def test_ros2_mcap_file(tmp_path):
    frames = scenes(2)
    expected = write_bag(tmp_path / "m2", 2, frames, colour="png", depth="32FC1", storage="mcap")
    with open_source(tmp_path / "m2" / "m2.mcap") as source:
        got = list(source)
    for frame, (rgb, want, stamp) in zip(got, expected):
        np.testing.assert_array_equal(frame.rgb, rgb)
        np.testing.assert_array_equal(frame.depth, want)
        assert frame.timestamp == pytest.approx(stamp, abs=1e-9)


def test_jittered_stamps_pair_nearest_and_count_the_rest(tmp_path):
    frames = scenes(6)
    rng = np.random.default_rng(0)
    stamps = [50.0 + i / 15 for i in range(6)]
    depth_stamps = [t + rng.uniform(-0.012, 0.012) for t in stamps]
    depth_stamps[4] += 0.030  # 42 ms late at most: no partner within 20 ms
    expected = write_bag(tmp_path / "j.bag", 1, frames, stamps=stamps, depth_stamps=depth_stamps)
    with open_source(tmp_path / "j.bag") as source:
        got = list(source)
    assert [f.timestamp for f in got] == pytest.approx([stamps[i] for i in (0, 1, 2, 3, 5)])
    for frame, i in zip(got, (0, 1, 2, 3, 5)):
        np.testing.assert_array_equal(frame.depth, expected[i][1])  # each colour got its own depth
    assert source.stats.skipped == {"unmatched_color": 1, "unmatched_depth": 1}
    with open_source(tmp_path / "j.bag", sync_tolerance=0.05) as wide:
        assert len(list(wide)) == 6


def test_unsynchronised_streams_are_one_clear_error(tmp_path):
    frames = scenes(3)
    stamps = [10.0 + i / 30 for i in range(3)]
    write_bag(tmp_path / "u.bag", 1, frames, stamps=stamps, depth_stamps=[t + 0.5 for t in stamps])
    with open_source(tmp_path / "u.bag") as source, pytest.raises(SourceError, match="not synchronised.*20 ms"):
        list(source)


def test_missing_topic_lists_the_bags_topics(tmp_path):
    write_bag(tmp_path / "m.bag", 1, scenes(1))
    with pytest.raises(SourceError, match=r"'/nope' is not in the bag; its topics: .*aligned_depth_to_color") as e:
        open_source(tmp_path / "m.bag", color_topic="/nope")
    assert str(tmp_path / "m.bag") in str(e.value)


def test_no_camera_info_needs_intrinsics(tmp_path):
    frames = scenes(2)
    write_bag(tmp_path / "n.bag", 1, frames, info=False)
    with pytest.raises(SourceError, match="no CameraInfo.*--intrinsics"):
        open_source(tmp_path / "n.bag")
    intr = Intrinsics(W, H, 60.0, 61.0, 31.5, 23.5)
    with open_source(tmp_path / "n.bag", intrinsics=intr) as source:
        assert [f.intrinsics for f in source] == [intr, intr]
        assert "replaced by --intrinsics" in source.stats.chosen["info_topic"]


def test_unknown_encoding_and_size_mismatch(tmp_path):
    frames = scenes(1)
    write_bag(tmp_path / "e.bag", 1, frames, colour="yuv422")
    with open_source(tmp_path / "e.bag") as source, pytest.raises(ImageReadError, match="colour encoding 'yuv422'"):
        list(source)
    write_bag(tmp_path / "s.bag", 1, frames, depth_size=(W // 2, H // 2))
    with open_source(tmp_path / "s.bag") as source, pytest.raises(SizeMismatchError, match="32x24 but colour.*64x48"):
        list(source)


def test_truncated_bag_is_a_one_line_source_error(tmp_path):
    write_bag(tmp_path / "t.bag", 1, scenes(3))
    data = (tmp_path / "t.bag").read_bytes()
    (tmp_path / "t.bag").write_bytes(data[: len(data) // 2])
    with pytest.raises(SourceError) as e:
        with open_source(tmp_path / "t.bag") as source:
            list(source)
    assert str(tmp_path / "t.bag") in str(e.value) and "\n" not in str(e.value)


def msg(array, encoding, pad=0):
    array = np.ascontiguousarray(array)
    rows = array.reshape(array.shape[0], -1).view(np.uint8)
    rows = np.concatenate([rows, np.zeros((rows.shape[0], pad), np.uint8)], 1)
    return types.SimpleNamespace(height=array.shape[0], width=array.shape[1], encoding=encoding, is_bigendian=0,
                                 step=rows.shape[1], data=rows.reshape(-1))


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8", "mono8"])
def test_colour_encodings_with_padded_rows(encoding):
    rgb = np.random.default_rng(1).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    if encoding == "mono8":
        rgb = np.repeat(rgb[..., :1], 3, axis=2)
    order = {"rgb8": [0, 1, 2], "bgr8": [2, 1, 0], "rgba8": [0, 1, 2], "bgra8": [2, 1, 0], "mono8": [0]}[encoding]
    stored = rgb[..., order]
    if encoding in ("rgba8", "bgra8"):
        stored = np.concatenate([stored, np.full((5, 7, 1), 255, np.uint8)], 2)
    np.testing.assert_array_equal(decode_color(msg(stored, encoding, pad=3)), rgb)


def test_compressed_depth_png_and_bad_depth_encoding():
    units = np.random.default_rng(2).integers(0, 5000, (6, 9), dtype=np.uint16)
    payload = np.zeros(12, np.uint8).tobytes() + cv2.imencode(".png", units)[1].tobytes()
    compressed = types.SimpleNamespace(format="16UC1; compressedDepth png", data=np.frombuffer(payload, np.uint8))
    np.testing.assert_array_equal(decode_depth(compressed), units.astype(np.float32) * np.float32(0.001))
    scaled = decode_depth(msg(units, "16UC1"), 0.0005)
    np.testing.assert_array_equal(scaled, units.astype(np.float32) * np.float32(5e-4))
    with pytest.raises(Exception, match="depth encoding '8UC1'"):
        decode_depth(msg(units.astype(np.uint8), "8UC1"))


def test_open_source_dispatch_and_bad_specs(tmp_path):
    import json

    sample = generate_scene(0, seed=3, size=(W, H))
    (tmp_path / "f").mkdir()
    cv2.imwrite(str(tmp_path / "f" / "a_color.png"), sample.image[..., ::-1])
    cv2.imwrite(str(tmp_path / "f" / "a_depth.png"), np.round(sample.depth * 1000).astype(np.uint16))
    (tmp_path / "f" / "intrinsics.json").write_text(json.dumps(sample.intrinsics.to_dict()))
    with open_source(tmp_path / "f") as folder:
        assert isinstance(folder, FolderSource) and len(folder) == 1
        (frame,) = list(folder)
        np.testing.assert_array_equal(frame.rgb, sample.image)
    with pytest.raises(SourceError, match="no such file"):
        open_source(tmp_path / "missing.bag")
    (tmp_path / "x.txt").write_text("hi")
    with pytest.raises(SourceError, match="not a recording"):
        open_source(tmp_path / "x.txt")
    with pytest.raises(Exception, match="takes no option"):
        open_source(tmp_path / "f", color_topic="/c")


def test_a_corrupt_frame_is_warned_about_skipped_and_counted(tmp_path):
    frames = scenes(3)
    bag = BagWriter(tmp_path / "c.bag", 1)
    bag.info(INFO, 0.0, frames[0].intrinsics)
    for i, sample in enumerate(frames):
        t = 1.0 + i / 30
        png = cv2.imencode(".png", sample.image[..., ::-1])[1].tobytes()
        bag.compressed(COLOR, t, png if i != 1 else png[: len(png) // 3], "rgb8; png compressed bgr8")
        bag.image(DEPTH, t, np.round(sample.depth * 1000).astype(np.uint16), "16UC1")
    bag.close()
    with open_source(tmp_path / "c.bag") as source, pytest.warns(UserWarning, match="frame 1 .*cannot decode"):
        got = list(source)
    assert [f.timestamp for f in got] == pytest.approx([1.0, 1.0 + 2 / 30])
    np.testing.assert_array_equal(got[1].rgb, frames[2].image)
    assert source.stats.skipped == {"bad_message": 1}
