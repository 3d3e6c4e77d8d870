"""ROS 1 ``.bag`` and ROS 2 bags (sqlite3 ``.db3`` / ``.mcap``, or their folder) read with ``rosbags``.

No ROS installation is needed. Colour comes from ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8,
mono8) or ``sensor_msgs/CompressedImage`` (jpeg / png); depth from ``Image`` 16UC1 / mono16
(``depth_scale`` metres per unit, default 0.001 = millimetres) or 32FC1 (metres, NaN -> 0), or
``CompressedImage`` in ``compressedDepth`` format (``image_transport``'s PNG with a 12-byte header);
intrinsics from the first ``sensor_msgs/CameraInfo`` on ``info_topic``. Colour and depth are paired
by header stamp: each colour frame takes the nearest depth frame within ``sync_tolerance``; frames
without a partner are skipped and counted in :attr:`FrameSource.stats`.
"""

from __future__ import annotations

import collections
import os
import warnings
from pathlib import Path
from typing import Any, Deque, Dict, Iterator, List, Optional, Tuple

import cv2
import numpy as np

from pomona.data.frame import RGBDFrame
from pomona.errors import ConfigError, DepthError, ImageReadError, SizeMismatchError, SourceError
from pomona.sources.base import FrameSource

__all__ = ["RosbagSource", "open_reader", "decode_color", "decode_depth"]

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/Image")
COMPRESSED_TYPES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/CompressedImage")
INFO_TYPES = ("sensor_msgs/msg/CameraInfo", "sensor_msgs/CameraInfo")
COLOR_ENCODINGS = {"rgb8": (3, None), "bgr8": (3, cv2.COLOR_BGR2RGB), "rgba8": (4, cv2.COLOR_RGBA2RGB),
                   "bgra8": (4, cv2.COLOR_BGRA2RGB), "mono8": (1, cv2.COLOR_GRAY2RGB)}
DEPTH_ENCODINGS = {"16uc1": np.dtype("<u2"), "mono16": np.dtype("<u2"), "32fc1": np.dtype("<f4")}
DEFAULT_SYNC_TOLERANCE_S = 0.020


def open_reader(path: "os.PathLike[str] | str"):
    """An open ``rosbags.highlevel.AnyReader`` (close it) over one bag: a ROS 1 file, a ROS 2
    folder or a bare ``.db3`` / ``.mcap``.

    Bags without embedded type definitions (ROS 2 sqlite3, librealsense's) use the ROS 2 Humble
    standard types. Errors opening the bag become :class:`SourceError`.
    """
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError:  # pragma: no cover - depends on the install
        raise SourceError("reading bags needs the 'rosbags' package (pip install 'pomona[ros]')", path) from None
    reader = AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
    try:
        reader.open()
    except Exception as exc:  # rosbags raises its own ReaderError family, sqlite3 and struct errors
        raise SourceError(f"cannot read the bag ({_one_line(exc)})", path) from None
    return reader


class RosbagSource(FrameSource):
    """Colour + depth (+ CameraInfo) topics of a bag as RGB-D frames.

    Args:
        path: ROS 1 ``.bag``; ROS 2 bag folder, ``.db3`` or ``.mcap``.
        color_topic, depth_topic, info_topic: topic names; found by message type and name when
            ``None`` (the choice is in ``stats.chosen``).
        sync_tolerance: seconds; largest colour-depth header stamp difference of a pair.
        intrinsics: :class:`~pomona.camera.Intrinsics` or a JSON path; replaces CameraInfo.
        depth_scale: metres per unit of integer depth (default 0.001).
    """

    name = "rosbag"
    OPTIONS = ("color_topic", "depth_topic", "info_topic", "sync_tolerance", "intrinsics", "depth_scale")

    def __init__(self, path: Any, color_topic: Optional[str] = None, depth_topic: Optional[str] = None,
                 info_topic: Optional[str] = None, sync_tolerance: float = DEFAULT_SYNC_TOLERANCE_S,
                 intrinsics: Any = None, depth_scale: Optional[float] = None):
        super().__init__(path)
        if not sync_tolerance >= 0:
            raise ConfigError(f"sync tolerance must be >= 0 seconds, got {sync_tolerance}")
        self.sync_tolerance = float(sync_tolerance)
        self.depth_scale = 0.001 if depth_scale is None else float(depth_scale)
        self.reader = open_reader(path)
        try:
            self._choose_topics(color_topic, depth_topic, info_topic, intrinsics is not None)
            self.intrinsics = self._load_intrinsics(intrinsics)
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ set-up
    def _choose_topics(self, color: Optional[str], depth: Optional[str], info: Optional[str], have_intr: bool):
        by_topic = {c.topic: c for c in self.reader.connections}
        listing = ", ".join(f"{t} [{c.msgtype}]" for t, c in sorted(by_topic.items())) or "none"
        images = [t for t, c in by_topic.items() if c.msgtype in IMAGE_TYPES + COMPRESSED_TYPES]
        infos = [t for t, c in by_topic.items() if c.msgtype in INFO_TYPES]

        def pick(given, candidates, what, score):
            if given is not None:
                if given not in by_topic:
                    raise SourceError(f"{what} topic {given!r} is not in the bag; its topics: {listing}", self.spec)
                return given, "given"
            ranked = sorted((t for t in candidates if score(t) > 0), key=lambda t: (-score(t), t))
            if not ranked:
                raise SourceError(f"no {what} topic found (name it with --{what}-topic); the bag's topics: {listing}",
                                  self.spec)
            return ranked[0], "discovered"

        self.depth_topic, depth_how = pick(depth, images, "depth", _depth_score)
        self.color_topic, color_how = pick(color, [t for t in images if t != self.depth_topic], "color", _color_score)
        if info is not None or not have_intr:
            try:
                self.info_topic, info_how = pick(info, infos, "info", lambda t: _info_score(t, self.color_topic))
            except SourceError:
                if info is not None:
                    raise
                raise SourceError(f"no CameraInfo topic in the bag (give --intrinsics JSON); its topics: {listing}",
                                  self.spec) from None
        else:
            self.info_topic, info_how = None, "replaced by --intrinsics"
        self._conn = {"color": by_topic[self.color_topic], "depth": by_topic[self.depth_topic]}
        for role in ("color", "depth"):
            if self._conn[role].msgtype not in IMAGE_TYPES + COMPRESSED_TYPES:
                raise SourceError(f"{role} topic {self._conn[role].topic} carries {self._conn[role].msgtype}, "
                                  "not sensor_msgs/Image or CompressedImage", self.spec)
        self.stats.chosen = {"color_topic": f"{self.color_topic} ({color_how})",
                             "depth_topic": f"{self.depth_topic} ({depth_how})",
                             "info_topic": f"{self.info_topic} ({info_how})"}

    def _load_intrinsics(self, intrinsics: Any):
        from pomona.camera import Intrinsics

        if intrinsics is not None:
            return intrinsics if isinstance(intrinsics, Intrinsics) else Intrinsics.load(intrinsics)
        conn = [c for c in self.reader.connections if c.topic == self.info_topic]
        for connection, _, raw in self._messages(conn):
            msg = self.reader.deserialize(raw, connection.msgtype)
            return Intrinsics.from_camera_info(msg, source=f"{self.spec} {self.info_topic}")
        raise SourceError(f"CameraInfo topic {self.info_topic} holds no message (give --intrinsics JSON)", self.spec)

    @property
    def length(self) -> Optional[int]:
        return int(self._conn["color"].msgcount)

    def close(self) -> None:
        reader = getattr(self, "reader", None)
        if reader is not None and getattr(reader, "isopen", False):
            reader.close()

    # ------------------------------------------------------------------ reading
    def _messages(self, connections):
        """``reader.messages`` with read errors (a truncated or corrupt bag) as one-line SourceErrors."""
        iterator = self.reader.messages(connections=connections)
        while True:
            try:
                item = next(iterator)
            except StopIteration:
                return
            except Exception as exc:
                raise SourceError(f"cannot read the bag past frame {self.stats.frames} ({_one_line(exc)}); "
                                  "it may be truncated", self.spec) from None
            yield item

    def _frames(self) -> Iterator[RGBDFrame]:
        pending: Dict[str, Deque[Tuple[float, Any]]] = {"color": collections.deque(), "depth": collections.deque()}
        role_of = {id(c): r for r, c in self._conn.items()}
        counts = {"color": 0, "depth": 0}
        ranges: Dict[str, List[float]] = {}
        for connection, _, raw in self._messages(list(self._conn.values())):
            role = role_of[id(connection)]
            try:
                msg = self.reader.deserialize(raw, connection.msgtype)
            except Exception as exc:
                self._warn("bad_message", f"cannot decode a {role} message on {connection.topic} ({_one_line(exc)})")
                continue
            stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
            counts[role] += 1
            span = ranges.setdefault(role, [stamp, stamp])
            span[0], span[1] = min(span[0], stamp), max(span[1], stamp)
            pending[role].append((stamp, msg))
            yield from self._pairs(pending, final=False)
        yield from self._pairs(pending, final=True)
        if self.stats.frames == 0 and counts["color"] and counts["depth"] and self.stats.skipped.get("unmatched_color"):
            raise SourceError(
                f"colour and depth are not synchronised: no pair within {1e3 * self.sync_tolerance:g} ms "
                f"(colour stamps {ranges['color'][0]:.3f}..{ranges['color'][1]:.3f} s, depth "
                f"{ranges['depth'][0]:.3f}..{ranges['depth'][1]:.3f} s); raise --sync-tolerance", self.spec)

    def _pairs(self, pending, final: bool) -> Iterator[RGBDFrame]:
        """Pair the oldest colour with its nearest depth once no later depth can be nearer."""
        colours, depths = pending["color"], pending["depth"]
        tol = self.sync_tolerance
        while colours:
            stamp, colour = colours[0]
            while depths and depths[0][0] < stamp - tol:  # too old for this and every later colour
                depths.popleft()
                self.stats.skip("unmatched_depth")
            if depths and depths[0][0] > stamp + tol or (final and not depths):
                colours.popleft()
                self.stats.skip("unmatched_color")
                continue
            if not final and (not depths or depths[-1][0] < stamp):
                return  # a nearer depth may still come
            best = min(range(len(depths)), key=lambda i: abs(depths[i][0] - stamp))
            for _ in range(best):
                depths.popleft()
                self.stats.skip("unmatched_depth")
            colours.popleft()
            _, depth = depths.popleft()
            frame = self._frame(colour, depth, stamp)
            if frame is not None:
                yield frame
        if final:
            for _ in depths:
                self.stats.skip("unmatched_depth")
            depths.clear()

    def _frame(self, colour_msg: Any, depth_msg: Any, stamp: float) -> Optional[RGBDFrame]:
        index = self.stats.frames
        where = f"{self.spec} frame {index} (t={stamp:.6f})"
        try:
            rgb = decode_color(colour_msg, source=f"{self.spec} {self.color_topic}")
            depth = decode_depth(depth_msg, self.depth_scale, source=f"{self.spec} {self.depth_topic}")
        except (ImageReadError, DepthError) as exc:
            if exc.problem.startswith("unsupported"):
                raise  # every later frame would fail the same way: one clear error
            self._warn("bad_message", f"{where}: {exc.problem}; skipped")
            return None
        if depth.shape != rgb.shape[:2]:
            raise SizeMismatchError(
                f"depth ({self.depth_topic}) is {depth.shape[1]}x{depth.shape[0]} but colour ({self.color_topic}) is "
                f"{rgb.shape[1]}x{rgb.shape[0]}; record depth aligned to colour "
                "(e.g. realsense2_camera's align_depth, topic .../aligned_depth_to_color/image_raw)", self.spec)
        if self.intrinsics is not None and self.intrinsics.size != (rgb.shape[1], rgb.shape[0]):
            w, h = self.intrinsics.size
            raise SizeMismatchError(f"CameraInfo ({self.info_topic}) is for {w}x{h} but colour is "
                                    f"{rgb.shape[1]}x{rgb.shape[0]}", self.spec)
        return RGBDFrame(rgb, depth, self.intrinsics, frame_id=f"{index:06d}", timestamp=stamp)

    def _warn(self, reason: str, message: str) -> None:
        self.stats.skip(reason, message)
        warnings.warn(message, stacklevel=3)


# ---------------------------------------------------------------------- decoding
def decode_color(msg: Any, source: Any = None) -> np.ndarray:
    """``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8) or ``CompressedImage`` -> ``uint8[H, W, 3]`` RGB."""
    if hasattr(msg, "format"):  # CompressedImage
        image = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise ImageReadError(f"cannot decode a compressed colour image (format {msg.format!r})", source)
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    encoding = str(msg.encoding).lower()
    if encoding not in COLOR_ENCODINGS:
        raise ImageReadError(f"unsupported colour encoding {msg.encoding!r} (supported: "
                             f"{', '.join(COLOR_ENCODINGS)})", source)
    channels, conversion = COLOR_ENCODINGS[encoding]
    pixels = _pixels(msg, np.dtype(np.uint8), channels, source)
    if conversion is None:
        return np.array(pixels)  # a writable copy, not a view of the message buffer
    return cv2.cvtColor(np.ascontiguousarray(pixels), conversion)


def decode_depth(msg: Any, depth_scale: float = 0.001, source: Any = None) -> np.ndarray:
    """Depth ``Image`` (16UC1 / mono16 in ``depth_scale`` metres per unit; 32FC1 metres) or
    ``compressedDepth`` -> ``float32[H, W]`` metres with 0 for no reading (NaN, inf, negatives)."""
    if hasattr(msg, "format"):
        return _decode_compressed_depth(msg, depth_scale, source)
    encoding = str(msg.encoding).lower()
    if encoding not in DEPTH_ENCODINGS:
        raise DepthError(f"unsupported depth encoding {msg.encoding!r} (supported: 16UC1, mono16, 32FC1)", source)
    dtype = DEPTH_ENCODINGS[encoding]
    if msg.is_bigendian:
        dtype = dtype.newbyteorder(">")
    values = _pixels(msg, dtype, 1, source)
    if dtype.kind == "u":
        return values.astype(np.float32) * np.float32(depth_scale)
    return _clean_metres(values.astype(np.float32))


def _decode_compressed_depth(msg: Any, depth_scale: float, source: Any) -> np.ndarray:
    # compressed_depth_image_transport: "<enc>; compressedDepth png" + 12-byte ConfigHeader
    # (int32 format, float32 depthQuantA, float32 depthQuantB) + PNG of uint16
    fmt = str(msg.format).lower()
    if "compresseddepth" not in fmt:
        raise DepthError(f"unsupported compressed depth format {msg.format!r} (expected compressedDepth png)", source)
    data = bytes(msg.data)
    if "rvl" in fmt:
        raise DepthError(f"unsupported compressedDepth format {msg.format!r} (only png)", source)
    image = cv2.imdecode(np.frombuffer(data[12:], np.uint8), cv2.IMREAD_UNCHANGED) if len(data) > 12 else None
    if image is None or image.dtype != np.uint16 or image.ndim != 2:
        raise DepthError(f"cannot decode a compressedDepth image (format {msg.format!r})", source)
    if fmt.startswith("32fc1"):
        quant_a, quant_b = np.frombuffer(data[4:12], "<f4")
        with np.errstate(divide="ignore"):
            metres = np.where(image > 0, quant_a / (image.astype(np.float32) - quant_b), 0.0)
        return _clean_metres(metres.astype(np.float32))
    return image.astype(np.float32) * np.float32(depth_scale)


def _clean_metres(depth: np.ndarray) -> np.ndarray:
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0)
    return np.ascontiguousarray(depth, dtype=np.float32)


def _pixels(msg: Any, dtype: np.dtype, channels: int, source: Any) -> np.ndarray:
    """The ``height x width x channels`` view of an Image's rows (rows may be padded to ``step``)."""
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    row = width * channels * dtype.itemsize
    data = np.frombuffer(bytes(msg.data) if not isinstance(msg.data, np.ndarray) else msg.data, np.uint8)
    if step < row or data.size < step * height or height == 0 or width == 0:
        raise ImageReadError(f"image data of {data.size} bytes do not hold {width}x{height} {msg.encoding} "
                             f"(step {step})", source)
    rows = data[: step * height].reshape(height, step)[:, :row]
    pixels = np.ascontiguousarray(rows).view(dtype).reshape(height, width, channels)
    pixels = pixels.astype(dtype.newbyteorder("="), copy=False)
    return pixels[..., 0] if channels == 1 else pixels


# ---------------------------------------------------------------------- topic heuristics
def _depth_score(topic: str) -> int:
    t = topic.lower()
    if "depth" not in t or "info" in t:
        return 0
    return 3 + ("aligned" in t) * 2 + ("image_raw" in t or "image_rect" in t)


def _color_score(topic: str) -> int:
    t = topic.lower()
    if "depth" in t or "infra" in t or "ir" in t.split("/"):
        return 0
    return 1 + 2 * any(k in t for k in ("color", "colour", "rgb")) + ("image_raw" in t or "image_rect" in t)


def _info_score(topic: str, color_topic: str) -> int:
    # the info of the colour camera: the longest common namespace with the colour topic
    parts, colour = topic.strip("/").split("/"), color_topic.strip("/").split("/")
    common = 0
    for a, b in zip(parts, colour):
        if a != b:
            break
        common += 1
    return 1 + 2 * common + ("depth" not in topic.lower() or "aligned" in topic.lower())


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text[:300]
