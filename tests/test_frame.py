"""Colour / depth readers, load_frame, frame folders, their errors, and a fuzz test of every reader."""

from __future__ import annotations

import importlib.util
import json
import os
import sys

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

from pomona.camera import Intrinsics  # noqa: E402
from pomona.data.frame import RGBDFrame  # noqa: E402
from pomona.data.io import load_frame, read_color, read_depth, read_frame_folder  # noqa: E402
from pomona.errors import (  # noqa: E402
    CameraError,
    DepthError,
    EmptyDatasetError,
    ImageReadError,
    PomonaError,
    SizeMismatchError,
)

RNG = np.random.default_rng(3)


def write_png(path, array):
    assert cv2.imwrite(str(path), array), path
    return path


def rgb_image(h=24, w=32):
    return RNG.integers(0, 256, (h, w, 3), dtype=np.uint8)


def mm_depth(h=24, w=32):
    depth = RNG.integers(300, 4000, (h, w)).astype(np.uint16)
    depth[::5, ::3] = 0
    return depth


# ---------------------------------------------------------------- colour
def test_read_color_returns_rgb_order(tmp_path):
    rgb = rgb_image()
    write_png(tmp_path / "c.png", rgb[:, :, ::-1])  # cv2 writes BGR
    out = read_color(tmp_path / "c.png")
    assert out.dtype == np.uint8 and out.shape == (24, 32, 3)
    np.testing.assert_array_equal(out, rgb)


def test_read_color_handles_grey_alpha_and_16_bit(tmp_path):
    grey = RNG.integers(0, 256, (10, 12), dtype=np.uint8)
    np.testing.assert_array_equal(read_color(write_png(tmp_path / "g.png", grey)), np.dstack([grey] * 3))
    bgra = RNG.integers(0, 256, (10, 12, 4), dtype=np.uint8)
    np.testing.assert_array_equal(read_color(write_png(tmp_path / "a.png", bgra)), bgra[:, :, 2::-1])
    bgr16 = RNG.integers(0, 65536, (10, 12, 3), dtype=np.uint16)
    expected = np.round(bgr16[:, :, ::-1] / 257.0).astype(np.uint8)
    np.testing.assert_array_equal(read_color(write_png(tmp_path / "c16.png", bgr16)), expected)


def test_read_color_jpeg(tmp_path):
    rgb = np.full((16, 16, 3), (200, 40, 90), np.uint8)
    cv2.imwrite(str(tmp_path / "c.jpg"), rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 98])
    out = read_color(tmp_path / "c.jpg")
    assert np.abs(out.astype(int) - rgb).max() <= 3


def test_read_color_errors_name_the_file(tmp_path):
    with pytest.raises(ImageReadError, match="nope.png: file not found"):
        read_color(tmp_path / "nope.png")
    with pytest.raises(ImageReadError, match="expected a file"):
        read_color(tmp_path)
    png = write_png(tmp_path / "full.png", rgb_image(64, 64)).read_bytes()
    (tmp_path / "cut.png").write_bytes(png[: len(png) // 2])
    with pytest.raises(ImageReadError, match="cut.png: truncated PNG"):
        read_color(tmp_path / "cut.png")
    ok, jpg = cv2.imencode(".jpg", rgb_image(64, 64))
    (tmp_path / "cut.jpg").write_bytes(jpg.tobytes()[: len(jpg) * 2 // 3])
    with pytest.raises(ImageReadError, match="cut.jpg: truncated JPEG"):
        read_color(tmp_path / "cut.jpg")
    (tmp_path / "text.png").write_bytes(b"hello, not an image")
    with pytest.raises(ImageReadError, match="text.png: cannot decode"):
        read_color(tmp_path / "text.png")
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(ImageReadError, match="empty"):
        read_color(tmp_path / "empty.png")


# ---------------------------------------------------------------- depth
def test_png_depth_is_millimetres_by_default_and_honours_scale(tmp_path):
    raw = mm_depth()
    path = write_png(tmp_path / "d.png", raw)
    depth = read_depth(path)
    assert depth.dtype == np.float32
    np.testing.assert_allclose(depth, raw.astype(np.float64) / 1000.0, rtol=1e-6)
    np.testing.assert_allclose(read_depth(path, scale=0.00025), raw * 0.00025, rtol=1e-6)
    np.testing.assert_allclose(read_depth(path, unit="100um"), raw * 1e-4, rtol=1e-6)
    assert (depth[::5, ::3] == 0).all()


def test_npy_depth_in_declared_unit_and_invalid_values_become_zero(tmp_path):
    metres = RNG.uniform(0.4, 3.0, (12, 9)).astype(np.float32)
    metres[0, :4] = [np.nan, -1.0, np.inf, -np.inf]
    np.save(tmp_path / "m.npy", metres)
    depth = read_depth(tmp_path / "m.npy")  # float data: metres by convention
    assert np.isfinite(depth).all() and (depth[0, :4] == 0).all()
    np.testing.assert_allclose(depth[1:], metres[1:])
    np.save(tmp_path / "cm.npy", (metres[1:] * 100).astype(np.float64))
    np.testing.assert_allclose(read_depth(tmp_path / "cm.npy", unit="cm"), metres[1:], rtol=1e-5)
    np.save(tmp_path / "mm.npy", mm_depth())
    np.testing.assert_allclose(read_depth(tmp_path / "mm.npy"), np.load(tmp_path / "mm.npy") / 1000.0, rtol=1e-6)


def test_float_tiff_and_exr_depth_in_metres(tmp_path):
    metres = RNG.uniform(0.4, 3.0, (12, 9)).astype(np.float32)
    metres[2, 2] = np.nan
    assert cv2.imwrite(str(tmp_path / "d.tiff"), metres)
    out = read_depth(tmp_path / "d.tiff")
    assert out[2, 2] == 0
    metres[2, 2] = 0
    np.testing.assert_array_equal(out, metres)
    write_exr(tmp_path / "d.exr", metres)
    np.testing.assert_array_equal(read_depth(tmp_path / "d.exr"), metres)
    openexr = pytest.importorskip("OpenEXR", reason="multi-channel EXR is written with the openexr package")
    grey = np.repeat(metres[:, :, None], 3, axis=2)
    grey[3, 3] = np.nan  # no reading, in every channel
    header = {"compression": openexr.ZIP_COMPRESSION, "type": openexr.scanlineimage}
    with openexr.File(header, {"RGB": grey}) as f:
        f.write(str(tmp_path / "grey.exr"))
    expected = metres.copy()
    expected[3, 3] = 0
    np.testing.assert_array_equal(read_depth(tmp_path / "grey.exr"), expected)
    grey[..., 1] += 0.5
    with openexr.File(header, {"RGB": grey}) as f:
        f.write(str(tmp_path / "colour.exr"))
    with pytest.raises(DepthError, match="colour.exr: depth must be a single-channel image"):
        read_depth(tmp_path / "colour.exr")


def write_exr(path, array):
    """OpenCV when it was built with OpenEXR, else the OpenEXR package."""
    if cv2.haveImageWriter(str(path)):
        assert cv2.imwrite(str(path), array)
        return path
    openexr = pytest.importorskip("OpenEXR", reason="neither OpenCV nor the openexr package can write .exr")
    with openexr.File({"compression": openexr.ZIP_COMPRESSION, "type": openexr.scanlineimage}, {"Z": array}) as f:
        f.write(str(path))
    return path


def test_kinect_mat_depth(tmp_path):
    scipy_io = pytest.importorskip("scipy.io", reason="scipy is needed for .mat depth")
    raw = mm_depth()
    scipy_io.savemat(tmp_path / "frame.mat", {"transformed_depth": raw, "color": rgb_image()})
    np.testing.assert_allclose(read_depth(tmp_path / "frame.mat"), raw / 1000.0, rtol=1e-6)
    scipy_io.savemat(tmp_path / "other.mat", {"a": raw, "b": raw})
    with pytest.raises(DepthError, match=r"other.mat: no variable 'transformed_depth'.*\['a', 'b'\]"):
        read_depth(tmp_path / "other.mat")


def test_corrupt_mat_files_are_errors_not_crashes(tmp_path):
    """An unknown element type segfaults scipy's compiled reader (checked: scipy 1.17); both must be errors."""
    scipy_io = pytest.importorskip("scipy.io", reason="scipy is needed for .mat depth")
    import io
    import struct

    buf = io.BytesIO()
    scipy_io.savemat(buf, {"transformed_depth": mm_depth(8, 8)})
    good = buf.getvalue()
    name = good.index(b"transformed_depth")
    assert struct.unpack("<II", good[name - 8 : name]) == (1, 17)  # miINT8 tag of the 17-byte name
    long_name = good[: name - 4] + struct.pack("<I", 0x1011) + good[name:]
    bad_type = bytearray(good)
    bad_type[name + 24] = 197  # the data element's type (miUINT16 = 4) -> no such type
    for blob, message in ((long_name, "runs past its end"), (bytes(bad_type), "unknown data type 197")):
        (tmp_path / "bad.mat").write_bytes(blob)
        with pytest.raises(DepthError, match=f"bad.mat: .*{message}"):
            read_depth(tmp_path / "bad.mat")


def test_mat_without_scipy_is_a_clear_error(tmp_path, monkeypatch):
    (tmp_path / "x.mat").write_bytes(b"MATLAB 5.0 MAT-file")
    monkeypatch.setitem(sys.modules, "scipy.io", None)
    monkeypatch.setitem(sys.modules, "scipy", None)
    with pytest.raises(DepthError, match="x.mat: reading .mat depth needs scipy"):
        read_depth(tmp_path / "x.mat")


def test_depth_errors(tmp_path):
    with pytest.raises(DepthError, match="d.png: file not found"):
        read_depth(tmp_path / "d.png")
    write_png(tmp_path / "u8.png", RNG.integers(0, 255, (8, 8), dtype=np.uint8))
    with pytest.raises(DepthError, match="u8.png: uint8 depth cannot hold metric depth"):
        read_depth(tmp_path / "u8.png")
    write_png(tmp_path / "rgb16.png", RNG.integers(0, 9000, (8, 8, 3)).astype(np.uint16))
    with pytest.raises(DepthError, match="single-channel"):
        read_depth(tmp_path / "rgb16.png")
    write_png(tmp_path / "metres_as_mm.png", RNG.integers(0, 4, (8, 8)).astype(np.uint16))
    with pytest.raises(DepthError, match="metres_as_mm.png: .*look like metres"):
        read_depth(tmp_path / "metres_as_mm.png")
    np.save(tmp_path / "mm_as_m.npy", RNG.uniform(400, 3000, (8, 8)).astype(np.float32))
    with pytest.raises(DepthError, match=r"mm_as_m.npy: depth reaches .* over 100 m is implausible"):
        read_depth(tmp_path / "mm_as_m.npy")
    write_png(tmp_path / "ok.png", mm_depth())
    with pytest.raises(DepthError, match="unknown depth unit 'furlong'"):
        read_depth(tmp_path / "ok.png", unit="furlong")
    with pytest.raises(DepthError, match="scale must be a positive"):
        read_depth(tmp_path / "ok.png", scale=-1)
    data = (tmp_path / "ok.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(data[:-30])
    with pytest.raises(DepthError, match="cut.png: truncated PNG"):
        read_depth(tmp_path / "cut.png")
    np.save(tmp_path / "cube.npy", np.ones((2, 3, 4), np.float32))
    with pytest.raises(DepthError, match="2-D"):
        read_depth(tmp_path / "cube.npy")
    (tmp_path / "zip.npy").write_bytes(b"PK\x03\x04 definitely not numpy")
    with pytest.raises(DepthError, match="zip.npy"):
        read_depth(tmp_path / "zip.npy")


def test_all_zero_depth_is_legal(tmp_path):
    write_png(tmp_path / "sky.png", np.zeros((8, 8), np.uint16))
    assert (read_depth(tmp_path / "sky.png") == 0).all()


# ---------------------------------------------------------------- frames
@pytest.fixture
def pair(tmp_path):
    rgb, raw = rgb_image(), mm_depth()
    write_png(tmp_path / "f_color.png", rgb[:, :, ::-1])
    write_png(tmp_path / "f_depth.png", raw)
    return tmp_path / "f_color.png", tmp_path / "f_depth.png", rgb, raw


def test_load_frame(pair, tmp_path):
    color_path, depth_path, rgb, raw = pair
    cam = Intrinsics(32, 24, 30.0, 30.0, 15.5, 11.5)
    cam.save(tmp_path / "intrinsics.json")
    for intrinsics in (cam, tmp_path / "intrinsics.json", str(tmp_path / "intrinsics.json")):
        frame = load_frame(color_path, depth_path, intrinsics)
        assert isinstance(frame, RGBDFrame) and frame.intrinsics == cam and frame.frame_id == "f_color"
        np.testing.assert_array_equal(frame.rgb, rgb)
        np.testing.assert_allclose(frame.depth, raw / 1000.0, rtol=1e-6)
    colour_only = load_frame(color_path)
    assert colour_only.depth is None and colour_only.intrinsics is None


def test_load_frame_size_mismatches(pair, tmp_path):
    color_path, depth_path, rgb, raw = pair
    small = raw[::2, ::2]
    write_png(tmp_path / "small.png", small)
    message = r"small.png: depth is 16x12 but the colour image .*f_color.png is 32x24"
    with pytest.raises(SizeMismatchError, match=message):
        load_frame(color_path, tmp_path / "small.png")
    frame = load_frame(color_path, tmp_path / "small.png", resize_depth=True)
    rows, cols = np.mgrid[0:24, 0:32]
    np.testing.assert_allclose(frame.depth, small[rows // 2, cols // 2] / 1000.0, rtol=1e-6)  # nearest neighbour
    Intrinsics(64, 48, 60.0, 60.0, 31.5, 23.5).save(tmp_path / "wrong.json")
    with pytest.raises(SizeMismatchError, match=r"wrong.json: intrinsics are for 64x48 but the colour image"):
        load_frame(color_path, depth_path, tmp_path / "wrong.json")
    with pytest.raises(SizeMismatchError, match="intrinsics are for 64x48"):
        load_frame(color_path, depth_path, Intrinsics(64, 48, 60.0, 60.0, 31.5, 23.5))
    with pytest.raises(CameraError):
        load_frame(color_path, depth_path, 42)


# ---------------------------------------------------------------- folders
def test_frame_folder_flat_layout_with_depth_unit_in_intrinsics(tmp_path):
    for stem in ("frame_10", "frame_2", "frame_1"):
        write_png(tmp_path / f"{stem}_color.png", rgb_image())
        write_png(tmp_path / f"{stem}_depth.png", mm_depth() // 10)  # centimetres
    write_png(tmp_path / "orphan_color.png", rgb_image())
    write_png(tmp_path / "frame_1_mask.png", np.zeros((24, 32), np.uint8))  # not colour, not depth
    cam = Intrinsics(32, 24, 30.0, 30.0, 15.5, 11.5)
    (tmp_path / "intrinsics.json").write_text(json.dumps({**cam.to_dict(), "depth_unit": "centimetre"}))
    frames = read_frame_folder(tmp_path)
    assert [p[0] for p in frames.pairs] == ["frame_1", "frame_2", "frame_10"]  # natural order
    assert [p.name for p in frames.unpaired] == ["orphan_color.png"]
    assert len(frames) == 3 and frames.intrinsics == cam
    frame = frames[1]
    raw = cv2.imread(str(tmp_path / "frame_2_depth.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(frame.depth, raw / 100.0, rtol=1e-6)
    assert frame.frame_id == "frame_2" and frame.intrinsics == cam
    assert [f.frame_id for f in frames] == ["frame_1", "frame_2", "frame_10"]
    with_orphan = read_frame_folder(tmp_path, require_depth=False)
    assert len(with_orphan) == 4 and with_orphan[[p[0] for p in with_orphan.pairs].index("orphan")].depth is None


def test_frame_folder_subfolder_layout(tmp_path):
    (tmp_path / "color").mkdir()
    (tmp_path / "depth").mkdir()
    write_png(tmp_path / "color" / "000.png", rgb_image())
    np.save(tmp_path / "depth" / "000.npy", mm_depth().astype(np.float32) / 1000)
    frames = read_frame_folder(tmp_path)
    assert len(frames) == 1 and frames.intrinsics is None
    assert frames[0].depth.max() > 0.3


def test_frame_folder_errors(tmp_path):
    with pytest.raises(ImageReadError, match="frame folder not found"):
        read_frame_folder(tmp_path / "absent")
    with pytest.raises(EmptyDatasetError, match="no colour/depth frame pairs"):
        read_frame_folder(tmp_path)
    write_png(tmp_path / "a_color.png", rgb_image())
    write_png(tmp_path / "a_depth.png", mm_depth())
    (tmp_path / "intrinsics.json").write_text("{broken")
    with pytest.raises(CameraError, match="intrinsics.json: malformed JSON"):
        read_frame_folder(tmp_path)


# ---------------------------------------------------------------- real data
KINECT_FOLDERS = ("azure-kinect-orchard", "azure-kinect-indoor")


@pytest.mark.realdata
@pytest.mark.parametrize("name", KINECT_FOLDERS)
def test_real_azure_kinect_frames_load_in_metres(shared_data, name):
    frames = read_frame_folder(shared_data / name)
    assert len(frames) >= 1
    for (stem, color_path, depth_path), frame in zip(frames.pairs, frames):
        assert frame.rgb.shape == (1080, 1920, 3) and frame.depth.shape == (1080, 1920)
        raw = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint16
        np.testing.assert_allclose(frame.depth, raw / 1000.0, rtol=1e-6)  # millimetres -> metres
        valid = frame.depth[frame.depth > 0]
        assert valid.size > 0.1 * frame.depth.size
        assert 0.3 <= valid.min() and valid.max() <= 10.0
        bgr = cv2.imread(str(color_path), cv2.IMREAD_COLOR)
        np.testing.assert_array_equal(frame.rgb, bgr[:, :, ::-1])
    if name == "azure-kinect-orchard":
        assert frames.intrinsics is not None and frames.intrinsics.size == (1920, 1080)


# ---------------------------------------------------------------- fuzz: only our errors escape
def _fuzz_samples(shared_root, scratch):
    """Small files cut from the real frames (synthetic ones without shared data), in every format."""
    import scipy.io

    folder = shared_root / "azure-kinect-orchard" if shared_root is not None else None
    if folder is not None:
        color = next(folder.glob("*_color.png"))
        bgr = cv2.imread(str(color))[500:564, 900:964]
        raw = cv2.imread(str(next(folder.glob("*_depth_mm.png"))), cv2.IMREAD_UNCHANGED)[500:564, 900:964]
    else:
        bgr, raw = rgb_image(64, 64), mm_depth(64, 64)
    samples = {
        ".png": cv2.imencode(".png", bgr)[1].tobytes(),
        ".jpg": cv2.imencode(".jpg", bgr)[1].tobytes(),
        "_depth.png": cv2.imencode(".png", raw)[1].tobytes(),
        ".tiff": cv2.imencode(".tiff", raw.astype(np.float32) / 1000)[1].tobytes(),
    }
    if cv2.haveImageWriter("x.exr") or importlib.util.find_spec("OpenEXR") is not None:
        samples[".exr"] = write_exr(scratch / "cut.exr", raw.astype(np.float32) / 1000).read_bytes()
    import io

    buf = io.BytesIO()
    np.save(buf, raw)
    samples[".npy"] = buf.getvalue()
    buf = io.BytesIO()
    scipy.io.savemat(buf, {"transformed_depth": raw})
    samples[".mat"] = buf.getvalue()
    samples["intrinsics.json"] = json.dumps(Intrinsics(64, 64, 60.0, 60.0, 31.5, 31.5).to_dict()).encode()
    if folder is not None:
        samples["intrinsics.json"] = (folder / "intrinsics.json").read_bytes()
        samples["full_color.png"] = color.read_bytes()  # one full-size real file as well
    return samples


def _read_any(path, name):
    if name.endswith("intrinsics.json"):
        return Intrinsics.load(path)
    if name.endswith((".npy", ".mat", ".tiff", ".exr", "_depth.png")):
        return read_depth(path)
    return read_color(path)


def test_fuzz_readers_with_random_and_mutated_real_files(request, tmp_path_factory):
    pytest.importorskip("scipy.io")
    try:
        shared_root = request.getfixturevalue("shared_data")
    except pytest.skip.Exception:
        shared_root = None  # still fuzz, on synthetic files
    samples = _fuzz_samples(shared_root, tmp_path_factory.mktemp("samples"))
    names = sorted(samples)
    folder = tmp_path_factory.mktemp("fuzz")

    examples = int(os.environ.get("POMONA_FUZZ_EXAMPLES", "60"))  # raise it locally for a longer hunt

    @settings(max_examples=examples, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(
        name=st.sampled_from(names),
        mode=st.sampled_from(["random", "truncate", "flip", "truncate+flip"]),
        data=st.data(),
    )
    def check(name, mode, data):
        original = samples[name]
        if mode == "random":
            blob = data.draw(st.binary(max_size=4096))
        else:
            blob = bytearray(original)
            if "flip" in mode:
                for _ in range(data.draw(st.integers(1, 8))):
                    pos = data.draw(st.integers(0, len(blob) - 1))
                    blob[pos] = data.draw(st.integers(0, 255))
            if "truncate" in mode:
                blob = blob[: data.draw(st.integers(0, len(blob) - 1))]
            blob = bytes(blob)
        path = folder / f"sample{name}"
        path.write_bytes(blob)
        try:
            result = _read_any(path, name)
        except PomonaError as exc:
            assert os.fspath(path) in str(exc)  # every message names the file
            return
        if isinstance(result, np.ndarray) and result.dtype == np.float32:
            assert np.isfinite(result).all() and (result >= 0).all()  # NaN never escapes
        elif isinstance(result, np.ndarray):
            assert result.dtype == np.uint8 and result.ndim == 3 and result.shape[2] == 3

    check()
    # load_frame over a mutated pair goes through the same readers: one smoke check of the wrapper
    (folder / "x_color.png").write_bytes(samples[".png"][:100])
    with pytest.raises(ImageReadError):
        load_frame(folder / "x_color.png")
