"""`pomona experiment localization`: outputs, their consistency with the per-apple records, matching."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pomona.cli import main
from pomona.experiments.localization import match_masks


def test_match_masks_one_to_one_by_iou():
    truth = np.zeros((3, 20, 20), bool)
    truth[0, :10, :10] = truth[1, 10:, 10:] = truth[2, :5, 15:] = True
    pred = np.stack([truth[1], truth[0] & (np.arange(20)[None, :] < 8), truth[0], np.zeros((20, 20), bool)])
    # pred 2 is the exact copy of truth 0 and wins it; pred 1 (IoU 0.8 with truth 0) gets nothing
    np.testing.assert_array_equal(match_masks(pred, truth), [1, -1, 0, -1])
    assert match_masks(pred[:0], truth).shape == (0,)
    np.testing.assert_array_equal(match_masks(pred, truth[:0]), [-1, -1, -1, -1])


@pytest.mark.slow
def test_experiment_localization_on_one_scene(tmp_path, capsys):
    out = tmp_path / "exp"
    code = main(["experiment", "localization", "--num", "1", "--seed", "3", "--size", "320x240",
                 "--data", str(tmp_path / "no-real-data"), "--out", str(out), "--json"])
    assert code == 0
    printed = json.loads(capsys.readouterr().out)
    saved = json.loads((out / "localization.json").read_text())
    assert (out / "localization_errors.png").stat().st_size > 0
    assert "reference_spheres" not in saved
    markdown = (out / "localization.md").read_text()
    assert "| paper |" in markdown and "| robust |" in markdown
    syn = saved["synthetic"]
    assert printed["synthetic"]["summary"] == syn["summary"]
    for name, records in syn["records"].items():
        summary = syn["summary"][name]
        chosen = [r for r in records if r["pickable"] and r.get("truth_physical")]
        assert summary["evaluated_apples"] == len(chosen)
        if chosen:  # the reported median is the median of the per-apple records
            x_errors = [1000 * r["point_error"][0] for r in chosen]
            assert summary["point_error"]["x"]["median_mm"] == pytest.approx(float(np.median(x_errors)))
        tp = summary["pickable_vs_physical"]["tp"]
        assert tp == len(chosen)
        assert sum(summary["reasons"].values()) == len(records)
