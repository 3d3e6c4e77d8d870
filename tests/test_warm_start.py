"""Warm start (``model.weights``) across runs whose losses keep different training-progress buffers."""

from __future__ import annotations

import pytest
import torch

from pomona.engine.checkpoint import save_checkpoint
from pomona.engine.config import load_config
from pomona.engine.train import build_model_from_config
from pomona.errors import CheckpointError
from pomona.models import build_model


def _config(weights, mask_loss):
    return load_config(None, ["model.name=solov2_tiny",
                              f"model.kwargs={{min_size: 64, max_size: 64, mask_loss: {mask_loss}}}",
                              f"model.weights={weights}"])


def _saved(tmp_path, mask_loss, boxinst_iter=None):
    torch.manual_seed(3)
    model = build_model("solov2_tiny", min_size=64, max_size=64, mask_loss=mask_loss)
    if boxinst_iter is not None:
        model.boxinst_iter.fill_(boxinst_iter)
    return model, save_checkpoint(tmp_path / f"{mask_loss}.pt", model, model_name="solov2_tiny",
                                  model_kwargs={"min_size": 64, "max_size": 64, "mask_loss": mask_loss})


def _weights_equal(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    keys = [k for k in sa if k != "boxinst_iter"]
    assert keys == [k for k in sb if k != "boxinst_iter"]
    return all(torch.equal(sa[k], sb[k]) for k in keys)


def test_boxinst_weights_fine_tune_with_the_dice_loss(tmp_path):
    source, path = _saved(tmp_path, "boxinst", boxinst_iter=1234)
    model = build_model_from_config(_config(path, "dice"))
    assert "boxinst_iter" not in model.state_dict()
    assert _weights_equal(model, source)


def test_a_warm_start_restarts_the_boxinst_ramp(tmp_path):
    source, path = _saved(tmp_path, "boxinst", boxinst_iter=1234)
    model = build_model_from_config(_config(path, "boxinst"))
    assert int(model.boxinst_iter) == 0 and _weights_equal(model, source)
    source, path = _saved(tmp_path, "dice")
    model = build_model_from_config(_config(path, "boxinst"))
    assert int(model.boxinst_iter) == 0 and _weights_equal(model, source)


def test_real_mismatches_are_still_refused(tmp_path):
    model = build_model("solov2_tiny", min_size=64, max_size=64)
    state = {k: v for k, v in model.state_dict().items()}
    state.pop(next(iter(state)))
    path = save_checkpoint(tmp_path / "cut.pt", model, model_name="solov2_tiny", model_kwargs={})
    data = torch.load(path, weights_only=True)
    data["model"] = state
    torch.save(data, path)
    with pytest.raises(CheckpointError, match="do not fit"):
        build_model_from_config(_config(path, "dice"))
