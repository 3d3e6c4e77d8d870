"""The built-in model on real orchard data it never trained on (skipped where ../shared/data is absent).

Its training data are AppleBBCH81 *train* and AppleBBCH76 crops plus synthetic scenes (MODEL_CARD.md); the
photos here come from AppleBBCH81 *val* (split by source photo) and the Azure Kinect frame.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from pomona.cli import main
from pomona.data.formats import load_dataset
from pomona.demo import demo_checkpoint_path
from pomona.engine.checkpoint import load_checkpoint, load_model
from pomona.experiments.real_data import match_boxes


@pytest.fixture(autouse=True, scope="module")
def _threads():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _val_crops(shared_data, count=2, min_boxes=4):
    val = load_dataset(shared_data / "applebbch81" / "val.json")
    picked = [i for i, r in enumerate(val.records) if len(r["boxes"]) >= min_boxes][:count]
    return val, picked


def test_predict_with_the_builtin_model_finds_most_apples_of_real_val_crops(shared_data, tmp_path, capsys):
    val, picked = _val_crops(shared_data)
    images = [str(val.records[i]["image_path"]) for i in picked]
    assert main(["predict", *images, "--out", str(tmp_path), "--no-overlay", "--json"]) == 0  # built-in by default
    capsys.readouterr()
    found = total = 0
    for i in picked:
        record = val.records[i]
        stem = record["image_path"].stem
        result = json.loads(next(tmp_path.glob(f"{stem}*.json")).read_text())
        boxes = np.array([a["box_px"] for a in result["apples"] if a["box_px"] is not None], np.float32)
        gt = np.asarray(record["boxes"], np.float32)
        found += match_boxes(gt, boxes, 0.5)
        total += len(gt)
    assert total >= 8 and found >= total / 2, f"found {found} of {total} annotated apples"


def test_builtin_model_card_numbers_travel_with_the_weights():
    data = load_checkpoint(demo_checkpoint_path())
    assert "ema" not in data and "optimizer" not in data  # weights only
    metrics = data["metrics"]
    assert 0.0 < data["score_threshold"] < 1.0
    assert metrics["val"]["bbox"]["AP50"] > 0.5  # measured on AppleBBCH81 val when it was made
    kwargs = data["model_kwargs"]
    assert kwargs["position_prior"] is True and kwargs["grid_reference"] == 320
    assert demo_checkpoint_path().stat().st_size <= 25e6


def test_builtin_model_finds_tagged_apples_of_the_real_kinect_frame(shared_data):
    from pomona.engine.input_size import set_input_size
    from pomona.experiments.real_data import tagged_apples_found

    model = load_model(demo_checkpoint_path())
    set_input_size(model, 720, 1280)
    result = tagged_apples_found(model, shared_data, score_threshold=load_checkpoint(demo_checkpoint_path())
                                 ["score_threshold"])
    assert result["apples"]["count"] == 26
    assert result["apples"]["share"] >= 0.5, result["apples"]
