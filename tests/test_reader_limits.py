"""Bounded resources (issue 15 parts 3-4): small crafted files refused with our errors before they cost
memory or time, every limit overridable (raise it and the same file loads)."""

from __future__ import annotations

import io
import json
import os
import pickle
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from pomona.data.formats import load_dataset, read_label_image, write_coco
from pomona.data.frame import RGBDFrame
from pomona.data.io import load_frame, read_color, read_depth
from pomona.data.limits import DEFAULT_LIMITS, ENV_VARS, Limits, get_limits, set_limits, use_limits
from pomona.data.sample import Instances, Sample
from pomona.errors import (
    AnnotationError,
    ConfigError,
    DataError,
    DepthError,
    ImageReadError,
    SizeMismatchError,
)

from test_formats import H, W, coco_fixture, rgb_image, write_png

needs_dev_zero = pytest.mark.skipif(not os.path.exists("/dev/zero"), reason="no /dev/zero here")


@pytest.fixture(autouse=True)
def _clean_limits(monkeypatch):
    for var in ENV_VARS.values():
        monkeypatch.delenv(var, raising=False)
    set_limits()
    yield
    set_limits()


def png_with_header(width: int, height: int, bit_depth: int = 8, colour_type: int = 0) -> bytes:
    """A tiny PNG whose IHDR declares ``width x height`` (the image data is a few bytes)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, colour_type, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))
            + chunk(b"IEND", b""))


def coco_doc(tmp_path: Path, image: dict, anns=(), name: str = "ann.json") -> Path:
    doc = {"images": [dict({"id": 1, "file_name": "a.png", "width": W, "height": H}, **image)],
           "annotations": list(anns), "categories": [{"id": 1, "name": "apple"}]}
    path = tmp_path / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc))
    return path


def mm_png(path: Path) -> Path:
    return write_png(path, np.full((H, W), 1500, np.uint16))


# ----------------------------------------------------------------------------- limits themselves
def test_limits_defaults_env_set_and_block(monkeypatch):
    assert get_limits() == DEFAULT_LIMITS
    assert (DEFAULT_LIMITS.max_image_pixels, DEFAULT_LIMITS.max_instances) == (2**27, 10_000)
    monkeypatch.setenv("POMONA_MAX_IMAGE_PIXELS", "3e8")
    monkeypatch.setenv("POMONA_MAX_INSTANCES", "20_000")
    monkeypatch.setenv("POMONA_ALLOW_OUTSIDE_ROOT", "yes")
    assert get_limits() == Limits(max_image_pixels=300_000_000, max_instances=20_000, allow_outside_root=True)
    previous = set_limits(max_classes=5)
    assert previous.max_instances == 20_000 and get_limits().max_classes == 5
    with use_limits(max_classes=7) as inner:
        assert inner.max_classes == 7 and get_limits().max_classes == 7
    assert get_limits().max_classes == 5
    set_limits()
    monkeypatch.setenv("POMONA_MAX_INSTANCES", "lots")
    with pytest.raises(ConfigError, match="POMONA_MAX_INSTANCES: must be a positive integer"):
        get_limits()
    monkeypatch.delenv("POMONA_MAX_INSTANCES")
    with pytest.raises(ConfigError, match="unknown limit 'max_apples'"):
        DEFAULT_LIMITS.replace(max_apples=3)
    with pytest.raises(ConfigError, match="positive integer"):
        Limits(max_instances=0)


# ----------------------------------------------------------------------------- paths and special files
def run_bounded(code: str, timeout: float = 120) -> list:
    """Run ``code`` in a subprocess limited to 4 GB of address space and ``timeout`` seconds (a reader that
    regressed into reading /dev/zero or a pipe fails the test instead of filling the machine); the code
    appends ``(exception type name, message)`` pairs to ``results``, returned here."""
    import resource
    import subprocess
    import sys

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))

    script = ("import json, sys\nresults = []\ndef attempt(f):\n    try:\n        f()\n        results.append(['ok', ''])\n"
              "    except Exception as e:\n        results.append([type(e).__name__, str(e)])\n" + code
              + "\nprint(json.dumps(results))\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=timeout,
                          preexec_fn=limit, cwd=os.path.dirname(__file__))
    assert done.returncode == 0, done.stderr[-2000:]
    return [tuple(r) for r in json.loads(done.stdout.strip().splitlines()[-1])]


@needs_dev_zero
def test_coco_depth_file_dev_zero_absolute_is_outside_the_root_and_not_a_regular_file(tmp_path):
    write_png(tmp_path / "a.png", rgb_image())
    path = coco_doc(tmp_path, {"depth_file": "/dev/zero"})
    with pytest.raises(AnnotationError, match=r"ann\.json: image 1 depth_file '/dev/zero' lies outside the dataset root"):
        load_dataset(path)
    os.symlink("/dev/zero", tmp_path / "d.png")  # inside the root, but a link to a device
    linked = coco_doc(tmp_path, {"depth_file": "d.png"}, name="linked.json")
    results = run_bounded(f"""
from pomona.data.formats import load_dataset
from pomona.data.io import read_depth
attempt(lambda: load_dataset({os.fspath(path)!r}, allow_outside_root=True)[0])  # trusted path, still a device
attempt(lambda: load_dataset({os.fspath(linked)!r})[0])
attempt(lambda: read_depth("/dev/zero"))
attempt(lambda: load_dataset("/dev/zero", "coco"))
""")
    assert results[0] == ("DepthError", "/dev/zero: file is not a regular file (a device, pipe or socket); refusing to read it")
    assert results[1][0] == "DepthError" and results[1][1].endswith("d.png: file is not a regular file (a device, "
                                                                    "pipe or socket); refusing to read it")
    assert results[2][0] == "DepthError" and "not a regular file" in results[2][1]
    assert results[3][0] == "AnnotationError" and "not a regular file" in results[3][1]


@needs_dev_zero
def test_coco_image_symlinked_to_dev_zero(tmp_path):
    os.symlink("/dev/zero", tmp_path / "a.png")
    path = coco_doc(tmp_path, {})
    nosize = coco_doc(tmp_path, {"width": None, "height": None}, name="nosize.json")
    results = run_bounded(f"""
from pomona.data.formats import load_dataset
attempt(lambda: load_dataset({os.fspath(path)!r})[0])
attempt(lambda: load_dataset({os.fspath(nosize)!r}))  # the header is read at open
""")
    assert results[0][0] == "ImageReadError" and results[0][1].endswith("a.png: file is not a regular file (a device, "
                                                                        "pipe or socket); refusing to read it")
    assert results[1][0] == "ImageReadError" and "not a regular file" in results[1][1]


def test_fifo_is_refused_instead_of_blocking(watched_fifo):
    with pytest.raises(ImageReadError, match="not a regular file"):
        read_color(watched_fifo("pipe.png"))


def test_coco_paths_escaping_the_dataset_root(tmp_path):
    outside = write_png(tmp_path / "elsewhere" / "a.png", rgb_image())
    data = tmp_path / "data"
    write_png(data / "images" / "a.png", rgb_image())
    for name in ("../../elsewhere/a.png", os.fspath(outside)):
        path = coco_doc(data / "annotations", {"file_name": name})
        with pytest.raises(AnnotationError, match=r"file_name .* lies outside the dataset root"):
            load_dataset(path)
        assert load_dataset(path, allow_outside_root=True)[0].image.shape == (H, W, 3)
        with use_limits(allow_outside_root=True):
            assert load_dataset(path)[0].image.shape == (H, W, 3)
    mm_png(tmp_path / "elsewhere" / "d.png")
    path = coco_doc(data / "annotations", {"file_name": "../images/a.png", "depth_file": "../../elsewhere/d.png"})
    with pytest.raises(AnnotationError, match="depth_file '../../elsewhere/d.png' lies outside"):
        load_dataset(path)
    # one level above the json's folder is the dataset root: annotations/ + images/ loads as before
    path = coco_doc(data / "annotations", {"file_name": "../images/a.png"})
    assert load_dataset(path)[0].image.shape == (H, W, 3)


def test_labelme_and_voc_paths_escaping_the_root(tmp_path):
    write_png(tmp_path / "x" / "a.png", rgb_image())
    lm = tmp_path / "set" / "ann" / "a.json"
    lm.parent.mkdir(parents=True)
    lm.write_text(json.dumps({"shapes": [], "imagePath": "../../x/a.png", "imageHeight": H, "imageWidth": W}))
    with pytest.raises(AnnotationError, match="imagePath '../../x/a.png' lies outside the dataset root"):
        load_dataset(lm)
    assert load_dataset(lm, allow_outside_root=True)[0].image.shape == (H, W, 3)
    xml = tmp_path / "voc" / "Annotations" / "a.xml"
    xml.parent.mkdir(parents=True)
    xml.write_text(f"<annotation><filename>{tmp_path / 'x' / 'a.png'}</filename>"
                   f"<size><width>{W}</width><height>{H}</height></size></annotation>")
    with pytest.raises(AnnotationError, match="<filename> .* lies outside the dataset root"):
        load_dataset(xml)
    assert load_dataset(xml, allow_outside_root=True)[0].image.shape == (H, W, 3)


# ----------------------------------------------------------------------------- file sizes
def test_file_size_limits_checked_before_reading(tmp_path):
    mm_png(tmp_path / "d.png")
    write_png(tmp_path / "a.png", rgb_image())
    size = (tmp_path / "d.png").stat().st_size
    with pytest.raises(DepthError, match=r"d\.png: file is .* bytes, over the limit max_depth_bytes = 100; "
                                         r"raise it with POMONA_MAX_DEPTH_BYTES"):
        read_depth(tmp_path / "d.png", limits={"max_depth_bytes": 100})
    assert read_depth(tmp_path / "d.png", limits={"max_depth_bytes": size}).shape == (H, W)
    with pytest.raises(ImageReadError, match="over the limit max_image_bytes"):
        load_frame(tmp_path / "a.png", tmp_path / "d.png", limits={"max_image_bytes": 100})
    path = coco_doc(tmp_path, {"depth_file": "d.png"})
    with pytest.raises(AnnotationError, match=r"ann\.json: annotation file is .* over the limit max_annotation_bytes"):
        load_dataset(path, limits={"max_annotation_bytes": 50})
    ds = load_dataset(path, limits={"max_depth_bytes": 100})
    with pytest.raises(DepthError, match="max_depth_bytes"):
        ds[0]  # the dataset keeps the limits it was opened with
    assert load_dataset(path)[0].depth.shape == (H, W)


# ----------------------------------------------------------------------------- pixels
def test_huge_png_header_is_refused_before_decoding_by_every_reader(tmp_path):
    (tmp_path / "huge.png").write_bytes(png_with_header(100_000, 100_000))  # cv2.error inside OpenCV today
    (tmp_path / "big.png").write_bytes(png_with_header(20_000, 20_000, 16))  # OpenCV would allocate 800 MB
    for name in ("huge.png", "big.png"):
        with pytest.raises(ImageReadError, match=rf"{name}: label image header declares .* over the limit max_image_pixels"):
            read_label_image(tmp_path / name)
        with pytest.raises(ImageReadError, match=rf"{name}: image header declares"):
            read_color(tmp_path / name)
        with pytest.raises(DepthError, match=rf"{name}: depth image header declares"):
            read_depth(tmp_path / name)
    with pytest.raises(ImageReadError, match=r"huge\.png: cannot decode label image"):  # no cv2.error escapes
        read_label_image(tmp_path / "huge.png", Limits(max_image_pixels=2**40))
    folder = tmp_path / "lp"
    write_png(folder / "images" / "a.png", rgb_image())
    (folder / "masks").mkdir()
    (folder / "masks" / "a.png").write_bytes(png_with_header(100_000, 100_000))
    with pytest.raises(ImageReadError, match="header declares 100000x100000"):
        load_dataset(folder)
    (tmp_path / "zero.png").write_bytes(png_with_header(0, 10))
    with pytest.raises(ImageReadError, match=r"zero\.png: image is empty \(0x10 pixels\)"):
        read_color(tmp_path / "zero.png")


def test_pixel_limit_is_overridable(tmp_path):
    path = write_png(tmp_path / "a.png", rgb_image())
    with pytest.raises(ImageReadError, match="64x48 = 3,072 pixels|declares 64x48"):
        read_color(path, limits={"max_image_pixels": 1000})
    assert read_color(path, limits={"max_image_pixels": W * H}).shape == (H, W, 3)
    with use_limits(max_image_pixels=1000):
        with pytest.raises(ImageReadError):
            read_color(path)


def test_labelme_declaring_60000_squared_is_refused_at_open(tmp_path):
    shapes = [{"label": "apple", "shape_type": "polygon", "points": [[1, 1], [50, 1], [50, 40]]}] * 400
    path = tmp_path / "big.json"
    path.write_text(json.dumps({"shapes": shapes, "imagePath": "gone.png", "imageHeight": 60000,
                                "imageWidth": 60000}))
    assert path.stat().st_size < 40_000
    with pytest.raises(AnnotationError, match=r"big\.json: declared image .* is 60000x60000 = 3,600,000,000 pixels"):
        load_dataset(path)
    # a size that passes the pixel limit still has 400 masks of it to fill: the mask limit refuses
    path.write_text(json.dumps({"shapes": shapes, "imagePath": "gone.png", "imageHeight": 10000,
                                "imageWidth": 10000}))
    with pytest.raises(AnnotationError, match=r"400 instance masks of 10000x10000 .* max_mask_pixels"):
        load_dataset(path)
    ds = load_dataset(path, limits={"max_mask_pixels": 400 * 10000 * 10000})  # raised: opens (nothing decoded)
    assert len(ds.records[0]["boxes"]) == 400
    ds._loader.limits = DEFAULT_LIMITS  # write_coco makes the masks from records: checked again there
    with pytest.raises(AnnotationError, match="max_mask_pixels"):
        write_coco(ds, tmp_path / "out.json", categories=["apple"])


def test_labelme_declared_size_must_agree_with_the_image(tmp_path):
    write_png(tmp_path / "a.png", rgb_image())
    path = tmp_path / "a.json"
    path.write_text(json.dumps({"shapes": [], "imagePath": "a.png", "imageHeight": 4800, "imageWidth": 6400}))
    with pytest.raises(SizeMismatchError, match=r"a\.json: imageWidth x imageHeight is 6400x4800 but the image a\.png is 64x48"):
        load_dataset(path)


def test_npy_depth_declaring_a_huge_shape(tmp_path):
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f4", "fortran_order": False, "shape": (200_000, 200_000)})
    (tmp_path / "huge.npy").write_bytes(header.getvalue() + b"\0" * 64)
    with pytest.raises(DepthError, match=r"huge\.npy: depth array is 200000x200000 .* max_image_pixels"):
        read_depth(tmp_path / "huge.npy")
    np.save(tmp_path / "ok.npy", np.full((H, W), 1.5, np.float32))
    with pytest.raises(DepthError, match="max_image_pixels"):
        read_depth(tmp_path / "ok.npy", limits={"max_image_pixels": 100})
    assert read_depth(tmp_path / "ok.npy").shape == (H, W)


def test_mat_zlib_bomb_stops_at_the_depth_byte_limit(tmp_path):
    pytest.importorskip("scipy")
    inner = struct.pack("<II", 14, 2_000_000) + b"\0" * 2_000_000  # a 2 MB matrix element of zeros
    body = zlib.compress(inner, 9)
    data = b"MATLAB 5.0 MAT-file".ljust(116, b" ") + b"\0" * 8 + struct.pack("<H", 0x0100) + b"IM"
    data += struct.pack("<II", 15, len(body)) + body
    (tmp_path / "bomb.mat").write_bytes(data)
    assert len(data) < 10_000
    with pytest.raises(DepthError, match=r"bomb\.mat: compressed \.mat data expands past the limit max_depth_bytes"):
        read_depth(tmp_path / "bomb.mat", limits={"max_depth_bytes": 1_000_000})
    with pytest.raises(DepthError, match=r"bomb\.mat: corrupt"):  # raised: the structure check goes on
        read_depth(tmp_path / "bomb.mat", limits={"max_depth_bytes": 3_000_000})


# ----------------------------------------------------------------------------- instances and classes
def test_label_png_with_40000_ids_refused_before_masks(tmp_path):
    labels = np.arange(1, 200 * 200 + 1, dtype=np.uint16).reshape(200, 200)  # 1.6 GB of masks
    folder = tmp_path / "lp"
    write_png(folder / "images" / "a.png", rgb_image(h=200, w=200))
    write_png(folder / "masks" / "a.png", labels)
    with pytest.raises(AnnotationError, match=r"a\.png: 40,000 instances in one image, over the limit max_instances = 10,000"):
        load_dataset(folder)
    ds = load_dataset(folder, limits={"max_instances": 40_000, "max_mask_pixels": 40_000 * 200 * 200})
    assert len(ds.records[0]["boxes"]) == 40_000  # opened with the limits raised (masks not decoded here)
    with pytest.raises(AnnotationError, match="max_mask_pixels"):
        load_dataset(folder, limits={"max_instances": 40_000})


def test_int32_tiff_and_colour_label_images_with_too_many_ids(tmp_path):
    ok, buf = cv2.imencode(".tiff", np.arange(1, 150 * 150 + 1, dtype=np.int32).reshape(150, 150))
    assert ok
    (tmp_path / "ids.tiff").write_bytes(buf.tobytes())
    with pytest.raises(AnnotationError, match=r"ids\.tiff: 22,500 instances"):
        read_label_image(tmp_path / "ids.tiff")
    with use_limits(max_instances=22_500):
        assert len(np.unique(read_label_image(tmp_path / "ids.tiff"))) == 22_500
    codes = np.arange(1, 120 * 120 + 1, dtype=np.uint32).reshape(120, 120)
    colour = np.stack([codes & 255, (codes >> 8) & 255, codes >> 16], axis=2).astype(np.uint8)
    write_png(tmp_path / "colour.png", colour)
    with pytest.raises(AnnotationError, match=r"colour\.png: 14,400 instances"):
        read_label_image(tmp_path / "colour.png")
    ids = read_label_image(tmp_path / "colour.png", Limits(max_instances=14_400))
    assert ids[0, 0] == 1 and ids[-1, -1] == 14_400 and len(np.unique(ids)) == 14_400  # first-appearance order


def test_coco_instances_and_mask_memory_limits(tmp_path):
    path = coco_fixture(tmp_path)  # 2 annotations per image, with masks
    with pytest.raises(AnnotationError, match="2 instances in one image, over the limit max_instances = 1"):
        load_dataset(path, limits={"max_instances": 1})
    with pytest.raises(AnnotationError, match=r"2 instance masks of 64x48 would take 6,144 bytes"):
        load_dataset(path, limits={"max_mask_pixels": 6000})
    assert load_dataset(path, limits={"max_instances": 2, "max_mask_pixels": 6144})[0].instances.masks.shape == (2, H, W)
    ds = load_dataset(path, limits={"max_instances": 2})
    restored = pickle.loads(pickle.dumps(ds))  # DataLoader workers get the limits with the dataset
    assert restored._loader.limits.max_instances == 2


@pytest.mark.parametrize("cls", ["1000000000", "1e9", "1e300", "99999999999999999999999"])
def test_yolo_folder_huge_class_id(tmp_path, cls):
    write_png(tmp_path / "images" / "a.png", rgb_image())
    (tmp_path / "labels").mkdir()
    (tmp_path / "labels" / "a.txt").write_text(f"{cls} 0.5 0.5 0.2 0.2\n")
    with pytest.raises(AnnotationError, match=r"a\.txt: line 1"):
        load_dataset(tmp_path)
    (tmp_path / "classes.txt").write_text("apple\n")
    with pytest.raises(AnnotationError, match=r"a\.txt: line 1"):
        load_dataset(tmp_path)


def test_yolo_class_limit_is_overridable(tmp_path):
    write_png(tmp_path / "images" / "a.png", rgb_image())
    (tmp_path / "labels").mkdir()
    (tmp_path / "labels" / "a.txt").write_text("20000 0.5 0.5 0.2 0.2\n")
    with pytest.raises(AnnotationError, match="class id 20000 .* over the limit max_classes = 10,000"):
        load_dataset(tmp_path)
    ds = load_dataset(tmp_path, limits={"max_classes": 20_001})
    assert len(ds.categories) == 20_001 and ds.records[0]["labels"].tolist() == [20_000]


# ----------------------------------------------------------------------------- integers, scales, empty images
def test_write_coco_attribute_outside_int64_is_a_data_error(tmp_path):
    write_png(tmp_path / "a.png", rgb_image())
    path = coco_doc(tmp_path, {}, [{"id": 1, "image_id": 1, "category_id": 1, "bbox": [1, 1, 5, 5],
                                    "big": 2**64, "fine": 2**63 - 1}])
    ds = load_dataset(path)
    with pytest.raises(DataError, match=r"out\.json: image 1 annotation 1 attribute 'big' holds the integer "
                                        r"18446744073709551616, outside int64"):
        write_coco(ds, tmp_path / "out.json", categories=ds.categories)
    sample = Sample(rgb_image(), Instances(np.array([[1, 1, 5, 5]]), np.array([0]), None, [{"fine": 2**63 - 1}]))
    write_coco([sample], tmp_path / "ok.json", categories=["apple"])
    assert json.loads((tmp_path / "ok.json").read_text())["annotations"][0]["fine"] == 2**63 - 1


def test_voc_difficult_outside_int64_names_file_and_field(tmp_path):
    write_png(tmp_path / "a.png", rgb_image())
    (tmp_path / "a.xml").write_text(
        f"<annotation><filename>a.png</filename><size><width>{W}</width><height>{H}</height></size>"
        "<object><name>apple</name><difficult>99999999999999999999</difficult>"
        "<bndbox><xmin>2</xmin><ymin>2</ymin><xmax>9</xmax><ymax>9</ymax></bndbox></object></annotation>")
    with pytest.raises(AnnotationError, match=r"a\.xml: object #0 \(apple\) <difficult> must be an integer within int64"):
        load_dataset(tmp_path / "a.xml")


def test_json_with_an_integer_too_long_to_convert(tmp_path):
    (tmp_path / "a.json").write_text('{"images": [{"id": ' + "9" * 5000 + "}], \"annotations\": []}")
    with pytest.raises(AnnotationError, match=r"a\.json: malformed JSON"):
        load_dataset(tmp_path / "a.json", "coco")


def test_depth_scale_must_keep_depth_finite(tmp_path):
    path = mm_png(tmp_path / "d.png")
    for scale in (1e-320, 1e300, 1e-39):  # OverflowError / NaN + inf pixels today
        with pytest.raises(DepthError, match=r"d\.png: depth scale .* outside the range float32 depth can hold"):
            read_depth(path, scale=scale)
    with pytest.raises(DepthError, match="overflow float32"):
        read_depth(path, scale=1e36)  # 1500 * 1e36 is inf in float32
    np.save(tmp_path / "f.npy", np.full((H, W), 2.0e5, np.float32))
    with pytest.raises(DepthError, match="overflow float32"):
        read_depth(tmp_path / "f.npy", scale=1e34)
    depth = read_depth(path, scale=0.00025)
    assert np.isfinite(depth).all() and depth.max() == pytest.approx(0.375)


def test_empty_images_are_image_read_errors():
    with pytest.raises(ImageReadError, match=r"colour image is empty \(0x0 pixels\)"):
        RGBDFrame(rgb=np.zeros((0, 0, 3), np.uint8))
    with pytest.raises(ImageReadError, match="empty"):
        RGBDFrame(rgb=np.zeros((5, 0, 3), np.uint8))


# ----------------------------------------------------------------------------- paths that cannot be looked up
LONG_NAME = "a" * 5000 + ".png"  # stat() fails with ENAMETOOLONG (errno 36), not FileNotFoundError


def test_paths_too_long_to_stat_are_annotation_errors_naming_the_file(tmp_path):
    write_png(tmp_path / "images" / "a.png", rgb_image())
    path = coco_doc(tmp_path / "coco", {"file_name": LONG_NAME})
    with pytest.raises(AnnotationError, match=r"ann\.json: cannot read image 0 file_name '.*\.png' \(File name"):
        load_dataset(path)
    lm = tmp_path / "lm" / "a.json"
    lm.parent.mkdir()
    lm.write_text(json.dumps({"shapes": [], "imagePath": LONG_NAME, "imageHeight": H, "imageWidth": W}))
    with pytest.raises(AnnotationError, match=r"a\.json: cannot read imagePath '.*' \(File name too long\)"):
        load_dataset(lm)
    xml = tmp_path / "voc" / "a.xml"
    xml.parent.mkdir()
    xml.write_text(f"<annotation><filename>{LONG_NAME}</filename>"
                   f"<size><width>{W}</width><height>{H}</height></size></annotation>")
    with pytest.raises(AnnotationError, match=r"a\.xml: cannot read <filename> image '.*' \(File name too long\)"):
        load_dataset(xml)


def test_is_regular_file_tells_absent_from_unreadable(tmp_path):
    from pomona.data.limits import is_regular_file

    write_png(tmp_path / "a.png", rgb_image())
    assert is_regular_file(tmp_path / "a.png") and not is_regular_file(tmp_path / "b.png")
    assert not is_regular_file(tmp_path / "a.png" / "x.png") and not is_regular_file(tmp_path)  # ENOTDIR, folder
    with pytest.raises(AnnotationError, match=r"src\.json: cannot read image '.*\.\.\..*aaa\.png' \(File name"):
        is_regular_file(tmp_path / LONG_NAME, what="image", source="src.json")
    with pytest.raises(AnnotationError, match=r"src\.json: invalid path"):
        is_regular_file("a\0b.png", what="image", source="src.json")


# ----------------------------------------------------------------------------- integers too large for a float
def test_integers_too_large_for_a_float_are_data_errors(tmp_path):
    write_png(tmp_path / "a.png", rgb_image())
    lm = tmp_path / "a.json"
    lm.write_text('{"imagePath": "a.png", "imageHeight": %d, "imageWidth": %d, "shapes": [{"label": "apple", '
                  '"shape_type": "polygon", "points": [[1, 1], [%s, 1], [5, 5]]}]}' % (H, W, "9" * 400))
    with pytest.raises(AnnotationError, match=r"a\.json: .*must be finite, got <an integer of 400 digits>"):
        load_dataset(lm)
    path = mm_png(tmp_path / "d.png")
    with pytest.raises(DepthError, match=r"d\.png: depth scale is too large \(<an integer of 401 digits>\)"):
        read_depth(path, scale=10**400)
    with pytest.raises(DepthError, match="depth scale is too large"):
        load_frame(tmp_path / "a.png", path, depth_scale=10**400)


def test_frame_folder_depth_scale_too_large_for_a_float_is_a_camera_error(tmp_path):
    from pomona.data.io import read_frame_folder
    from pomona.errors import CameraError

    write_png(tmp_path / "f_color.png", rgb_image())
    mm_png(tmp_path / "f_depth.png")
    (tmp_path / "intrinsics.json").write_text(
        '{"width": %d, "height": %d, "fx": 50, "fy": 50, "cx": 32, "cy": 24, "depth_scale": %s}' % (W, H, "1" * 400))
    with pytest.raises(CameraError, match=r"intrinsics\.json: depth_scale in the intrinsics file is too large"):
        read_frame_folder(tmp_path)


# ----------------------------------------------------------------------------- YOLO data yaml
def yolo_yaml(tmp_path: Path, text: str) -> Path:
    write_png(tmp_path / "images" / "a.png", rgb_image())
    path = tmp_path / "data.yaml"
    path.write_text("path: .\ntrain: images\n" + text)
    return path


def test_yolo_data_yaml_size_is_capped_before_parsing(tmp_path):
    import time

    from pomona.data.formats.yolo import MAX_DATA_YAML_BYTES

    names = "".join(f"  - c{i}\n" for i in range(1_000_000))  # 7 MB: > 10 s in yaml.safe_load
    path = yolo_yaml(tmp_path, "names:\n" + names)
    start = time.process_time()
    with pytest.raises(AnnotationError, match=r"data\.yaml: data yaml is over 1,048,576 bytes .*MAX_DATA_YAML_BYTES"):
        load_dataset(path)
    assert time.process_time() - start < 1.0 and MAX_DATA_YAML_BYTES == 1 << 20


def test_yolo_data_yaml_names_are_bounded_by_max_classes(tmp_path):
    path = yolo_yaml(tmp_path, "names: [" + ", ".join(f"c{i}" for i in range(20_000)) + "]\n")
    with pytest.raises(AnnotationError, match=r"data\.yaml: 20,000 categories, over the limit max_classes"):
        load_dataset(path)
    path.write_text("path: .\ntrain: images\nnames: {" + ", ".join(f"{i}: c{i}" for i in range(20_000)) + "}\n")
    with pytest.raises(AnnotationError, match="20,000 categories"):
        load_dataset(path)
    assert len(load_dataset(path, limits={"max_classes": 20_000}).categories) == 20_000


def test_yolo_data_yaml_nodes_are_bounded_before_loading(tmp_path):
    """A data yaml under the byte cap can still hold 500,000 one-letter names (a flow list; over 10 s of
    CPU in the Python loader): refused from the node count in one streaming pass, raised with max_classes."""
    path = yolo_yaml(tmp_path, "names: [" + ",".join("a" * 500_000) + "]\n")
    assert path.stat().st_size < (1 << 20)
    with pytest.raises(AnnotationError, match=r"data\.yaml: data yaml holds over 50,000 YAML nodes"):
        load_dataset(path)
    path.write_text("path: .\ntrain: images\nnames: [" + ", ".join(f"c{i}" for i in range(12_000)) + "]\n")
    with pytest.raises(AnnotationError, match="12,000 categories"):  # within the nodes, over max_classes
        load_dataset(path)


def test_yolo_image_folder_that_cannot_be_listed_is_a_data_error(tmp_path):
    """An image folder whose listing fails (here a name too long for the file system; for a user without
    permission, PermissionError) is a DataError naming it, not an OSError from deep inside pathlib."""
    (tmp_path / "labels").mkdir()
    folder = tmp_path / ("x" * 300)  # ENAMETOOLONG on every common file system
    from pomona.data.formats.yolo import _images_in

    with pytest.raises(DataError, match="cannot list the image folder"):
        _images_in(folder, recursive=True)


def test_yolo_image_folder_walk_is_bounded(tmp_path, monkeypatch):
    """A split entry may name any folder (``train: /`` walked the whole file system for minutes): the
    recursive listing stops at MAX_FOLDER_ENTRIES entries with a DataError; the env var raises it."""
    from pomona.data.formats.yolo import _images_in

    for i in range(12):
        write_png(tmp_path / f"im{i}.png", rgb_image())
    monkeypatch.setenv("POMONA_MAX_FOLDER_ENTRIES", "10")
    with pytest.raises(DataError, match="over 10 entries"):
        _images_in(tmp_path, recursive=True)
    monkeypatch.setenv("POMONA_MAX_FOLDER_ENTRIES", "100")
    assert len(_images_in(tmp_path, recursive=True)) == 12


def test_yolo_data_yaml_aliases_are_refused(tmp_path):
    # 10 lines that expand to 9**9 items: repr() of it for the 'nc' message never finished
    lines = ["a0: &a0 [1, 1, 1, 1, 1, 1, 1, 1, 1]"]
    lines += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]" for i in range(1, 9)]
    path = yolo_yaml(tmp_path, "\n".join(lines) + "\nnames: [apple]\nnc: *a8\n")
    with pytest.raises(AnnotationError, match=r"data\.yaml: malformed YAML at line 4 .*aliases"):
        load_dataset(path)
    path.write_text("path: .\ntrain: images\nnames: &n [apple]\nval: *n\n")
    with pytest.raises(AnnotationError, match="aliases"):
        load_dataset(path)
    path.write_text("path: .\ntrain: images\nnames: [apple]\nnc: 1\n")  # anchors-free yamls still load
    assert load_dataset(path).categories == ["apple"]


def test_error_messages_show_huge_values_in_bounded_time():
    import time

    from pomona.data.formats._common import _short
    from pomona.errors import short_repr

    bomb: list = [1] * 9
    for _ in range(9):
        bomb = [bomb] * 9  # 9**10 leaves, all shared: repr() would build ~30 GB of text
    start = time.process_time()
    assert _short(bomb).startswith("[[[[") and len(_short(bomb)) <= 40
    assert short_repr(10**5000) == "<an integer of 5001 digits>"
    assert short_repr({i: i for i in range(100_000)}) == "{0: 0, 1: 1, 2: 2, 3: 3, ...}"
    assert short_repr(b"x" * 10**7, 20).startswith("b'xxx") and len(short_repr("y" * 10**7)) <= 40
    assert time.process_time() - start < 1.0
