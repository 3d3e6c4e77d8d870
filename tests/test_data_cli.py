"""`pomona data info|convert` against an independent computation on a small dataset written here."""

from __future__ import annotations

import json
import math
import statistics

import cv2
import numpy as np
import pytest
from pycocotools.coco import COCO

from pomona.cli import main
from test_formats import rgb_image, write_png

RANGES = ((1, 96), (48, 192), (96, 384), (192, 768), (384, 2048))
BOXES = {  # image -> list of (x, y, w, h, category id)
    "a.png": [(0, 0, 10, 10, 1), (5, 5, 60, 40, 2), (100, 50, 100, 100, 1)],
    "b.png": [],
    "c.png": [(10, 10, 150, 100, 1), (1, 1, 4, 4, 2), (20, 30, 50, 2, 1), (0, 0, 200, 150, 1), (3, 3, 9, 16, 2)],
}
W, H = 200, 150


@pytest.fixture()
def small_coco(tmp_path):
    images, anns = [], []
    for i, (name, boxes) in enumerate(BOXES.items(), start=1):
        write_png(tmp_path / name, rgb_image(i, H, W))
        images.append({"id": i, "file_name": name, "width": W, "height": H})
        for x, y, w, h, c in boxes:
            anns.append({"id": len(anns) + 1, "image_id": i, "category_id": c, "bbox": [x, y, w, h], "iscrowd": 0})
    doc = {"images": images, "annotations": anns, "categories": [{"id": 1, "name": "apple"}, {"id": 2, "name": "pear"}]}
    path = tmp_path / "small.json"
    path.write_text(json.dumps(doc))
    return path


def run_cli(capsys, *argv):
    capsys.readouterr()  # drop what came before (pycocotools prints while loading)
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_data_info_json_matches_independent_computation(small_coco, capsys, tmp_path):
    code, out, _ = run_cli(capsys, "data", "info", str(small_coco), "--json", "--plot", str(tmp_path / "p.png"))
    assert code == 0
    info = json.loads(out)
    per_image = [len(b) for b in BOXES.values()]
    sizes = [math.sqrt(w * h) for boxes in BOXES.values() for (_, _, w, h, _) in boxes]
    assert info["images"] == 3 and info["instances"] == sum(per_image)
    assert info["images_without_instances"] == per_image.count(0)
    ipi = info["instances_per_image"]
    assert (ipi["min"], ipi["max"]) == (min(per_image), max(per_image))
    assert ipi["mean"] == pytest.approx(sum(per_image) / 3)
    assert ipi["histogram"] == [per_image.count(k) for k in range(max(per_image) + 1)]
    ranked = sorted(sizes)
    assert info["box_size"]["percentiles"]["p50"] == pytest.approx(statistics.median(sizes))
    assert info["box_size"]["percentiles"]["p0"] == pytest.approx(ranked[0])
    assert info["box_size"]["percentiles"]["p100"] == pytest.approx(ranked[-1])
    for entry, (lo, hi) in zip(info["box_size"]["solov2_scale_ranges"], RANGES):
        assert entry["range"] == [lo, hi]
        assert entry["count"] == sum(1 for s in sizes if lo <= s <= hi)
    assert info["box_size"]["outside_scale_ranges"] == sum(1 for s in sizes if not any(lo <= s <= hi for lo, hi in RANGES))
    counts = {"apple": 0, "pear": 0}
    for boxes in BOXES.values():
        for *_, c in boxes:
            counts["apple" if c == 1 else "pear"] += 1
    assert {c["name"]: c["instances"] for c in info["classes"]} == counts
    assert info["masks"] == "none" and info["masks_derived"] is None
    plot = cv2.imread(str(tmp_path / "p.png"))
    assert plot is not None and plot.shape[0] > 100


def test_data_info_text_and_box_to_mask(small_coco, capsys):
    code, out, _ = run_cli(capsys, "data", "info", str(small_coco), "--box-to-mask", "ellipse")
    assert code == 0 and "DERIVED from boxes (ellipse)" in out and "apple: 5, pear: 3" in out


def test_data_convert_writes_coco_and_says_masks_are_derived(small_coco, capsys, tmp_path):
    out_json = tmp_path / "out" / "conv.json"
    code, out, _ = run_cli(capsys, "data", "convert", str(small_coco), str(out_json), "--box-to-mask", "ellipse")
    assert code == 0 and "DERIVED" in out and "8 annotations" in out
    coco = COCO(str(out_json))
    assert coco.dataset["info"]["pomona"]["masks_derived"] == "ellipse"
    for ann in coco.dataset["annotations"]:
        assert ann["mask_derived"] is True
        mask = coco.annToMask(ann)
        x, y, w, h = ann["bbox"]
        ys, xs = np.nonzero(mask)
        assert xs.min() >= x and xs.max() < x + w and ys.min() >= y and ys.max() < y + h
        assert mask.sum() == pytest.approx(math.pi / 4 * w * h, rel=0.25, abs=4)  # tiny boxes are coarse
    from pomona.data.formats import load_dataset

    back = load_dataset(out_json)  # file names are relative to the output's folder: loads in place
    assert back.masks_derived == "ellipse" and np.array_equal(back[0].image, load_dataset(small_coco)[0].image)
    code, out, _ = run_cli(capsys, "data", "convert", str(small_coco), str(tmp_path / "plain.json"), "--json")
    result = json.loads(out)
    assert code == 0 and result["masks"] == "none" and result["annotations"] == 8 and result["images"] == 3
    plain = COCO(str(tmp_path / "plain.json"))
    src = COCO(str(small_coco))
    assert sorted(tuple(a["bbox"]) for a in plain.dataset["annotations"]) == sorted(
        tuple(map(float, a["bbox"])) for a in src.dataset["annotations"])


def test_data_errors_print_one_line_and_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text('{"images": [1,,]}')
    code, out, err = run_cli(capsys, "data", "info", str(bad))
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and str(bad) in err and "malformed JSON at line 1" in err
    code, _, err = run_cli(capsys, "data", "convert", str(tmp_path / "none"), str(tmp_path / "o.json"))
    assert code == 2 and "not found" in err and not (tmp_path / "o.json").exists()


def test_data_info_real_applebbch81_val(shared_data, capsys):
    code, out, _ = run_cli(capsys, "data", "info", str(shared_data / "applebbch81" / "val.json"), "--json")
    info = json.loads(out)
    assert code == 0 and info["images"] == 229 and info["instances"] == 1817
    assert sum(info["instances_per_image"]["histogram"]) == 229
