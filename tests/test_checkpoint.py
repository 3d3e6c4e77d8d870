"""Checkpoints: safe round trips, model rebuilding by name, RNG states, and clear errors."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch

from pomona.engine.checkpoint import (
    attach_identity, capture_rng_state, export_weights, load_checkpoint, load_model, restore_rng_state, save_checkpoint,
)
from pomona.errors import CheckpointError
from pomona.models import build_model

import test_engine_tiny_model  # noqa: F401  (registers test_tiny_segmenter)


def _model(width=8):
    torch.manual_seed(0)
    model = build_model("test_tiny_segmenter", num_classes=1, width=width)
    return attach_identity(model, "test_tiny_segmenter", {"num_classes": 1, "width": width})


def test_round_trip_with_optimizer_scheduler_and_state(tmp_path):
    model = _model()
    opt = torch.optim.SGD(model.parameters(), lr=0.1, momentum=0.9)
    sched = torch.optim.lr_scheduler.StepLR(opt, 2)
    model.train()
    x = torch.rand(3, 16, 16)
    loss = model([x], [{"masks": torch.ones(1, 16, 16, dtype=torch.uint8)}])["loss_mask"]
    loss.backward()
    opt.step()
    sched.step()
    path = save_checkpoint(tmp_path / "c.pt", model, opt, sched, epoch=3, iteration=17, config={"a": [1, 2.5, None]})
    data = load_checkpoint(path)
    assert data["epoch"] == 3 and data["iteration"] == 17 and data["config"] == {"a": [1, 2.5, None]}
    assert data["model_name"] == "test_tiny_segmenter" and data["model_kwargs"] == {"num_classes": 1, "width": 8}
    opt2 = torch.optim.SGD(_model().parameters(), lr=0.1, momentum=0.9)
    opt2.load_state_dict(data["optimizer"])
    assert torch.equal(opt2.state_dict()["state"][0]["momentum_buffer"], opt.state_dict()["state"][0]["momentum_buffer"])
    assert data["scheduler"]["last_epoch"] == 1
    assert not list(tmp_path.glob(".*tmp"))  # the atomic write left no temporary file


def test_load_model_rebuilds_by_name_and_predicts_the_same(tmp_path):
    model = _model(width=6)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    save_checkpoint(tmp_path / "m.pt", model)
    rebuilt = load_model(tmp_path / "m.pt")
    assert not rebuilt.training and rebuilt.pomona_name == "test_tiny_segmenter"
    x = torch.rand(1, 3, 20, 24)
    model.eval()
    assert torch.equal(rebuilt.body(x), model.body(x))


def test_rng_states_round_trip_through_a_weights_only_file(tmp_path):
    random.seed(1), np.random.seed(2), torch.manual_seed(3)
    model = _model()
    save_checkpoint(tmp_path / "r.pt", model, rng=capture_rng_state())
    expected = (random.random(), np.random.rand(), torch.rand(1).item())
    random.seed(9), np.random.seed(9), torch.manual_seed(9)
    restore_rng_state(load_checkpoint(tmp_path / "r.pt")["rng"])
    assert (random.random(), np.random.rand(), torch.rand(1).item()) == expected


def test_errors_name_the_file(tmp_path):
    with pytest.raises(CheckpointError, match="missing.pt: checkpoint file not found"):
        load_model(tmp_path / "missing.pt")
    good = save_checkpoint(tmp_path / "good.pt", _model())
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: len(good.read_bytes()) // 2])
    with pytest.raises(CheckpointError, match="truncated.pt: truncated or not a torch checkpoint"):
        load_model(truncated)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": _model().state_dict()}, foreign)
    with pytest.raises(CheckpointError, match="foreign.pt: not a pomona checkpoint"):
        load_model(foreign)
    unsafe = tmp_path / "unsafe.pt"
    torch.save({"format": "pomona-checkpoint", "model": {}, "obj": _Unsafe()}, unsafe)
    with pytest.raises(CheckpointError, match="unsafe.pt: not a safe checkpoint"):
        load_model(unsafe)


class _Unsafe:
    pass


def test_wrong_architecture_and_unknown_model(tmp_path):
    data = save_checkpoint(tmp_path / "w.pt", _model(width=8))
    blob = torch.load(data, weights_only=True)
    blob["model_kwargs"] = {"num_classes": 1, "width": 4}
    torch.save(blob, tmp_path / "wrong.pt")
    with pytest.raises(CheckpointError, match="wrong.pt: weights do not fit the model"):
        load_model(tmp_path / "wrong.pt")
    blob["model_name"] = "no_such_model"
    torch.save(blob, tmp_path / "unknown.pt")
    with pytest.raises(CheckpointError, match="unknown.pt: cannot rebuild model 'no_such_model'"):
        load_model(tmp_path / "unknown.pt")
    plain = torch.nn.Linear(2, 2)
    save_checkpoint(tmp_path / "anon.pt", plain)
    with pytest.raises(CheckpointError, match="does not name its model"):
        load_model(tmp_path / "anon.pt")


def test_only_tensors_and_primitives_are_stored(tmp_path):
    with pytest.raises(CheckpointError, match="cannot store checkpoint.extra"):
        save_checkpoint(tmp_path / "x.pt", _model(), extra=object())
    assert not (tmp_path / "x.pt").exists()


def test_exported_weights_are_smaller_and_load_the_same_model(tmp_path):
    model = _model(width=8)
    opt = torch.optim.SGD(model.parameters(), lr=0.1, momentum=0.9)
    model.train()
    model([torch.rand(3, 16, 16)], [{"masks": torch.ones(1, 16, 16, dtype=torch.uint8)}])["loss_mask"].backward()
    opt.step()
    full = save_checkpoint(tmp_path / "full.pt", model, opt, config={"seed": 0}, categories=["apple"])
    slim = export_weights(full, tmp_path / "slim.pt", metrics={"f1": 0.5})
    half = export_weights(full, tmp_path / "half.pt", half=True)
    assert half.stat().st_size < slim.stat().st_size < full.stat().st_size
    data = load_checkpoint(slim)
    assert "optimizer" not in data and data["categories"] == ["apple"] and data["metrics"] == {"f1": 0.5}
    x = torch.rand(1, 3, 12, 12)
    model.eval()
    assert torch.equal(load_model(slim).body(x), model.body(x))
    torch.testing.assert_close(load_model(half).body(x), model.body(x), atol=1e-2, rtol=1e-2)
