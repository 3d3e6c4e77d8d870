"""Depth background removal: the function, the dataset helper and `pomona foreground`."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from pomona.cli import main
from pomona.data.foreground import foreground_mask, remove_background, visible_fractions
from pomona.data.frame import RGBDFrame
from pomona.data.io import read_frame_folder
from pomona.data.sample import Instances
from pomona.errors import ConfigError, DepthError

RNG = np.random.default_rng(11)


def frame_with_depth(h=20, w=30):
    rgb = RNG.integers(1, 256, (h, w, 3), dtype=np.uint8)
    depth = RNG.uniform(0.3, 2.5, (h, w)).astype(np.float32)
    depth[RNG.random((h, w)) < 0.2] = 0
    depth[0, 0] = 1.2  # exactly at the threshold: kept
    return RGBDFrame(rgb, depth)


@pytest.mark.parametrize("keep_missing", [False, True])
def test_remove_background_keeps_exactly_the_near_pixels(keep_missing):
    frame = frame_with_depth()
    rgb, mask = remove_background(frame, 1.2, keep_missing=keep_missing)
    d = frame.depth
    expected = ((d > 0) & (d <= 1.2)) | ((d == 0) if keep_missing else False)
    assert mask.dtype == bool and rgb.dtype == np.uint8
    np.testing.assert_array_equal(mask, expected)
    np.testing.assert_array_equal(rgb[expected], frame.rgb[expected])
    assert not rgb[~expected].any()
    assert mask[0, 0]


def test_remove_background_errors():
    frame = frame_with_depth()
    with pytest.raises(DepthError, match="no depth"):
        remove_background(RGBDFrame(frame.rgb, None, frame_id="f1"))
    for bad in (0, -1, float("nan"), "far"):
        with pytest.raises(ConfigError, match="max_depth"):
            remove_background(frame, bad)
    with pytest.raises(DepthError, match="2-D"):
        foreground_mask(np.zeros((2, 2, 2)))


def test_visible_fractions_for_masks_and_boxes():
    keep = np.zeros((10, 10), bool)
    keep[:, :5] = True  # left half survives
    masks = np.zeros((3, 10, 10), bool)
    masks[0, 2:4, 1:3] = True  # fully left
    masks[1, 2:6, 3:7] = True  # half left
    # masks[2] empty
    inst = Instances(np.array([[1, 2, 3, 4], [3, 2, 7, 6], [0, 0, 1, 1]]), [0, 0, 0], masks)
    np.testing.assert_allclose(visible_fractions(inst, keep), [1.0, 0.5, 0.0])
    boxes_only = Instances(np.array([[0, 0, 10, 10], [6, 0, 9, 3], [4.6, 0, 5.4, 10]]), [0, 0, 0])
    # box 3 rounds to x 5..5: no pixels -> 0
    np.testing.assert_allclose(visible_fractions(boxes_only, keep), [0.5, 0.0, 0.0])


# ---------------------------------------------------------------- real data
@pytest.mark.realdata
@pytest.mark.parametrize("name", ["azure-kinect-orchard", "azure-kinect-indoor"])
@pytest.mark.parametrize("threshold", [1.2, 1.5])
def test_real_frames_keep_exactly_pixels_within_the_threshold(shared_data, name, threshold):
    frames = read_frame_folder(shared_data / name)
    frame = frames[0]
    raw_mm = cv2.imread(str(frames.pairs[0][2]), cv2.IMREAD_UNCHANGED).astype(np.float64)
    rgb, mask = remove_background(frame, threshold)
    expected = (raw_mm > 0) & (raw_mm / 1000.0 <= threshold)  # from the file, not from our reader
    np.testing.assert_array_equal(mask, expected)
    assert 0 < expected.sum() < expected.size  # the threshold really splits these scenes
    np.testing.assert_array_equal(rgb[expected], frame.rgb[expected])
    assert not rgb[~expected].any()


# ---------------------------------------------------------------- CLI
def _write_frame_folder(folder, n=2):
    folder.mkdir()
    for i in range(n):
        frame = frame_with_depth()
        cv2.imwrite(str(folder / f"f{i}_color.jpg"), frame.rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 100])
        cv2.imwrite(str(folder / f"f{i}_depth.png"), np.round(frame.depth * 1000).astype(np.uint16))
    (folder / "intrinsics.json").write_text(json.dumps(
        {"width": 30, "height": 20, "fx": 25.0, "fy": 25.0, "cx": 14.5, "cy": 9.5}))


def test_cli_folder_mode_writes_a_frame_folder(tmp_path, capsys):
    src, out = tmp_path / "in", tmp_path / "out"
    _write_frame_folder(src)
    assert main(["foreground", str(src), str(out), "--max-depth", "1.0", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["images"] == 2 and summary["mode"] == "folder"
    result = read_frame_folder(out)
    original = read_frame_folder(src)
    assert result.intrinsics == original.intrinsics and len(result) == 2
    for before, after in zip(original, result):
        keep = (before.depth > 0) & (before.depth <= 1.0)
        np.testing.assert_array_equal(after.depth, before.depth)  # depth copied unchanged
        np.testing.assert_array_equal(after.rgb[keep], before.rgb[keep])  # PNG: lossless
        assert not after.rgb[~keep].any()
    assert np.mean([(f.depth > 0) & (f.depth <= 1.0) for f in original]) == pytest.approx(
        summary["mean_foreground_fraction"])


def _write_coco_with_depth(folder):
    """Two apples: one near (kept), one mostly behind the threshold."""
    folder.mkdir()
    h, w = 40, 60
    rgb = RNG.integers(1, 256, (h, w, 3), dtype=np.uint8)
    depth_mm = np.full((h, w), 2500, np.uint16)
    depth_mm[5:15, 5:15] = 900  # apple 1, near
    depth_mm[20:30, 30:40] = 2000  # apple 2, far ...
    depth_mm[20:22, 30:40] = 1000  # ... with a near strip: 20 % visible
    cv2.imwrite(str(folder / "img.png"), rgb[:, :, ::-1])
    cv2.imwrite(str(folder / "img_depth.png"), depth_mm)
    coco = {
        "images": [{"id": 7, "file_name": "img.png", "width": w, "height": h, "depth_file": "img_depth.png",
                    "depth_unit": "mm"}],
        "annotations": [
            {"id": 1, "image_id": 7, "category_id": 1, "bbox": [5, 5, 10, 10], "area": 100, "iscrowd": 0,
             "segmentation": [[5, 5, 15, 5, 15, 15, 5, 15]]},
            {"id": 2, "image_id": 7, "category_id": 1, "bbox": [30, 20, 10, 10], "area": 100, "iscrowd": 0,
             "segmentation": [[30, 20, 40, 20, 40, 30, 30, 30]]},
        ],
        "categories": [{"id": 1, "name": "apple"}],
    }
    (folder / "coco.json").write_text(json.dumps(coco))
    return rgb, depth_mm


def test_cli_dataset_mode_keeps_annotations_and_drops_hidden_instances(tmp_path, capsys):
    from pomona.data.formats import load_dataset

    rgb, depth_mm = _write_coco_with_depth(tmp_path / "in")
    out = tmp_path / "out"
    code = main(["foreground", str(tmp_path / "in" / "coco.json"), str(out), "--min-visible", "0.5", "--json"])
    assert code == 0, capsys.readouterr().err
    summary = json.loads(capsys.readouterr().out)
    assert (summary["instances_in"], summary["instances_kept"]) == (2, 1)
    result = load_dataset(out / "annotations.json")
    sample = result[0]
    keep = (depth_mm > 0) & (depth_mm <= 1200)
    np.testing.assert_array_equal(sample.image[keep], rgb[keep])
    assert not sample.image[~keep].any()
    np.testing.assert_allclose(sample.depth, depth_mm / 1000.0, rtol=1e-6)
    assert len(sample.instances) == 1 and sample.instances.attributes[0]["visible_fraction"] == 1.0
    original = load_dataset(tmp_path / "in" / "coco.json")[0]
    np.testing.assert_array_equal(sample.instances.masks[0], original.instances.masks[0])  # same annotation
    # without --min-visible every instance stays, with its visible fraction recorded
    assert main(["foreground", str(tmp_path / "in" / "coco.json"), str(tmp_path / "all.json")]) == 0
    fractions = [a["visible_fraction"] for a in json.loads((tmp_path / "all.json").read_text())["annotations"]]
    assert fractions == pytest.approx([1.0, 0.2])


def test_cli_errors_are_one_line(tmp_path, capsys):
    _write_frame_folder(tmp_path / "in")
    assert main(["foreground", str(tmp_path / "in"), str(tmp_path / "in")]) == 2
    assert "OUT must differ from IN" in capsys.readouterr().err
    assert main(["foreground", str(tmp_path / "in"), str(tmp_path / "o"), "--min-visible", "0.3"]) == 2
    assert "needs an annotated dataset" in capsys.readouterr().err
    assert main(["foreground", str(tmp_path / "in"), str(tmp_path / "o"), "--min-visible", "2"]) == 2
    assert "0..1" in capsys.readouterr().err
    assert main(["foreground", str(tmp_path / "absent"), str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "absent: input not found" in err and len(err.strip().splitlines()) == 1
    # a COCO dataset without depth
    (tmp_path / "nodepth").mkdir()
    cv2.imwrite(str(tmp_path / "nodepth" / "a.png"), np.zeros((4, 4, 3), np.uint8))
    (tmp_path / "nodepth" / "c.json").write_text(json.dumps({
        "images": [{"id": 1, "file_name": "a.png", "width": 4, "height": 4}], "annotations": [],
        "categories": [{"id": 1, "name": "apple"}]}))
    assert main(["foreground", str(tmp_path / "nodepth" / "c.json"), str(tmp_path / "o2")]) == 2
    assert "a.png: the image has no depth" in capsys.readouterr().err


def test_visible_fractions_of_an_image_without_instances():
    from pomona.data.foreground import visible_fractions
    from pomona.data.sample import Instances

    fg = np.ones((4, 5), bool)
    assert visible_fractions(Instances.empty(4, 5, with_masks=True), fg).shape == (0,)
    assert visible_fractions(Instances.empty(), fg).shape == (0,)
