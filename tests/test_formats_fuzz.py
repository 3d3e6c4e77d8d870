"""Property test: random bytes and mutated files (truncated, byte-flipped, json keys deleted or retyped)
fed to every reader; only PomonaError may escape, from reading, decoding samples, info and writing."""

from __future__ import annotations

import copy
import json
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pomona.data.formats import load_dataset, write_coco
from pomona.data.info import dataset_info
from pomona.errors import PomonaError

from test_formats import VOC_XML, coco_fixture, rgb_image, write_png

# More examples for a deeper local run: POMONA_FUZZ_EXAMPLES=500 pytest tests/test_formats_fuzz.py
EXAMPLES = int(os.environ.get("POMONA_FUZZ_EXAMPLES", "30"))
SETTINGS = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                          HealthCheck.too_slow])


def exercise(path: Path, fmt: str, out_dir: Path, **kwargs) -> None:
    """Open, decode up to two samples, compute info and write COCO; only our errors may escape."""
    for given_format in (fmt, None):  # the named reader, then format detection
        try:
            ds = load_dataset(path, given_format, **kwargs)
            samples = [ds[i] for i in range(min(2, len(ds)))]
            dataset_info(ds)
            write_coco(samples, out_dir / "fuzz_out.json", categories=ds.categories)
        except PomonaError:
            pass


# ----------------------------------------------------------------------------- mutations
def _json_paths(obj, prefix=()):
    """Every (container path, key) in a JSON document."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield prefix, k
            yield from _json_paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:6]):
            yield prefix, i
            yield from _json_paths(v, prefix + (i,))


_JSON_JUNK = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True),
                       st.text(max_size=8), st.builds(list), st.builds(dict), st.builds(lambda: [[1, 2]]),
                       st.builds(lambda: {"size": [1]}))  # fresh containers: a shared {} could be put inside itself


@st.composite
def mutated_json(draw, document):
    doc = copy.deepcopy(document)
    paths = list(_json_paths(doc))
    for _ in range(draw(st.integers(1, 3))):
        if not paths:
            break
        prefix, key = paths[draw(st.integers(0, len(paths) - 1))]
        parent = doc
        try:
            for step in prefix:
                parent = parent[step]
            if draw(st.booleans()):
                del parent[key]
            else:
                parent[key] = draw(_JSON_JUNK)
        except (KeyError, IndexError, TypeError):
            continue
    return json.dumps(doc, allow_nan=True).encode()


@st.composite
def mutated_bytes(draw, data: bytes):
    kind = draw(st.sampled_from(["truncate", "flip", "insert"]))
    if kind == "truncate":
        return data[: draw(st.integers(0, max(len(data) - 1, 0)))]
    buf = bytearray(data)
    for _ in range(draw(st.integers(1, 8))):
        pos = draw(st.integers(0, max(len(buf) - 1, 0)))
        if kind == "flip" and buf:
            buf[pos] ^= 1 << draw(st.integers(0, 7))
        else:
            buf[pos:pos] = draw(st.binary(min_size=1, max_size=4))
    return bytes(buf)


def any_mutation(data: bytes, document=None):
    options = [mutated_bytes(data), st.binary(max_size=600)]
    if document is not None:
        options.append(mutated_json(document))
    return st.one_of(*options)


# ----------------------------------------------------------------------------- COCO
@pytest.fixture(scope="module")
def coco_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("coco")
    src = coco_fixture(folder)
    return folder, src.read_bytes()


@SETTINGS
@given(data=st.data())
def test_coco_reader_only_raises_pomona_errors(coco_dir, data):
    folder, original = coco_dir
    blob = data.draw(any_mutation(original, json.loads(original)))
    (folder / "mutant.json").write_bytes(blob)
    exercise(folder / "mutant.json", "coco", folder)
    exercise(folder / "mutant.json", "coco", folder, box_to_mask="ellipse")


@SETTINGS
@given(data=st.data())
def test_coco_images_mutated(coco_dir, data):
    folder, _ = coco_dir
    image = folder / "images" / "im1.png"
    original = image.read_bytes()
    try:
        image.write_bytes(data.draw(mutated_bytes(original)))
        exercise(folder / "ann.json", "coco", folder)
    finally:
        image.write_bytes(original)


@pytest.fixture(scope="module")
def applebbch_val(shared_data):
    path = shared_data / "applebbch81" / "val.json"
    doc = json.loads(path.read_text())
    small = dict(doc, images=doc["images"][:3], annotations=[a for a in doc["annotations"] if a["image_id"] <= 3])
    return path.parent, small


@settings(max_examples=max(EXAMPLES // 2, 5), deadline=None, suppress_health_check=list(HealthCheck))
@given(data=st.data())
def test_real_coco_mutated(applebbch_val, tmp_path_factory, data):
    root, doc = applebbch_val
    folder = tmp_path_factory.mktemp("realcoco", numbered=True)
    blob = data.draw(any_mutation(json.dumps(doc).encode(), doc))
    (folder / "val.json").write_bytes(blob)
    exercise(folder / "val.json", "coco", folder, image_root=root / "images")


# ----------------------------------------------------------------------------- Labelme
@pytest.fixture(scope="module")
def labelme_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("labelme")
    write_png(folder / "a.png", rgb_image())
    doc = {"shapes": [
        {"label": "apple", "points": [[5, 5], [25, 5], [25, 20]], "shape_type": "polygon", "group_id": 1},
        {"label": "apple", "points": [[30, 5], [35, 5], [35, 20]], "shape_type": "polygon", "group_id": 1},
        {"label": "apple", "points": [[40, 20], [40, 29]], "shape_type": "circle"},
        {"label": "leaf", "points": [[30, 30], [10, 40]], "shape_type": "rectangle"}],
        "imagePath": "a.png", "imageHeight": 48, "imageWidth": 64, "imageData": None}
    return folder, doc


@SETTINGS
@given(data=st.data())
def test_labelme_reader_only_raises_pomona_errors(labelme_dir, data):
    folder, doc = labelme_dir
    (folder / "mutant.json").write_bytes(data.draw(any_mutation(json.dumps(doc).encode(), doc)))
    exercise(folder / "mutant.json", "labelme", folder)
    exercise(folder, "labelme", folder, box_to_mask="ellipse")


# ----------------------------------------------------------------------------- VOC
@pytest.fixture(scope="module")
def voc_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("voc")
    write_png(folder / "a.png", rgb_image())
    return folder, VOC_XML.format(name="a.png", w=64, h=48).encode()


@SETTINGS
@given(data=st.data())
def test_voc_reader_only_raises_pomona_errors(voc_dir, data):
    folder, original = voc_dir
    (folder / "a.xml").write_bytes(data.draw(any_mutation(original)))
    exercise(folder / "a.xml", "voc", folder)
    exercise(folder, "voc", folder)


@pytest.fixture(scope="module")
def kinect_dir(shared_data, tmp_path_factory):
    src = shared_data / "azure-kinect-orchard"
    folder = tmp_path_factory.mktemp("kinect")
    for p in src.iterdir():
        if not p.name.endswith(("_boxes.xml", "_instances.png", "_instances.json")):
            os.symlink(p, folder / p.name)
    return src, folder


@settings(max_examples=max(EXAMPLES // 3, 5), deadline=None, suppress_health_check=list(HealthCheck))
@given(data=st.data())
def test_real_voc_and_label_png_mutated(kinect_dir, data):
    src, folder = kinect_dir
    xml = next(src.glob("*_boxes.xml"))
    target = data.draw(st.sampled_from(["_boxes.xml", "_instances.png", "_instances.json"]))
    for suffix in ("_boxes.xml", "_instances.png", "_instances.json"):
        original = (src / xml.name.replace("_boxes.xml", suffix)).read_bytes()
        blob = data.draw(any_mutation(original)) if suffix == target else original
        (folder / xml.name.replace("_boxes.xml", suffix)).write_bytes(blob)
    exercise(folder, "voc", folder)
    exercise(folder, "label_png", folder)


# ----------------------------------------------------------------------------- YOLO
@pytest.fixture(scope="module")
def yolo_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("yolo")
    write_png(folder / "images" / "train" / "a.png", rgb_image())
    (folder / "labels" / "train").mkdir(parents=True)
    label = b"0 0.25 0.5 0.25 0.5\n1 0.5 0.25 0.75 0.25 0.75 0.75\n"
    data_yaml = b"path: .\ntrain: images/train\nval: images/train\nnames:\n  0: apple\n  1: leaf\nnc: 2\n"
    return folder, label, data_yaml


@SETTINGS
@given(data=st.data())
def test_yolo_reader_only_raises_pomona_errors(yolo_dir, data):
    folder, label, data_yaml = yolo_dir
    which = data.draw(st.sampled_from(["label", "yaml"]))
    (folder / "labels" / "train" / "a.txt").write_bytes(data.draw(any_mutation(label)) if which == "label" else label)
    (folder / "data.yaml").write_bytes(data.draw(any_mutation(data_yaml)) if which == "yaml" else data_yaml)
    exercise(folder / "data.yaml", "yolo", folder)
    exercise(folder, "yolo", folder, split="val")


# ----------------------------------------------------------------------------- label PNG
@pytest.fixture(scope="module")
def label_png_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("labelpng")
    labels = np.zeros((48, 64), np.uint8)
    labels[5:15, 10:20] = 1
    labels[20:40, 30:35] = 2
    write_png(folder / "images" / "a.png", rgb_image())
    write_png(folder / "masks" / "a.png", labels)
    return folder, (folder / "masks" / "a.png").read_bytes(), {"labels": {"1": "apple", "2": "leaf"}}


@SETTINGS
@given(data=st.data())
def test_label_png_reader_only_raises_pomona_errors(label_png_dir, data):
    folder, png, mapping = label_png_dir
    which = data.draw(st.sampled_from(["png", "json"]))
    (folder / "masks" / "a.png").write_bytes(data.draw(any_mutation(png)) if which == "png" else png)
    mapping_bytes = json.dumps(mapping).encode()
    (folder / "masks" / "a.json").write_bytes(
        data.draw(any_mutation(mapping_bytes, mapping)) if which == "json" else mapping_bytes)
    exercise(folder, "label_png", folder)
