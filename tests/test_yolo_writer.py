"""The YOLO writer: Ultralytics layout, polygons from masks, a round trip through pomona's YOLO reader."""

from __future__ import annotations

import numpy as np
import pytest

from pomona.data.formats import load_dataset
from pomona.data.formats.yolo import mask_polygon, write_yolo, write_yolo_yaml
from pomona.data.sample import Instances, Sample
from pomona.ops.masks import ellipse_masks_from_boxes


def _samples():
    rng = np.random.default_rng(0)
    out = []
    for i in range(3):
        boxes = np.array([[10 + 30 * k, 12 + 20 * k, 40 + 30 * k, 50 + 20 * k] for k in range(i + 1)], np.float32)
        masks = ellipse_masks_from_boxes(boxes, 120, 160)
        image = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
        out.append(Sample(image=image, instances=Instances(boxes, np.zeros(len(boxes), np.int64), masks), image_id=i + 1,
                          file_name=f"frame{i}.png"))
    out.append(Sample(image=np.zeros((120, 160, 3), np.uint8), instances=Instances.empty(), image_id=9,
                      file_name="empty.png"))
    return out


def test_polygons_round_trip_through_the_reader(tmp_path):
    samples = _samples()
    counts = write_yolo(samples, tmp_path, "train")
    write_yolo_yaml(tmp_path, ["apple"], ["train"])
    assert counts == {"images": 4, "instances": 6, "polygons": 6}
    back = load_dataset(tmp_path / "data.yaml", split="train")
    assert len(back) == 4
    by_name = {r["file_name"].split("/")[-1]: i for i, r in enumerate(back.records)}
    for sample in samples:
        again = back[by_name[f"{sample.image_id:06d}_{sample.file_name.split('.')[0]}.png"]]
        assert len(again.instances) == len(sample.instances)
        assert np.array_equal(again.image, sample.image)
        if len(sample.instances) == 0:  # a background image: an empty label file
            continue
        for m0, m1, b0, b1 in zip(sample.instances.masks, again.instances.masks, sample.instances.boxes,
                                  again.instances.boxes):
            iou = (m0 & m1).sum() / (m0 | m1).sum()
            assert iou > 0.9
            assert np.abs(np.asarray(b0) - np.asarray(b1)).max() <= 1.5


def test_mask_polygon_keeps_the_largest_part_and_handles_degenerate_masks():
    mask = np.zeros((20, 20), bool)
    mask[2:4, 2:4] = True
    mask[8:18, 5:15] = True
    poly = mask_polygon(mask)
    assert poly[:, 0].min() >= 5 and poly[:, 1].min() >= 8  # the 10x10 part, not the 2x2 one
    assert mask_polygon(np.zeros((5, 5), bool)) is None
    line = np.zeros((5, 5), bool)
    line[2, 1:4] = True
    assert mask_polygon(line).shape == (4, 2)


def test_cli_converts_to_yolo_and_refuses_a_json_target(tmp_path, capsys):
    import json

    from pomona.cli import main
    from pomona.data.formats.coco import write_coco

    write_coco(_samples()[:2], tmp_path / "src.json", categories=["apple"], write_images=True)
    assert main(["data", "convert", str(tmp_path / "src.json"), str(tmp_path / "yolo"), "--to", "yolo", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["images"] == 2 and out["polygons"] == 3
    back = load_dataset(tmp_path / "yolo" / "data.yaml", split="train")
    assert sum(len(r["boxes"]) for r in back.records) == 3
    assert main(["data", "convert", str(tmp_path / "src.json"), str(tmp_path / "x.json"), "--to", "yolo"]) == 2
