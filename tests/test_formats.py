"""Dataset readers and the COCO writer: round trips, small files written here, the real data, every error."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO

from pomona.data.formats import CLIP_TOLERANCE_PX, decode_attribute_mask, detect_format, load_dataset, write_coco
from pomona.data.sample import Instances, Sample
from pomona.errors import (
    AnnotationError,
    ConfigError,
    DataError,
    EmptyDatasetError,
    ImageReadError,
    PomonaError,
    SizeMismatchError,
)
from pomona.ops.masks import masks_to_boxes

H, W = 48, 64


def write_png(path: Path, image: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".png", image)
    assert ok
    path.write_bytes(buf.tobytes())
    return path


def rgb_image(seed: int = 0, h: int = H, w: int = W) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)


def disk(cx: float, cy: float, r: float, h: int = H, w: int = W) -> np.ndarray:
    yy, xx = np.mgrid[:h, :w]
    return (xx + 0.5 - cx) ** 2 + (yy + 0.5 - cy) ** 2 <= r * r


# ----------------------------------------------------------------------------- COCO
def coco_fixture(tmp_path: Path) -> Path:
    """Two images; polygons, compressed RLE, uncompressed RLE, box-only and a crowd annotation;
    non-contiguous category ids."""
    for i in (1, 2):
        write_png(tmp_path / "images" / f"im{i}.png", rgb_image(i))
    m_rle = disk(40, 20, 9)
    compressed = mask_utils.encode(np.asfortranarray(m_rle.astype(np.uint8)))
    compressed["counts"] = compressed["counts"].decode()
    m_unc = disk(15, 30, 7)
    flat = m_unc.astype(np.uint8).flatten(order="F")
    changes = np.flatnonzero(np.diff(np.concatenate([[0], flat, [2]])))  # run starts (first run is zeros)
    counts = np.diff(np.concatenate([[0], changes])).tolist()
    counts = counts[:-1] + [len(flat) - sum(counts[:-1])] if counts else [len(flat)]
    unc = {"size": [H, W], "counts": [int(c) for c in counts]}
    assert mask_utils.decode(mask_utils.frPyObjects(unc, H, W)).astype(bool).tolist() == m_unc.tolist()
    doc = {
        "images": [
            {"id": 10, "file_name": "im1.png", "width": W, "height": H},
            {"id": 20, "file_name": "im2.png", "width": W, "height": H},
        ],
        "annotations": [
            {"id": 1, "image_id": 10, "category_id": 3, "bbox": [5, 5, 20, 15], "area": 150, "iscrowd": 0,
             "segmentation": [[5, 5, 25, 5, 25, 20, 5, 20]], "picking_point": [15.0, 12.0]},
            {"id": 2, "image_id": 10, "category_id": 7, "bbox": list(mask_utils.toBbox(compressed)),
             "iscrowd": 0, "segmentation": compressed},
            {"id": 3, "image_id": 20, "category_id": 3, "bbox": list(mask_utils.toBbox(
                mask_utils.frPyObjects(unc, H, W))), "iscrowd": 1, "segmentation": unc},
            {"id": 4, "image_id": 20, "category_id": 7, "bbox": [30.5, 2.25, 10, 12.5], "iscrowd": 0,
             "segmentation": [[30.5, 2.25, 40.5, 2.25, 40.5, 14.75, 30.5, 14.75, 35, 8]]},
        ],
        "categories": [{"id": 7, "name": "leaf"}, {"id": 3, "name": "apple"}],
    }
    path = tmp_path / "ann.json"
    path.write_text(json.dumps(doc))
    return path


def coco_anns_by_key(path: Path):
    coco = COCO(str(path))
    out = {}
    for ann in coco.dataset["annotations"]:
        img = coco.imgs[ann["image_id"]]
        out[(img["file_name"], tuple(np.round(ann["bbox"], 3)))] = (
            coco.annToMask(ann), coco.cats[ann["category_id"]]["name"], ann["category_id"], ann.get("iscrowd", 0))
    return coco, out


def test_coco_round_trip_equal_as_pycocotools_reads_it(tmp_path):
    src = coco_fixture(tmp_path)
    ds = load_dataset(src)
    assert ds.format == "coco" and ds.has_masks and len(ds) == 2
    assert ds.categories == ["apple", "leaf"] and ds.category_ids == [3, 7]  # ordered by id
    out = tmp_path / "out" / "rt.json"
    counts = write_coco(ds, out, categories=ds.categories)
    assert counts == {"images": 2, "annotations": 4}
    coco_a, anns_a = coco_anns_by_key(src)
    coco_b, anns_b = coco_anns_by_key(out)
    assert set(anns_a) == set(anns_b)
    for key, (mask, name, cid, crowd) in anns_a.items():
        mask_b, name_b, cid_b, crowd_b = anns_b[key]
        assert np.array_equal(mask, mask_b), key
        assert (name, cid, crowd) == (name_b, cid_b, crowd_b)
    assert {c["id"]: c["name"] for c in coco_a.dataset["categories"]} == {
        c["id"]: c["name"] for c in coco_b.dataset["categories"]}
    assert [(i["id"], i["file_name"], i["width"], i["height"]) for i in coco_a.dataset["images"]] == [
        (i["id"], i["file_name"], i["width"], i["height"]) for i in coco_b.dataset["images"]]
    extra = [a for a in coco_b.dataset["annotations"] if "picking_point" in a]
    assert len(extra) == 1 and extra[0]["picking_point"] == [15.0, 12.0]


def test_coco_reader_decodes_boxes_masks_and_images(tmp_path):
    ds = load_dataset(coco_fixture(tmp_path))
    s = ds[0]
    assert s.image.shape == (H, W, 3) and s.image_id == 10
    assert np.array_equal(s.image, cv2.cvtColor(rgb_image(1), cv2.COLOR_BGR2RGB))  # RGB order
    np.testing.assert_allclose(s.instances.boxes[0], [5, 5, 25, 20])  # xywh -> xyxy
    assert s.instances.labels.tolist() == [0, 1]
    assert np.array_equal(s.instances.masks[1], disk(40, 20, 9))
    s2 = ds[1]
    assert np.array_equal(s2.instances.masks[0], disk(15, 30, 7))
    assert s2.instances.attributes[0]["iscrowd"] == 1
    # records carry sizes and boxes without any decoding
    assert ds.records[1]["boxes"].shape == (2, 4) and ds.records[1]["width"] == W


def test_coco_boxes_only_and_write_with_attributes_and_depth(tmp_path):
    write_png(tmp_path / "a.png", rgb_image())
    depth_mm = np.full((H, W), 1234, np.uint16)
    depth_mm[:4] = 0
    write_png(tmp_path / "a_depth.png", depth_mm)
    intr = {"width": W, "height": H, "fx": 50.0, "fy": 50.0, "cx": 32.0, "cy": 24.0}
    doc = {"images": [{"id": 1, "file_name": "a.png", "width": W, "height": H, "depth_file": "a_depth.png",
                       "depth_unit": "mm", "intrinsics": intr}],
           "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "bbox": [1, 2, 10, 10], "segmentation": []}],
           "categories": [{"id": 1, "name": "apple"}]}
    (tmp_path / "b.json").write_text(json.dumps(doc))
    ds = load_dataset(tmp_path / "b.json")
    assert not ds.has_masks and ds.masks_derived is None
    s = ds[0]
    assert s.instances.masks is None
    assert s.depth.dtype == np.float32 and s.depth[10, 10] == pytest.approx(1.234) and s.depth[0, 0] == 0
    assert s.intrinsics.fx == 50.0 and s.intrinsics.size == (W, H)
    # synthetic-generator style attributes survive the writer
    amodal = disk(20, 20, 6)
    s.instances.attributes[0].update(center_3d=np.array([0.1, 0.2, 1.3], np.float32), radius=np.float32(0.04),
                                     amodal_segmentation=amodal, pickable=np.bool_(True), occluders=[1, 2],
                                     visible_fraction=0.75, not_json=object())
    s.instances.masks = disk(6, 7, 5)[None]
    write_coco([s], tmp_path / "o.json", categories=["apple"])
    out = json.loads((tmp_path / "o.json").read_text())
    ann, img = out["annotations"][0], out["images"][0]
    assert ann["center_3d"] == pytest.approx([0.1, 0.2, 1.3]) and ann["radius"] == pytest.approx(0.04)
    assert ann["pickable"] is True and ann["occluders"] == [1, 2] and "not_json" not in ann
    assert np.array_equal(mask_utils.decode({"size": ann["amodal_segmentation"]["size"],
                                             "counts": ann["amodal_segmentation"]["counts"].encode()}), amodal)
    assert np.array_equal(mask_utils.decode({"size": ann["segmentation"]["size"],
                                             "counts": ann["segmentation"]["counts"].encode()}), disk(6, 7, 5))
    assert ann["area"] == int(disk(6, 7, 5).sum())
    back = load_dataset(tmp_path / "o.json")[0].instances.attributes[0]
    assert np.array_equal(decode_attribute_mask(back["amodal_segmentation"], H, W), amodal)
    with pytest.raises(AnnotationError, match="runs add up"):
        decode_attribute_mask({"size": [H, W], "counts": [3]}, H, W)
    assert img["depth_file"] == "a_depth.png" and img["intrinsics"]["fx"] == 50.0


def test_write_coco_with_images_reads_back(tmp_path):
    image = rgb_image(5)
    depth = np.full((H, W), 0.8, np.float32)
    inst = Instances(np.array([[2, 3, 20, 30]], np.float32), np.array([0]), disk(11, 16, 8)[None])
    sample = Sample(image, inst, depth=depth, image_id=7, file_name="sub/x.png")
    write_coco([sample], tmp_path / "w" / "d.json", categories=["apple"], write_images=True)
    back = load_dataset(tmp_path / "w" / "d.json")[0]
    assert np.array_equal(back.image, image)
    assert np.allclose(back.depth, 0.8) and back.image_id == 7
    assert np.array_equal(back.instances.masks, inst.masks)


def test_box_to_mask_ellipse_inside_box_with_quarter_pi_area(tmp_path):
    write_png(tmp_path / "a.png", rgb_image(h=200, w=300))
    boxes = [[10, 20, 60, 50], [100.5, 40.25, 80.3, 120.7], [250, 150, 50, 50], [0, 0, 33, 17]]
    doc = {"images": [{"id": 1, "file_name": "a.png", "width": 300, "height": 200}],
           "annotations": [{"id": k + 1, "image_id": 1, "category_id": 1, "bbox": b} for k, b in enumerate(boxes)],
           "categories": [{"id": 1, "name": "apple"}]}
    (tmp_path / "a.json").write_text(json.dumps(doc))
    ds = load_dataset(tmp_path / "a.json", box_to_mask="ellipse")
    assert ds.has_masks and ds.masks_derived == "ellipse"
    s = ds[0]
    assert all(a["mask_derived"] for a in s.instances.attributes)
    tight = masks_to_boxes(s.instances.masks)
    for (x, y, w, h), t, mask in zip(boxes, tight, s.instances.masks):
        assert t[0] >= np.floor(x) and t[1] >= np.floor(y) and t[2] <= np.ceil(x + w) and t[3] <= np.ceil(y + h)
        assert mask.sum() == pytest.approx(np.pi / 4 * w * h, rel=0.03)
    # written COCO says so, and reads back as derived
    write_coco(ds, tmp_path / "d.json", categories=ds.categories)
    out = json.loads((tmp_path / "d.json").read_text())
    assert out["info"]["pomona"]["masks_derived"] == "ellipse"
    assert all(a["mask_derived"] is True for a in out["annotations"])
    again = load_dataset(tmp_path / "d.json")
    assert again.masks_derived == "ellipse" and again.has_masks
    assert np.array_equal(again[0].instances.masks, s.instances.masks)


def test_partial_masks_round_trip_keeps_box_only_annotations(tmp_path):
    write_png(tmp_path / "a.png", rgb_image())
    doc = {"images": [{"id": 1, "file_name": "a.png", "width": W, "height": H}],
           "annotations": [
               {"id": 1, "image_id": 1, "category_id": 1, "bbox": [5, 5, 20, 15],
                "segmentation": [[5, 5, 25, 5, 25, 20, 5, 20]]},
               {"id": 2, "image_id": 1, "category_id": 1, "bbox": [30, 10, 10, 10], "segmentation": []}],
           "categories": [{"id": 1, "name": "apple"}]}
    (tmp_path / "a.json").write_text(json.dumps(doc))
    ds = load_dataset(tmp_path / "a.json")
    assert not ds.has_masks
    s = ds[0]
    assert s.instances.attributes[1]["mask_missing"] and not s.instances.masks[1].any()
    write_coco(ds, tmp_path / "b.json", categories=ds.categories)
    anns = json.loads((tmp_path / "b.json").read_text())["annotations"]
    assert anns[1]["segmentation"] == [] and "mask_missing" not in anns[1]
    assert np.array_equal(COCO(str(tmp_path / "b.json")).annToMask(anns[0]),
                          COCO(str(tmp_path / "a.json")).annToMask(doc["annotations"][0]))


# ----------------------------------------------------------------------------- Labelme
def test_labelme_polygon_rectangle_circle_group_and_embedded_image(tmp_path):
    image = rgb_image(3)
    ok, buf = cv2.imencode(".png", image)
    shapes = [
        {"label": "apple", "points": [[5, 5], [25, 5], [25, 20], [5, 20]], "shape_type": "polygon", "group_id": None},
        {"label": "apple", "points": [[40, 20], [40, 29]], "shape_type": "circle"},
        {"label": "leaf", "points": [[30, 30], [10, 40]], "shape_type": "rectangle"},
        {"label": "apple", "points": [[50, 2], [60, 2], [60, 8]], "shape_type": "polygon", "group_id": 4},
        {"label": "apple", "points": [[50, 12], [60, 12], [60, 18]], "shape_type": "polygon", "group_id": 4},
        {"label": "apple", "points": [[3, 3]], "shape_type": "point"},
    ]
    doc = {"version": "5.2.1", "shapes": shapes, "imagePath": "missing.png", "imageHeight": H, "imageWidth": W,
           "imageData": base64.b64encode(buf.tobytes()).decode()}
    (tmp_path / "x.json").write_text(json.dumps(doc))
    assert detect_format(tmp_path / "x.json") == "labelme" and detect_format(tmp_path) == "labelme"
    ds = load_dataset(tmp_path)
    assert ds.categories == ["apple", "leaf"] and not ds.has_masks  # the rectangle is a box label
    assert "1 shape" in ds.warnings[0]
    s = ds[0]
    assert np.array_equal(s.image, cv2.cvtColor(image, cv2.COLOR_BGR2RGB))  # from imageData
    np.testing.assert_allclose(s.instances.boxes, [[5, 5, 25, 20], [31, 11, 49, 29], [10, 30, 30, 40],
                                                   [50, 2, 60, 18]], atol=1e-4)
    assert s.instances.labels.tolist() == [0, 0, 1, 0]
    masks = s.instances.masks
    assert s.instances.attributes[2]["mask_missing"]
    assert abs(int(masks[1].sum()) - np.pi * 81) < 0.08 * np.pi * 81
    assert masks[3][2:9].any() and masks[3][12:19].any() and not masks[3][10].any()  # two merged parts
    ds_e = load_dataset(tmp_path / "x.json", box_to_mask="ellipse")
    assert ds_e.has_masks and ds_e[0].instances.attributes[2]["mask_derived"]
    assert ds_e[0].instances.attributes[0].get("mask_derived") is None


# ----------------------------------------------------------------------------- VOC
VOC_XML = """<annotation><folder>VOC</folder><filename>{name}</filename>
<size><width>{w}</width><height>{h}</height><depth>3</depth></size>
<object><name>apple</name><pose>Unspecified</pose><truncated>0</truncated><difficult>1</difficult>
<bndbox><xmin>11</xmin><ymin>6</ymin><xmax>30</xmax><ymax>25</ymax></bndbox></object>
<object><name>leaf</name><bndbox><xmin>40</xmin><ymin>1</ymin><xmax>64</xmax><ymax>48</ymax></bndbox></object>
</annotation>"""


def test_voc_standard_tree(tmp_path):
    (tmp_path / "Annotations").mkdir()
    write_png(tmp_path / "JPEGImages" / "a.png", rgb_image())
    (tmp_path / "Annotations" / "a.xml").write_text(VOC_XML.format(name="a.png", w=W, h=H))
    assert detect_format(tmp_path) == "voc"
    ds = load_dataset(tmp_path)
    s = ds[0]
    np.testing.assert_allclose(s.instances.boxes, [[10, 5, 30, 25], [39, 0, 64, 48]])  # 1-based -> edges
    assert s.instances.labels.tolist() == [0, 1] and ds.categories == ["apple", "leaf"]
    assert s.instances.attributes[0] == {"difficult": 1, "truncated": 0, "pose": "Unspecified"}
    with pytest.raises(AnnotationError, match="unknown category 'leaf'"):
        load_dataset(tmp_path, categories=["apple"])


def test_real_azure_kinect_voc_bbox_variant(shared_data):
    folder = shared_data / "azure-kinect-orchard"
    xml = next(folder.glob("*_boxes.xml"))
    ds = load_dataset(xml)
    assert ds.format == "voc" and len(ds) == 1
    rec = ds.records[0]
    assert len(rec["boxes"]) == 28 and (rec["width"], rec["height"]) == (1920, 1080)
    # the csv twin holds idx,x,y,w,h: the <bbox> variant is x, y, x+w, y+h
    rows = np.array([[float(v) for v in ln.split(",")[1:5]] for ln in
                     next(folder.glob("*_boxes.csv")).read_text().splitlines() if ln.strip()])
    np.testing.assert_allclose(rec["boxes"], np.c_[rows[:, :2], rows[:, :2] + rows[:, 2:]])
    tags = [a["tag"] for a in rec["attributes"]]
    assert "BALL_060" in tags and "BALL_120" in tags
    spheres = [a for a in rec["attributes"] if "diameter_mm" in a]
    assert sorted(a["diameter_mm"] for a in spheres) == [60.0, 120.0]
    assert ds.categories == ["apple", "reference_sphere"]
    sample = ds[0]
    valid = sample.depth[sample.depth > 0]
    assert sample.image.shape == (1080, 1920, 3) and 0.2 < np.median(valid) < 3.0
    assert sample.intrinsics is not None and sample.intrinsics.size == (1920, 1080)


def test_real_azure_kinect_label_png(shared_data):
    folder = shared_data / "azure-kinect-orchard"
    ds = load_dataset(folder, "label_png")
    voc = load_dataset(folder, "voc")
    s = ds[0]
    assert len(s.instances) == 28 and ds.has_masks
    assert [a["tag"] for a in s.instances.attributes] == [a["tag"] for a in voc.records[0]["attributes"]]
    # label k = k-th object of the xml, mask = mask AND box: every mask lies inside its xml box
    tight = masks_to_boxes(s.instances.masks)
    box = voc.records[0]["boxes"]
    assert (tight[:, :2] >= box[:, :2] - 1).all() and (tight[:, 2:] <= box[:, 2:] + 1).all()


def test_real_applebbch81_val(shared_data):
    ds = load_dataset(shared_data / "applebbch81" / "val.json")
    assert len(ds) == 229 and sum(len(r["boxes"]) for r in ds.records) == 1817
    assert ds.categories == ["apple"] and not ds.has_masks
    s = ds[0]
    assert s.image.shape == (640, 640, 3) and s.instances.masks is None


# ----------------------------------------------------------------------------- YOLO
def test_yolo_yaml_boxes_and_polygons(tmp_path):
    root = tmp_path / "yolo"
    write_png(root / "images" / "train" / "a.png", rgb_image(h=40, w=80))
    write_png(root / "images" / "train" / "b.png", rgb_image(h=40, w=80))  # no label file: background
    write_png(root / "images" / "val" / "c.png", rgb_image(h=40, w=80))
    (root / "labels" / "train").mkdir(parents=True)
    (root / "labels" / "val").mkdir(parents=True)
    (root / "labels" / "train" / "a.txt").write_text("0 0.25 0.5 0.25 0.5\n\n1 0.5 0.25 0.75 0.25 0.75 0.75\n")
    (root / "labels" / "val" / "c.txt").write_text("1 0.5 0.5 1.0 1.0\n")
    (root / "data.yaml").write_text("path: .\ntrain: images/train\nval: images/val\nnames:\n  0: apple\n  1: leaf\n")
    ds = load_dataset(root / "data.yaml")
    assert ds.categories == ["apple", "leaf"] and len(ds) == 2 and not ds.has_masks
    np.testing.assert_allclose(ds.records[0]["boxes"], [[10, 10, 30, 30], [40, 10, 60, 30]])
    assert ds.records[1]["boxes"].shape == (0, 4)
    s = ds[0]
    assert s.instances.attributes[0]["mask_missing"]
    tri = s.instances.masks[1]
    assert tri.sum() == pytest.approx(0.5 * 20 * 20, rel=0.1) and not tri[:, :40].any()
    val = load_dataset(root, split="val")  # the folder's data.yaml
    np.testing.assert_allclose(val.records[0]["boxes"], [[0, 0, 80, 40]])
    with pytest.raises(ConfigError, match="no 'test' split"):
        load_dataset(root / "data.yaml", split="test")


def test_yolo_folder_with_classes_txt(tmp_path):
    write_png(tmp_path / "images" / "a.png", rgb_image())
    (tmp_path / "labels").mkdir()
    (tmp_path / "labels" / "a.txt").write_text("0 0.1 0.1 0.5 0.1 0.5 0.5 0.1 0.5\n")
    (tmp_path / "classes.txt").write_text("apple\n")
    ds = load_dataset(tmp_path)
    assert ds.format == "yolo" and ds.has_masks and ds.categories == ["apple"]
    m = ds[0].instances.masks[0]
    assert masks_to_boxes(m[None])[0].tolist() == pytest.approx([6, 5, 32, 24], abs=1)


# ----------------------------------------------------------------------------- label PNG
def test_label_png_minneapple_layout(tmp_path):
    labels = np.zeros((H, W), np.uint16)
    labels[5:15, 10:20] = 1
    labels[20:40, 30:35] = 7
    labels[0:3, 60:64] = 300
    write_png(tmp_path / "images" / "a.png", rgb_image())
    write_png(tmp_path / "masks" / "a.png", labels)
    write_png(tmp_path / "images" / "b.png", rgb_image(1))
    write_png(tmp_path / "masks" / "b.png", np.zeros((H, W), np.uint8))
    assert detect_format(tmp_path) == "label_png"
    ds = load_dataset(tmp_path)
    assert ds.categories == ["apple"] and ds.has_masks
    np.testing.assert_allclose(ds.records[0]["boxes"], [[10, 5, 20, 15], [30, 20, 35, 40], [60, 0, 64, 3]])
    s = ds[0]
    for k, v in enumerate([1, 7, 300]):
        assert np.array_equal(s.instances.masks[k], labels == v)
    assert len(ds[1].instances) == 0 and ds[1].instances.masks.shape == (0, H, W)
    (tmp_path / "masks" / "a.json").write_text(json.dumps({"1": "apple", "7": "leaf", "300": "apple"}))
    ds2 = load_dataset(tmp_path)
    assert ds2.categories == ["apple", "leaf"] and ds2.records[0]["labels"].tolist() == [0, 1, 0]
    (tmp_path / "masks" / "a.json").write_text(json.dumps({"1": "apple"}))
    with pytest.raises(AnnotationError, match="label 7 is not in"):
        load_dataset(tmp_path)


# ----------------------------------------------------------------------------- errors
def _coco(tmp_path: Path, **changes) -> Path:
    write_png(tmp_path / "a.png", rgb_image())
    doc = {"images": [{"id": 1, "file_name": "a.png", "width": W, "height": H}],
           "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "bbox": [1, 2, 10, 10]}],
           "categories": [{"id": 1, "name": "apple"}]}
    doc.update(changes)
    path = tmp_path / "e.json"
    path.write_text(json.dumps(doc))
    return path


def test_error_malformed_json_names_file_line_and_column(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text('{"images": [\n  {"id": 1,, }]}')
    with pytest.raises(AnnotationError) as info:
        load_dataset(path, "coco")
    assert str(path) in str(info.value) and "line 2 column" in str(info.value)


def test_error_malformed_xml_and_yaml(tmp_path):
    (tmp_path / "a.xml").write_text("<annotation><object><name>x</name>\n</annotation>")
    with pytest.raises(AnnotationError, match=r"a\.xml: malformed XML at line 2"):
        load_dataset(tmp_path / "a.xml")
    (tmp_path / "d.yaml").write_text("names: [apple\ntrain: images\n")
    with pytest.raises(AnnotationError, match=r"d\.yaml: malformed YAML at line \d+ column \d+"):
        load_dataset(tmp_path / "d.yaml")


def test_error_unknown_category(tmp_path):
    with pytest.raises(AnnotationError, match="unknown category id 5"):
        load_dataset(_coco(tmp_path, annotations=[{"id": 1, "image_id": 1, "category_id": 5, "bbox": [1, 1, 2, 2]}]))
    with pytest.raises(AnnotationError, match="unknown category 'apple'"):
        load_dataset(_coco(tmp_path), categories=["pear"])
    write_png(tmp_path / "y" / "images" / "a.png", rgb_image())
    (tmp_path / "y" / "labels").mkdir()
    (tmp_path / "y" / "labels" / "a.txt").write_text("3 0.5 0.5 0.1 0.1\n")
    with pytest.raises(AnnotationError, match=r"a\.txt: line 1: unknown category id 3"):
        load_dataset(tmp_path / "y", categories=["apple"])


def test_error_box_and_polygon_outside_image_and_small_overshoot_clipped(tmp_path):
    over = CLIP_TOLERANCE_PX / 2
    ds = load_dataset(_coco(tmp_path, annotations=[{"id": 1, "image_id": 1, "category_id": 1,
                                                    "bbox": [-over, 0, W + over, H]}]))
    np.testing.assert_allclose(ds.records[0]["boxes"], [[0, 0, W, H]])
    with pytest.raises(AnnotationError, match=r"e\.json: annotation 1 .* lies outside the 64x48 image"):
        load_dataset(_coco(tmp_path, annotations=[{"id": 1, "image_id": 1, "category_id": 1,
                                                   "bbox": [50, 10, 40, 10]}]))
    with pytest.raises(AnnotationError, match="polygon has points outside"):
        load_dataset(_coco(tmp_path, annotations=[{"id": 1, "image_id": 1, "category_id": 1, "bbox": [1, 1, 5, 5],
                                                   "segmentation": [[1, 1, 200, 1, 5, 5]]}]))
    with pytest.raises(AnnotationError, match="outside"):
        (tmp_path / "x.xml").write_text(VOC_XML.format(name="a.png", w=20, h=20))
        load_dataset(tmp_path / "x.xml")


def test_error_empty_dataset(tmp_path):
    with pytest.raises(EmptyDatasetError, match="no images"):
        load_dataset(_coco(tmp_path, images=[], annotations=[]))
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "masks").mkdir()
    (tmp_path / "empty" / "images").mkdir()
    with pytest.raises(EmptyDatasetError):
        load_dataset(tmp_path / "empty")


def test_error_missing_and_corrupt_images(tmp_path):
    path = _coco(tmp_path, images=[{"id": 1, "file_name": "gone.png", "width": W, "height": H}])
    ds = load_dataset(path)  # lazy: the record is fine
    with pytest.raises(ImageReadError, match=r"gone\.png: image file not found"):
        ds[0]
    ds = load_dataset(_coco(tmp_path))
    good = (tmp_path / "a.png").read_bytes()
    (tmp_path / "a.png").write_bytes(good[: len(good) // 3])
    with pytest.raises(ImageReadError, match=r"a\.png: truncated PNG"):
        ds[0]
    write_png(tmp_path / "a.png", rgb_image(h=10, w=10))
    with pytest.raises(SizeMismatchError, match="image is 10x10 but the annotations say 64x48"):
        ds[0]


def test_error_bad_rle_rejected_before_decoding(tmp_path):
    bad = {"size": [H, W], "counts": [5, 10]}
    with pytest.raises(AnnotationError, match="runs add up to 15 pixels"):
        load_dataset(_coco(tmp_path, annotations=[{"id": 1, "image_id": 1, "category_id": 1, "bbox": [1, 1, 2, 2],
                                                   "segmentation": bad}]))
    with pytest.raises(AnnotationError, match="RLE is 4x4 but its image is 64x48"):
        load_dataset(_coco(tmp_path, annotations=[{"id": 1, "image_id": 1, "category_id": 1, "bbox": [1, 1, 2, 2],
                                                   "segmentation": {"size": [4, 4], "counts": [16]}}]))


def test_error_unknown_format_and_path(tmp_path):
    with pytest.raises(DataError, match="not found"):
        load_dataset(tmp_path / "nothing")
    (tmp_path / "x.csv").write_text("a,b")
    with pytest.raises(DataError, match="cannot tell"):
        load_dataset(tmp_path / "x.csv")
    (tmp_path / "j.json").write_text("[1, 2]")
    with pytest.raises(AnnotationError, match="neither COCO"):
        load_dataset(tmp_path / "j.json")
    with pytest.raises(DataError, match="unknown dataset format 'csv'"):
        load_dataset(_coco(tmp_path), "csv")
    assert load_dataset(_coco(tmp_path), "COCO").format == "coco"
    with pytest.raises(DataError, match="box-to-mask"):
        load_dataset(_coco(tmp_path), box_to_mask="square")
    assert issubclass(AnnotationError, PomonaError)


def test_coco_image_without_size_reads_the_header(tmp_path):
    path = _coco(tmp_path, images=[{"id": 1, "file_name": "a.png"}])
    ds = load_dataset(path)
    assert (ds.records[0]["width"], ds.records[0]["height"]) == (W, H)
    with pytest.raises(ImageReadError, match=r"gone\.png: image file not found"):
        load_dataset(_coco(tmp_path, images=[{"id": 1, "file_name": "gone.png"}]))


def test_dataset_pickles_for_dataloader_workers(tmp_path):
    import pickle

    ds = load_dataset(coco_fixture(tmp_path), box_to_mask="ellipse")
    again = pickle.loads(pickle.dumps(ds))
    assert np.array_equal(again[1].instances.masks, ds[1].instances.masks)


def _labelme(tmp_path: Path, shapes, **extra) -> Path:
    write_png(tmp_path / "a.png", rgb_image())
    doc = {"shapes": shapes, "imagePath": "a.png", "imageHeight": H, "imageWidth": W, **extra}
    (tmp_path / "l.json").write_text(json.dumps(doc))
    return tmp_path / "l.json"


def test_errors_labelme(tmp_path):
    with pytest.raises(AnnotationError, match=r"l\.json: shape #0 \(apple, polygon\) has 2 points"):
        load_dataset(_labelme(tmp_path, [{"label": "apple", "points": [[1, 1], [2, 2]], "shape_type": "polygon"}]))
    with pytest.raises(AnnotationError, match="unsupported shape type 'mask'"):
        load_dataset(_labelme(tmp_path, [{"label": "apple", "points": [[1, 1]], "shape_type": "mask"}]))
    with pytest.raises(AnnotationError, match="has points outside the 64x48 image"):
        load_dataset(_labelme(tmp_path, [{"label": "a", "points": [[1, 1], [90, 2], [5, 9]], "shape_type": "polygon"}]))
    with pytest.raises(AnnotationError, match="unknown category 'apple'"):
        load_dataset(_labelme(tmp_path, [{"label": "apple", "points": [[1, 1], [9, 2], [5, 9]]}]), categories=["pear"])
    with pytest.raises(AnnotationError, match="neither imagePath nor imageData"):
        load_dataset(_labelme(tmp_path, [], imagePath=None))


def test_errors_voc_yolo_label_png(tmp_path):
    (tmp_path / "v").mkdir()
    (tmp_path / "v" / "a.xml").write_text("<annotation><size><width>9</width><height>9</height></size>"
                                          "<object><bndbox><xmin>1</xmin></bndbox></object></annotation>")
    with pytest.raises(AnnotationError, match=r"a\.xml: object #0 has no <name>"):
        load_dataset(tmp_path / "v" / "a.xml")
    (tmp_path / "v" / "a.xml").write_text("<annotation><size><width>9</width><height>9</height></size>"
                                          "<object><name>a</name><bndbox><xmin>1</xmin><ymin>x</ymin>"
                                          "<xmax>3</xmax><ymax>3</ymax></bndbox></object></annotation>")
    with pytest.raises(AnnotationError, match=r"<ymin> must be a number, got 'x'"):
        load_dataset(tmp_path / "v" / "a.xml")
    y = tmp_path / "y"
    write_png(y / "images" / "a.png", rgb_image())
    (y / "labels").mkdir()
    for line, message in [("0 0.5 0.5 0.1", "expected 'cls cx cy w h'"), ("0 0.5 0.5 1.5 0.2", "outside"),
                          ("x 0.5 0.5 0.1 0.1", "class id must be a number"), ("-1 0.5 0.5 0.1 0.1", "negative")]:
        (y / "labels" / "a.txt").write_text("0 0.5 0.5 0.1 0.1\n" + line + "\n")
        with pytest.raises(AnnotationError, match=r"a\.txt: line 2") as info:
            load_dataset(y)
        assert message in str(info.value)
    lp = tmp_path / "lp"
    write_png(lp / "images" / "a.png", rgb_image(h=20, w=20))
    labels = np.zeros((H, W), np.uint8)
    labels[2:5, 2:5] = 1
    write_png(lp / "masks" / "a.png", labels)
    with pytest.raises(SizeMismatchError, match="image is 20x20 but the annotations say 64x48"):
        load_dataset(lp)[0]


def test_errors_depth_and_intrinsics_size(tmp_path):
    write_png(tmp_path / "d.png", np.full((10, 10), 1000, np.uint16))
    intr = {"width": 32, "height": 24, "fx": 50.0, "fy": 50.0, "cx": 16.0, "cy": 12.0}
    ds = load_dataset(_coco(tmp_path, images=[{"id": 1, "file_name": "a.png", "width": W, "height": H,
                                               "depth_file": "d.png"}]))
    with pytest.raises(SizeMismatchError, match=r"d\.png: depth is 10x10 but the image is 64x48"):
        ds[0]
    ds = load_dataset(_coco(tmp_path, images=[{"id": 1, "file_name": "a.png", "width": W, "height": H,
                                               "intrinsics": intr}]))
    with pytest.raises(SizeMismatchError, match="intrinsics are for 32x24 but the image is 64x48"):
        ds[0]
    with pytest.raises(PomonaError, match="fx"):
        load_dataset(_coco(tmp_path, images=[{"id": 1, "file_name": "a.png", "width": W, "height": H,
                                              "intrinsics": dict(intr, fx=-1)}]))


@pytest.mark.parametrize("kind", ["labelme", "yolo", "label_png"])
def test_mask_readers_convert_to_coco_losslessly(tmp_path, kind):
    """Any reader -> write_coco -> COCO reader gives the same boxes, labels and masks."""
    if kind == "labelme":
        src = _labelme(tmp_path, [
            {"label": "apple", "points": [[5, 5], [25, 5], [25, 20], [8, 22]], "shape_type": "polygon"},
            {"label": "leaf", "points": [[40, 20], [40, 29]], "shape_type": "circle"}])
    elif kind == "yolo":
        write_png(tmp_path / "images" / "a.png", rgb_image())
        (tmp_path / "labels").mkdir()
        (tmp_path / "labels" / "a.txt").write_text("0 0.1 0.1 0.5 0.1 0.4 0.6\n1 0.6 0.6 0.9 0.7 0.7 0.95 0.65 0.8\n")
        (tmp_path / "classes.txt").write_text("apple\nleaf\n")
        src = tmp_path
    else:
        labels = np.zeros((H, W), np.uint8)
        labels[5:15, 10:20] = 3
        labels[20:40, 30:35] = 9
        write_png(tmp_path / "images" / "a.png", rgb_image())
        write_png(tmp_path / "masks" / "a.png", labels)
        src = tmp_path
    ds = load_dataset(src)
    assert ds.has_masks and ds.format == kind
    write_coco(ds, tmp_path / "out" / "c.json", categories=ds.categories, image_dir=tmp_path / "out")
    back = load_dataset(tmp_path / "out" / "c.json")  # file names relative to the output folder
    a, b = ds[0].instances, back[0].instances
    np.testing.assert_allclose(a.boxes, b.boxes, atol=1e-4)
    assert a.labels.tolist() == b.labels.tolist() and back.categories == ds.categories
    assert np.array_equal(a.masks, b.masks)


def test_write_images_never_touches_the_source_files(tmp_path):
    src = coco_fixture(tmp_path)
    before = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in (tmp_path / "images").iterdir()}
    ds = load_dataset(src)
    write_coco(ds, tmp_path / "images" / "same.json", categories=ds.categories, write_images=True)
    after = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in before}
    assert before == after  # the images were already there: not re-encoded
    sample = ds[0]
    sample.file_name = "../../escape.png"
    sample.meta.pop("image_path")
    write_coco([sample], tmp_path / "out" / "o.json", categories=ds.categories, write_images=True)
    assert (tmp_path / "out" / "escape.png").is_file() and not (tmp_path.parent / "escape.png").exists()
    assert json.loads((tmp_path / "out" / "o.json").read_text())["images"][0]["file_name"] == "escape.png"


def test_rle_counts_total_agrees_with_pycocotools_and_ellipse_masks_are_inscribed():
    from hypothesis import given, settings
    from hypothesis import strategies as st

    from pomona.ops.masks import ellipse_masks_from_boxes, mask_to_rle, rle_counts_total

    @settings(max_examples=60, deadline=None)
    @given(h=st.integers(1, 40), w=st.integers(1, 40), density=st.floats(0, 1), seed=st.integers(0, 2**31))
    def rle_total(h, w, density, seed):
        mask = np.random.default_rng(seed).random((h, w)) < density
        rle = mask_to_rle(mask)
        assert rle_counts_total(rle["counts"]) == h * w
        assert mask_utils.area({"size": rle["size"], "counts": rle["counts"].encode()}) == mask.sum()

    @settings(max_examples=60, deadline=None)
    @given(x=st.floats(0, 50), y=st.floats(0, 50), w=st.floats(0, 60), h=st.floats(0, 60))
    def ellipse(x, y, w, h):
        mask = ellipse_masks_from_boxes(np.array([[x, y, x + w, y + h]]), 80, 90)[0]
        if mask.any():
            x1, y1, x2, y2 = masks_to_boxes(mask[None])[0]
            assert x1 >= np.floor(x) and y1 >= np.floor(y) and x2 <= np.ceil(x + w) and y2 <= np.ceil(y + h)
        if w >= 8 and h >= 8 and x + w <= 90 and y + h <= 80:
            assert abs(mask.sum() - np.pi / 4 * w * h) <= 0.1 * np.pi / 4 * w * h + 2 * (w + h) ** 0.5 * 2

    rle_total()
    ellipse()
    with pytest.raises(ValueError):
        rle_counts_total("\x01\x02")
