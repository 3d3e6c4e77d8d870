"""Predictor (model contract -> localize -> JSON), the overlay, and `pomona predict` end to end."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from pomona.cli import main
from pomona.data.frame import RGBDFrame
from pomona.errors import ModelError
from pomona.localize import LocalizeConfig, localize
from pomona.ops.masks import mask_to_rle, masks_to_boxes
from pomona.predict import SCHEMA, Predictor, write_overlay

sys.path.insert(0, str(Path(__file__).parent))
from test_localize import INTR, ray_trace  # noqa: E402

SPHERES = [((0.05, -0.02, 0.60), 0.035), ((-0.12, 0.06, 0.85), 0.040), ((0.15, 0.1, 0.7), 0.03)]


class MasksModel:
    """A stand-in that follows the detection contract and returns given soft masks and scores."""

    def __init__(self, masks, scores, with_masks=True):
        self.masks, self.scores, self.with_masks = masks, scores, with_masks
        self.calls = []

    def __call__(self, images, targets=None):
        self.calls.append([tuple(im.shape) for im in images])
        assert images[0].dtype == torch.float32 and 0.0 <= float(images[0].min()) and float(images[0].max()) <= 1.0
        soft = torch.from_numpy(self.masks.astype(np.float32))[:, None] * 0.9  # soft masks in 0..1
        out = {
            "boxes": torch.from_numpy(masks_to_boxes(self.masks)),
            "labels": torch.ones(len(self.masks), dtype=torch.int64),
            "scores": torch.tensor(self.scores, dtype=torch.float32),
        }
        if self.with_masks:
            out["masks"] = soft
        return [out]


def scene():
    depth, masks = ray_trace(INTR, SPHERES)
    rgb = np.zeros((INTR.height, INTR.width, 3), np.uint8)
    rgb[..., 1] = 90
    for m in masks:
        rgb[m] = (200, 30, 30)
    return RGBDFrame(rgb, depth, INTR, frame_id="f0", timestamp=12.5), masks


def test_predictor_runs_contract_model_then_localize():
    frame, masks = scene()
    model = MasksModel(masks, [0.95, 0.8, 0.2])
    cfg = LocalizeConfig(method="robust", sphere_fit=True)
    predictor = Predictor(model, score_threshold=0.5, localize_config=cfg, model_name="fake")
    result, apples, kept = predictor.predict_frame(frame)
    assert model.calls == [[(3, 480, 640)]]
    assert result["schema"] == SCHEMA == "pomona.picking/1"
    assert result["frame_id"] == "f0" and result["timestamp"] == 12.5 and result["model"] == "fake"
    assert result["image"] == {"width": 640, "height": 480} and result["intrinsics"]["fx"] == INTR.fx
    assert set(result["timings_ms"]) == {"preprocess", "model", "postprocess", "localize"}
    assert result["inference"] is None  # a plain callable runs as given
    assert result["num_apples"] == 2 and len(kept) == 2  # the 0.2 detection is dropped
    direct = localize(masks[:2], frame, [0.95, 0.8], cfg)
    for got, want in zip(result["apples"], direct):
        assert got["picking_point"] == pytest.approx(list(want.picking_point))
        assert got["score"] == pytest.approx(want.score)
    assert result["picking_order"] == [0, 1]
    json.loads(json.dumps(result))


def test_predictor_without_detections_and_without_masks():
    frame, masks = scene()
    result, apples, kept = Predictor(MasksModel(masks[:0], [])).predict_frame(frame)
    assert result["num_apples"] == 0 and result["apples"] == [] and kept.shape == (0, 480, 640)
    with pytest.raises(ModelError, match="no masks"):
        Predictor(MasksModel(masks, [0.9, 0.9, 0.9], with_masks=False)).predict_frame(frame)


def test_overlay_blue_pickable_and_a_style_per_reason(tmp_path):
    from pomona.visualize.overlay import STYLES

    frame, masks = scene()
    u1 = INTR.project(np.array(SPHERES[1][0]))[0]
    occluded = masks[1] & (np.arange(640)[None, :] < u1 - 10)  # less than half of sphere 1 -> not pickable
    cut = np.stack([masks[0], occluded])
    apples = localize(cut, frame)
    assert apples[0].pickable and apples[1].reason == "occluded"
    path = tmp_path / "o.png"
    write_overlay(frame, apples, path, cut)
    image = cv2.imread(str(path))
    assert image.shape[0] == 480 and image.shape[1] > 640  # the frame at its size, the legend panel beside
    for apple, bgr in ((apples[0], STYLES[None].bgr), (apples[1], STYLES["occluded"].bgr)):
        u, v = (int(round(c)) for c in apple.centre_px)
        r = int(round(apple.radius_px)) + 4
        near = image[max(v - r, 0) : v + r, max(u - r, 0) : min(u + r, 640)].reshape(-1, 3).astype(int)
        assert (np.abs(near - bgr).max(axis=1) < 40).sum() > 20


def write_frame_files(tmp_path, frame):
    cv2.imwrite(str(tmp_path / "a_color.png"), cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(tmp_path / "a_depth.png"), np.round(frame.depth * 1000).astype(np.uint16))
    INTR.save(tmp_path / "intrinsics.json")


def frame_folder_with_label_png(tmp_path):
    """A synthetic frame in tmp_path/frames and its masks as tmp_path/labels.png (ids 10, 20, 30)."""
    frame, masks = scene()
    folder = tmp_path / "frames"
    folder.mkdir()
    write_frame_files(folder, frame)
    labels = np.zeros((480, 640), np.uint8)
    for k, m in enumerate(masks):
        labels[m] = 10 * (k + 1)
    cv2.imwrite(str(tmp_path / "labels.png"), labels)
    return frame, masks, folder


def test_cli_predict_with_label_png_over_a_frame_folder(tmp_path, capsys):
    frame, masks, folder = frame_folder_with_label_png(tmp_path)
    out = tmp_path / "out"
    labels_png = str(tmp_path / "labels.png")
    code = main(["predict", "--masks", labels_png, str(folder), "--out", str(out), "--method", "paper", "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    (entry,) = summary["frames"]
    result = json.loads(Path(entry["json"]).read_text())
    assert Path(entry["overlay"]).is_file() and result["schema"] == SCHEMA
    assert result["mask_source"]["label_ids"] == [10, 20, 30] and result["localization"]["method"] == "paper"
    depth_mm = np.round(frame.depth * 1000).astype(np.uint16).astype(np.float32) / 1000
    expected = localize(masks, RGBDFrame(frame.rgb, depth_mm, INTR), config=LocalizeConfig(method="paper"))
    assert [a["picking_point"] for a in result["apples"]] == [pytest.approx(list(a.picking_point)) for a in expected]
    assert not list(out.glob(".*.tmp"))  # atomic writes leave nothing behind


def test_cli_predict_label_png_masks_stay_within_the_mask_memory_limit(tmp_path, capsys, monkeypatch):
    """--masks labels.png allocates one bool mask per id: over POMONA_MAX_MASK_PIXELS it is refused with
    a one-line error naming the file, before the masks are made."""
    frame, masks, folder = frame_folder_with_label_png(tmp_path)
    monkeypatch.setenv("POMONA_MAX_MASK_PIXELS", str(2 * 480 * 640))  # room for 2 of the 3 masks
    from pomona.data import limits

    limits.set_limits()  # re-read the environment
    try:
        code = main(["predict", "--masks", str(tmp_path / "labels.png"), str(folder), "--out", str(tmp_path / "o")])
        err = capsys.readouterr().err
    finally:
        monkeypatch.delenv("POMONA_MAX_MASK_PIXELS")
        limits.set_limits()
    assert code == 2 and "labels.png" in err and "max_mask_pixels" in err.replace("POMONA_MAX_MASK_PIXELS", "")
    assert "Traceback" not in err


def coco_of(masks, **image_keys):
    anns = []
    for i, m in enumerate(masks):
        x1, y1, x2, y2 = (float(c) for c in masks_to_boxes(m[None])[0])
        anns.append({"id": i + 1, "image_id": 7, "category_id": 1, "segmentation": mask_to_rle(m), "iscrowd": 0,
                     "area": int(m.sum()), "bbox": [x1, y1, x2 - x1, y2 - y1]})
    image = {"id": 7, "file_name": "a_color.png", "width": 640, "height": 480, **image_keys}
    return {"images": [image], "annotations": anns, "categories": [{"id": 1, "name": "apple"}]}


def test_cli_predict_gt_masks_of_an_rgbd_dataset(tmp_path, capsys):
    frame, masks = scene()
    write_frame_files(tmp_path, frame)
    coco = coco_of(masks, depth_file="a_depth.png", depth_unit="mm", intrinsics=INTR.to_dict())
    (tmp_path / "data.json").write_text(json.dumps(coco))
    out = tmp_path / "out"
    assert main(["predict", "--masks", "gt", str(tmp_path / "data.json"), "--out", str(out)]) == 0
    result = json.loads((out / "a_color.json").read_text())
    assert result["model"] == "masks:gt" and result["num_pickable"] == 3
    assert result["intrinsics"] == INTR.to_dict()


def test_cli_predict_with_coco_masks_for_an_image(tmp_path, capsys):
    frame, masks = scene()
    write_frame_files(tmp_path, frame)
    (tmp_path / "masks.json").write_text(json.dumps(coco_of(masks)))
    out = tmp_path / "out"
    args = ["predict", "--masks", str(tmp_path / "masks.json"), str(tmp_path / "a_color.png"),
            "--depth", str(tmp_path / "a_depth.png"), "--intrinsics", str(tmp_path / "intrinsics.json"),
            "--out", str(out), "--sphere-fit"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "3 apples, 3 pickable" in text
    result = json.loads((out / "a_color.json").read_text())
    assert [a["pickable"] for a in result["apples"]] == [True, True, True]
    for apple, (centre, radius) in zip(result["apples"], SPHERES):
        assert apple["diameter_m"] == pytest.approx(2 * radius, abs=3e-3)


def test_cli_predict_errors_name_the_file(tmp_path, capsys):
    frame, masks = scene()
    write_frame_files(tmp_path, frame)
    missing = tmp_path / "nope.png"
    assert main(["predict", "--masks", str(missing), str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "nope.png" in capsys.readouterr().err
    assert main(["predict", "--masks", "gt", str(tmp_path / "a_color.png"), "--out", str(tmp_path / "o")]) == 2
    assert "--masks gt" in capsys.readouterr().err
    assert main(["predict", "--model", str(tmp_path / "none.pt"), str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "none.pt" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_predict_with_a_real_checkpoint(tmp_path, capsys):
    """The checkpoint path end to end with a small registered model (random weights)."""
    from pomona.engine.checkpoint import save_checkpoint
    from pomona.models import build_model

    torch.manual_seed(0)
    model = build_model("solov2_r18_lite", num_classes=1)
    ckpt = save_checkpoint(tmp_path / "m.pt", model, model_name="solov2_r18_lite", model_kwargs={"num_classes": 1})
    small = RGBDFrame(np.full((96, 128, 3), 120, np.uint8), np.full((96, 128), 0.7, np.float32), INTR.scaled(128, 96))
    cv2.imwrite(str(tmp_path / "s_color.png"), small.rgb)
    cv2.imwrite(str(tmp_path / "s_depth.png"), np.full((96, 128), 700, np.uint16))
    small.intrinsics.save(tmp_path / "intrinsics.json")
    out = tmp_path / "out"
    args = ["predict", "--model", str(ckpt), str(tmp_path), "--out", str(out), "--score-threshold", "0.0", "--json"]
    code = main(args)
    assert code == 0
    (entry,) = json.loads(capsys.readouterr().out)["frames"]
    result = json.loads(Path(entry["json"]).read_text())
    assert result["model"] == "solov2_r18_lite" and result["timings_ms"]["model"] > 0
    assert result["num_apples"] == len(result["apples"])


def test_cli_predict_gt_masks_of_a_dataset_folder(tmp_path):
    """A folder that is both a frame folder and a dataset is read as the dataset for --masks gt."""
    frame, masks = scene()
    write_frame_files(tmp_path, frame)
    coco = coco_of(masks, depth_file="a_depth.png", depth_unit="mm", intrinsics=INTR.to_dict())
    (tmp_path / "annotations.json").write_text(json.dumps(coco))
    out = tmp_path / "out"
    assert main(["predict", "--masks", "gt", str(tmp_path), "--out", str(out), "--no-overlay"]) == 0
    result = json.loads((out / "a_color.json").read_text())
    assert result["num_apples"] == 3 and not (out / "a_color_overlay.png").exists()
