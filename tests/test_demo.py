"""`pomona demo`: the main job on built-in synthetic data."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pomona.cli import main
from pomona.demo import demo_checkpoint_path, mask_iou_matrix, match_masks, run_demo
from pomona.errors import ModelError


def test_mask_matching_against_hand_counts():
    gt = np.zeros((2, 10, 10), bool)
    gt[0, :5, :5] = True
    gt[1, 5:, 5:] = True
    pred = np.zeros((3, 10, 10), bool)
    pred[0, :5, :4] = True  # IoU 20/25 with gt 0
    pred[1, 5:, 5:] = True  # exact gt 1
    pred[2, :5, :5] = True  # duplicate of gt 0, lower score: unmatched
    ious = mask_iou_matrix(pred, gt)
    assert ious[0, 0] == pytest.approx(0.8) and ious[1, 1] == 1.0 and ious[0, 1] == 0.0
    pairs = match_masks(pred, np.array([0.9, 0.8, 0.1]), gt)
    assert sorted((p, g) for p, g, _ in pairs) == [(0, 0), (1, 1)]
    assert match_masks(pred[:0], None, gt) == [] and match_masks(pred, None, gt[:0]) == []


def test_demo_with_truth_masks_finds_every_apple_and_small_picking_errors(tmp_path):
    summary = run_demo(tmp_path, num=1, seed=3, size=(320, 240), use_truth_masks=True)
    assert summary["precision"] == 1.0 and summary["recall"] == 1.0
    assert summary["truth_apples"] == summary["predicted_apples"] > 0
    frame = json.loads((tmp_path / "frames" / "scene_0000.json").read_text())
    assert frame["schema"] == "pomona.picking/1" and frame["num_apples"] == summary["truth_apples"]
    assert (tmp_path / "frames" / "scene_0000_overlay.png").stat().st_size > 0
    assert "picking-point error" in (tmp_path / "report.md").read_text()
    # with exact masks the robust picking point is within a few mm of the true surface point
    if "picking_point_error_mm" in summary:
        assert max(summary["picking_point_error_mm"]["median_xyz"]) < 5.0


def test_demo_with_the_built_in_model(tmp_path):
    try:
        demo_checkpoint_path()
    except ModelError as exc:
        pytest.skip(f"no built-in demo model in this install: {exc}")
    code = main(["demo", "--out", str(tmp_path), "--num", "1", "--size", "320x240", "--json"])
    assert code == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["frames"] == 1 and summary["settings"]["model"] == "solov2_lite0_att"
    # the trained model must actually find apples in a fresh scene (not just run)
    assert summary["predicted_apples"] > 0 and summary["matched_iou50"] > 0


def test_demo_cli_rejects_bad_arguments(capsys):
    assert main(["demo", "--num", "0", "--out", "unused"]) == 2
    assert "--num must be >= 1" in capsys.readouterr().err
