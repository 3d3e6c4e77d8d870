"""The comparison experiment with all five of the segmentation paper's methods: its Table 2 numbers,
the Fig. 8 bar chart and the Fig. 9 P-R plot, and a compare run through YOLACT and MS R-CNN rows."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from pomona.engine import metrics as M
from pomona.engine.evaluate import evaluate, pr_curve_points
from pomona.experiments import tables
from pomona.experiments.tables import Row

from test_experiments import _base, _is_png
from test_engine_tiny_model import tiny_circles  # noqa: F401  (registers test_tiny_segmenter)

pytestmark = pytest.mark.usefixtures("one_torch_thread")
ROOT = Path(__file__).resolve().parents[1]


def test_table2_has_all_five_methods_and_agrees_with_the_papers_text():
    t = tables.PAPER_TABLE2
    assert list(t) == ["mask_rcnn_r50_fpn", "mask_scoring_rcnn_r50_fpn", "yolact_r50_fpn", "solov2_r50",
                       "solov2_effv2s_att"]
    ours, yolact, ms, mask = t["solov2_effv2s_att"], t["yolact_r50_fpn"], t["mask_scoring_rcnn_r50_fpn"], \
        t["mask_rcnn_r50_fpn"]
    # differences the text quotes (section 3.5): over YOLACT +7.9 mIoU, +2.3 F1, +4.4 mAP; over Mask R-CNN and
    # MS R-CNN +0.2 / +0.6 F1, +1.1 / +2.7 mIoU, +2.3 / +2.1 mAP; 15.94M fewer params and 78 fewer GFLOPs than MS R-CNN
    assert round(ours["miou"] - yolact["miou"], 1) == 7.9 and round(ours["f1"] - yolact["f1"], 1) == 2.3
    assert round(ours["map"] - yolact["map"], 1) == 4.4
    assert [round(ours["f1"] - r["f1"], 1) for r in (mask, ms)] == [0.2, 0.6]
    assert [round(ours["miou"] - r["miou"], 1) for r in (mask, ms)] == [1.1, 2.7]
    assert [round(ours["map"] - r["map"], 1) for r in (mask, ms)] == [2.3, 2.1]
    assert round(ms["params_m"] - ours["params_m"], 2) == 15.94 and ms["gflops"] - ours["gflops"] == 78
    assert round(ours["fps"] - ms["fps"], 1) == 2.8 and mask["gflops"] - ours["gflops"] == 39


@pytest.mark.parametrize("name", ["compare_paper.yaml", "compare_cpu.yaml"])
def test_compare_configs_have_a_row_for_every_method(name):
    extra = [] if "cpu" in name else ["data.train.path=a", "data.val.path=b"]
    spec = tables.load_experiment(ROOT / "configs" / "experiments" / name, extra)
    models = {r.model for r in spec["rows"]}
    assert {"mask_rcnn_r50_fpn", "mask_scoring_rcnn_r50_fpn", "yolact_r50_fpn"} <= models
    if name == "compare_paper.yaml":
        assert [r.model for r in spec["rows"]] == list(tables.PAPER_TABLE2)
        assert [r.paper for r in spec["rows"]] == list(tables.PAPER_TABLE2.values())


def test_pr_curve_points_thin_the_curve_and_keep_its_ends():
    rng = np.random.default_rng(0)
    matches = {"scores": rng.uniform(0, 1, 500), "matched": rng.uniform(0, 1, 500) < 0.6,
               "gt_match_score": np.zeros(400)}
    full = M.precision_recall_curve(matches)
    thin = pr_curve_points(matches, max_points=50)
    assert len(thin["recall"]) == 50
    assert thin["recall"][0] == full["recall"][0] and thin["recall"][-1] == full["recall"][-1]
    assert set(thin["thresholds"]) <= set(full["thresholds"].tolist())
    small = pr_curve_points({k: v[:10] for k, v in matches.items()})
    assert small["precision"] == M.precision_recall_curve({k: v[:10] for k, v in matches.items()})["precision"].tolist()
    empty = pr_curve_points({"scores": np.zeros(0), "matched": np.zeros(0, bool), "gt_match_score": np.zeros(3)})
    assert empty == {"recall": [], "precision": [], "thresholds": []}


def _fake_result(name, f1, curve=True, paper=None):
    summary = {"f1": f1, "map": f1 - 0.05, "miou": f1 - 0.1, "coco_ap": 0.4, "recall": 0.7, "precision": 0.8,
               "ap_iou": 0.75, "iou_threshold": 0.5}
    pr = {"recall": [0.1, 0.5, 0.7], "precision": [1.0, 0.9, 0.8], "thresholds": [0.9, 0.5, 0.1]} if curve else None
    return {"name": name, "summary": summary, "paper": paper or {}, "metrics": {"pr_curve": pr}}


def test_figures_draw_with_and_without_paper_numbers_and_curves():
    results = [_fake_result("A", 0.8, paper={"f1": 88.3, "map": 87.8, "miou": 82.1}), _fake_result("B", 0.6, curve=False)]
    assert tables.compare_bar_chart(results, "t")[:8] == b"\x89PNG\r\n\x1a\n"
    assert tables.compare_bar_chart(results[1:], "t")[:8] == b"\x89PNG\r\n\x1a\n"  # no paper numbers at all
    assert tables.compare_pr_plot(results, "t")[:8] == b"\x89PNG\r\n\x1a\n"


def test_compare_with_yolact_and_ms_rcnn_rows_writes_both_figures(tmp_path):
    train_data, val_data = tiny_circles(2, seed=0), tiny_circles(2, seed=7)
    small = {"min_size": 64, "max_size": 64}
    paper = tables.PAPER_TABLE2["yolact_r50_fpn"]
    rows = [Row("YOLACT", model="yolact_tiny", kwargs=small, paper=paper),
            Row("MS R-CNN", model="mask_scoring_rcnn_tiny", kwargs=small),
            Row("SOLOv2", model="solov2_tiny", kwargs=small)]
    spec = {"base": _base("solver.epochs=1", "solver.base_lr=0.001"), "rows": rows}
    result = tables.run_compare(spec, tmp_path, train_dataset=train_data, val_dataset=val_data)
    files = result["files"]
    assert _is_png(files["plot"]) and _is_png(files["pr_plot"]) and files["pr_plot"].endswith("compare_pr.png")
    markdown = open(files["markdown"]).read()
    assert "compare_pr.png" in markdown and "Fig. 9" in markdown
    # the paper's numbers in their own labelled columns, beside the measured ones
    yolact_line = next(line for line in markdown.splitlines() if line.startswith("| YOLACT"))
    assert yolact_line.rstrip(" |").endswith("| 86.2 | 85.7 | 75.3 | 61 | 34.73 | 51.4")
    payload = json.loads(open(files["json"]).read())
    by_name = {r["name"]: r for r in payload["rows"]}
    # each row's stored curve is the one an independent evaluation of its checkpoint gives
    from pomona.engine.checkpoint import load_model

    row = by_name["MS R-CNN"]
    torch.manual_seed(0)
    metrics = evaluate(load_model(row["checkpoint"]), val_data, iou_threshold=0.5, flops=False, max_overlays=0)
    assert row["metrics"]["pr_curve"] == metrics["pr_curve"]
    assert row["summary"]["params_m"] == pytest.approx(metrics["params"] / 1e6)
