"""`pomona experiment sizing`: the caliper reader, the focal-length rules, targets, report and plot."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from pomona.cli import main
from pomona.errors import DataError
from pomona.experiments import sizing

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_caliper_csv_errors_name_the_file(tmp_path):
    folder = tmp_path / sizing.ORCHARD_FOLDER
    folder.mkdir()
    path = folder / sizing.CALIPER_FILE
    path.write_text("tag,caliber_mm\n1,70\n")
    with pytest.raises(DataError, match="expected columns") as info:
        sizing._caliper_rows(path)
    assert sizing.CALIPER_FILE in str(info.value)
    path.write_text("tag,caliber_mm,height_mm,occluded\n1,seventy,60,False\n")
    with pytest.raises(DataError, match="line 2: caliber_mm / height_mm must be numbers"):
        sizing._caliper_rows(path)
    path.write_text("tag,caliber_mm,height_mm,occluded\n1,70,60,maybe\n")
    with pytest.raises(DataError, match="occluded must be True or False"):
        sizing._caliper_rows(path)
    path.write_text("tag,caliber_mm,height_mm,occluded\n1,70.5,60,True\n")
    assert sizing._caliper_rows(path) == [{"tag": "1", "caliber_mm": 70.5, "height_mm": 60.0, "occluded": True}]


def test_focal_rules_pick_the_grid_minimum():
    grid = np.array([900.0, 950.0, 1000.0])
    truth = np.array([0.060, 0.120])
    curve = np.array([[0.0612, 0.1275], [0.0580, 0.1230], [0.0551, 0.1170]])  # sizes fall as f grows
    assert sizing._fit_focal(curve, truth, [0, 1], grid, criterion="max") == 950.0  # max error 2.0 / 3.0 mm
    assert sizing._fit_focal(curve, truth, [0], grid) == 900.0
    assert sizing._implied_focal(curve[:, 0], 0.058, grid) == pytest.approx(950.0)
    assert sizing._implied_focal(curve[:, 0], 0.070, grid) is None  # outside the grid's range


def test_real_frame_estimators_and_targets(shared_data, tmp_path):
    scene = sizing.load_calipered(shared_data)
    assert len(scene.tags) == 10 and scene.spheres == ["BALL_060", "BALL_120"]
    assert len(scene.group("occluded")) == 4 and len(scene.group("unoccluded")) == 4
    grid = np.array([920.0, 980.0, 1040.0])
    result = sizing.run_sizing(tmp_path, data_dir=shared_data, num=0, grid=grid, estimators=("silhouette", "circle"))
    real = result["real"]
    sil, circle = real["estimators"]["silhouette"], real["estimators"]["circle"]
    assert sil["focal_px"]["factory"] == pytest.approx(917.12, abs=0.01) and sil["focal_px"]["authors"] == 1040.0
    # the perspective silhouette is far closer to the calipers than the enclosing circle at any f rule
    for rule in sizing.FOCAL_RULES:
        assert sil["rules"][rule]["apples"]["mae_mm"] < circle["rules"][rule]["apples"]["mae_mm"]
    for tag, obj in sil["rules"]["spheres"]["objects"].items():
        assert obj["estimator"] == "silhouette" and obj["reason"] != "merged"
    assert set(sil["rules"]["calipers"]["leave_one_out"]["objects"]) == set(scene.tags)
    # the lens rules: f and k1 from the spheres only; from their sizes alone the fit is exact on them
    # (two numbers, two parameters) and pays with spheres that are no longer round
    lens, sizes_only = sil["rules"]["spheres_lens"], sil["rules"]["spheres_lens_sizes"]
    assert (lens["parameters"], lens["constraints"]) == (2, 4) and sizes_only["constraints"] == 2
    assert sizes_only["spheres"]["max_mm"] < 1.0 and lens["k1"] < sizes_only["k1"]
    assert max(map(abs, sizes_only["sphere_elongation"].values())) > max(map(abs, lens["sphere_elongation"].values()))
    assert "spheres_lens" not in circle["rules"] and set(sil["implied_focal_px_lens"]["objects"]) == set(scene.tags)
    assert set(sil["rules"]["spheres"]["leave_one_out"]["objects"]) == set(scene.spheres)
    rows = {(t["target"], t["where"].split()[0]) for t in result["targets"]}
    assert ("spheres_max_error", "spheres") in rows and ("unoccluded_apples_mae", "factory") in rows
    for t in result["targets"]:
        assert t["met"] == (t["value_mm"] <= t["limit_mm"])
        assert (t["missed_by_mm"] is None) == t["met"]
    saved = json.loads((tmp_path / "sizing.json").read_text())
    assert saved["real"]["objects"]["BALL_120"]["caliper_m"] == 0.12
    markdown = (tmp_path / "sizing.md").read_text()
    assert "| silhouette | spheres |" in markdown and "implied f" in markdown and "Targets" in markdown
    assert "| silhouette | spheres_lens |" in markdown and "implied f at k1=" in markdown
    assert (tmp_path / "sizing_scatter.png").stat().st_size > 10_000
    assert real["tagged_objects"]["range_1.2m"].get("out_of_range", 0) > real["tagged_objects"]["defaults"].get(
        "out_of_range", 0)


def test_synthetic_part_and_cli_without_real_data(tmp_path, capsys):
    result = sizing.run_sizing(tmp_path / "syn", data_dir=None, num=1, synthetic_estimators=("silhouette",))
    syn = result["synthetic"]["summary"]
    assert set(syn) == {"silhouette", "silhouette (no working range)"}
    assert syn["silhouette"]["n"] > 0 and syn["silhouette"]["diameter_mae_mm"] < 5.0
    assert {t["target"] for t in result["targets"]} == {"synthetic_centre_p95", "synthetic_pick_xy_median",
                                                         "synthetic_pick_z_median"}
    empty = tmp_path / "no-data"
    empty.mkdir()
    assert main(["experiment", "sizing", "--num", "0", "--data", str(empty), "--out", str(tmp_path / "cli")]) == 0
    assert "Nothing was run" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["experiment", "sizing", "--out"])
    for experiment in ("sizing", "localization"):  # the shared scene arguments are checked the same way
        assert main(["experiment", experiment, "--num", "-1", "--data", str(empty), "--out", str(tmp_path / "neg")]) == 2
        assert "--num must be >= 0, got -1" in capsys.readouterr().err
    assert not (tmp_path / "neg").exists()
    shutil.rmtree(tmp_path / "cli")
