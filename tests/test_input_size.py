"""The network input size as a setting: --input-size on train / val / predict / model info, the size a
checkpoint records and runs at, and model.* overrides on a checkpoint (honoured or refused, never ignored).

The size a command reports is checked against the tensor the network was actually given: every
SOLOv2 forward here goes through ``SOLOv2Inference.run_network``, which the tests record.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from pomona.cli import main
from pomona.engine.checkpoint import load_checkpoint, load_model, save_checkpoint
from pomona.engine.config import dump_config, load_config
from pomona.engine.input_size import input_size_of, parse_input_size, set_input_size
from pomona.errors import ConfigError, ModelError
from pomona.inference import REFERENCE, SOLOv2Inference, prepare_inference
from pomona.models import build_model

from test_localize import INTR

FRAME_W, FRAME_H = 128, 96  # the synthetic scenes and the predict frame


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture()
def network_inputs(monkeypatch):
    """Shapes (H, W) of every batch a SOLOv2 network runs on."""
    shapes = []
    original = SOLOv2Inference.run_network

    def recording(self, x):
        shapes.append(tuple(x.shape[-2:]))
        return original(self, x)

    monkeypatch.setattr(SOLOv2Inference, "run_network", recording)
    return shapes


def run_cli(capsys, *argv):
    capsys.readouterr()
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


# ----------------------------------------------------------------------------- parsing

@pytest.mark.parametrize("text, expected", [("640", (640, 640)), ("640x480", (480, 640)), ("480X640", (480, 640)),
                                            (" 96 ", (96, 96)), (320, (320, 320))])
def test_parse_input_size(text, expected):
    assert parse_input_size(text) == expected


@pytest.mark.parametrize("text", ["0", "abc", "640x", "x480", "640x480x3", "-5", "16", "64x0", "6.5", ""])
def test_bad_input_sizes_name_the_flag(text):
    with pytest.raises(ConfigError, match="--input-size: input size"):
        parse_input_size(text)


@pytest.mark.parametrize("verb", [
    ["data", "info", "{tmp}/none.json"],
    ["train", "{tmp}/none.yaml"],
    ["val", "{tmp}/none.pt"],
    ["predict", "--model", "{tmp}/none.pt", "{tmp}", "--out", "{tmp}/out"],
    ["model", "info", "solov2_tiny", "--no-latency"],
])
@pytest.mark.parametrize("bad", ["0", "abc", "640x"])
def test_cli_bad_input_size_exits_2_before_reading_anything(verb, bad, tmp_path, capsys):
    code, _, err = run_cli(capsys, *[v.format(tmp=tmp_path) for v in verb], "--input-size", bad)
    assert code == 2
    assert "--input-size: input size" in err and repr(bad) in err


# ----------------------------------------------------------------------------- the helper

def test_set_input_size_changes_the_transform_the_identity_and_the_inference_paths():
    model = build_model("solov2_tiny", num_classes=1).eval()
    model.pomona_name, model.pomona_kwargs = "solov2_tiny", {"num_classes": 1}
    assert input_size_of(model) == {"min_size": 128, "max_size": 128}
    set_input_size(model, 64, 96)
    assert model.transform.min_size == (64,) and model.transform.max_size == 96
    assert model.pomona_kwargs == {"num_classes": 1, "min_size": 64, "max_size": 96}
    image = torch.rand(3, FRAME_H, FRAME_W)
    fast = prepare_inference(model, REFERENCE)
    x, resized, _ = fast.preprocess([image])
    assert resized == [(64, 85)] and tuple(x.shape[-2:]) == (64, 96)  # 96x128 * 2/3, padded to 32
    set_input_size(fast, 32)  # on a prepared model: its own copy of the transform, max_size kept
    assert fast.preprocess([image])[1] == [(32, 42)] and input_size_of(fast) == {"min_size": 32, "max_size": 96}
    assert model.transform.min_size == (64,)  # the prepared copy is separate
    set_input_size(model, [48, 64])
    assert input_size_of(model) == {"min_size": 64, "max_size": 96, "train_min_sizes": [48, 64]}
    with pytest.raises(ModelError, match="no resize transform"):
        set_input_size(torch.nn.Conv2d(3, 3, 1), 64)


def test_set_input_size_on_a_torchvision_rcnn_and_its_inference_path():
    from test_engine_tiny_model import build_tiny_maskrcnn

    model = build_tiny_maskrcnn().eval()
    fast = prepare_inference(model, REFERENCE)
    set_input_size(fast, 64, 64)
    assert fast.model.transform.min_size == (64,) and model.transform.min_size == (96,)
    seen = []
    fast.model.backbone.register_forward_pre_hook(lambda module, args: seen.append(tuple(args[0].shape[-2:])))
    fast([torch.rand(3, FRAME_H, FRAME_W)])
    assert seen == [(64, 64)]  # 96x128 -> 48x64, padded to 32


def test_checkpoint_records_the_trained_size_and_the_model_runs_at_it(tmp_path):
    model = build_model("solov2_tiny", num_classes=1, min_size=64, max_size=96)
    # model_kwargs that leave the size to the builder's default (128): the recorded size still wins
    path = save_checkpoint(tmp_path / "m.pt", model, model_name="solov2_tiny", model_kwargs={"num_classes": 1})
    assert load_checkpoint(path)["input_size"] == {"min_size": 64, "max_size": 96}
    loaded = load_model(path)
    assert input_size_of(loaded) == {"min_size": 64, "max_size": 96}
    assert loaded.pomona_kwargs["min_size"] == 64  # a checkpoint saved from it records it too


# ----------------------------------------------------------------------------- the commands

@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """`pomona train --input-size 96`: solov2_tiny, 2 iterations on 128x96 synthetic scenes."""
    pytest.importorskip("pomona.data.synthetic")
    tmp = tmp_path_factory.mktemp("input_size")
    config = load_config(None, [
        "model.name=solov2_tiny", f"output_dir={tmp / 'run'}",
        "data.train.source=synthetic", f"data.train.kwargs={{num: 2, seed: 0, size: [{FRAME_W}, {FRAME_H}]}}",
        "data.val.source=synthetic", f"data.val.kwargs={{num: 1, seed: 50, size: [{FRAME_W}, {FRAME_H}]}}",
        "solver.batch_size=1", "solver.epochs=1", "solver.warmup_iters=1", "solver.clip_grad_norm=10",
        "train.progress=false", "train.evaluate=false", "eval.flops=false", "eval.max_overlays=0",
    ])
    path = tmp / "tiny.yaml"
    path.write_text(dump_config(config))
    torch.set_num_threads(1)
    code = main(["train", str(path), "--input-size", "96", "--json"])
    assert code == 0
    return tmp, path, tmp / "run" / "checkpoint_last.pt"


def test_train_records_the_input_size(trained, capsys):
    tmp, config, ckpt = trained
    data = load_checkpoint(ckpt)
    assert data["iteration"] == 2
    assert data["input_size"] == {"min_size": 96, "max_size": 96}
    assert (data["model_kwargs"]["min_size"], data["model_kwargs"]["max_size"]) == (96, 96)
    code, _, err = run_cli(capsys, "train", config, "--input-size", "96", "model.kwargs.min_size=64")
    assert code == 2 and "given twice" in err and "model.kwargs.min_size=64" in err


def test_val_runs_at_the_checkpoints_size_or_the_flags(trained, capsys, network_inputs):
    tmp, _, ckpt = trained
    code, out, _ = run_cli(capsys, "val", ckpt, "--out", tmp / "v96", "--json")
    assert code == 0
    metrics = json.loads(out)
    assert metrics["input_size"] == {"min_size": 96, "max_size": 96, "source": "the checkpoint"}
    assert network_inputs == [(96, 96)]  # 96x128 * 0.75 = 72x96, padded to 32
    assert json.loads((tmp / "v96" / "metrics.json").read_text())["input_size"]["min_size"] == 96
    network_inputs.clear()
    code, out, _ = run_cli(capsys, "val", ckpt, "--input-size", "128", "--out", tmp / "v128")
    assert code == 0
    assert "input size: shorter side 128, longer side at most 128 (from --input-size)" in out
    assert network_inputs == [(96, 128)]  # 96x128 at scale 1


def test_val_model_overrides_on_a_checkpoint_take_effect_or_are_refused(trained, capsys, network_inputs):
    tmp, config, ckpt = trained
    code, out, _ = run_cli(capsys, "val", ckpt, "model.kwargs.min_size=64", "--out", tmp / "v64", "--json")
    assert code == 0
    # min_size overridden, max_size kept from the checkpoint: 96x128 * 2/3 = 64x85, padded to 64x96
    assert json.loads(out)["input_size"] == {"min_size": 64, "max_size": 96, "source": "model.kwargs override"}
    assert network_inputs == [(64, 96)]
    # a YAML config target evaluates the run's checkpoint, with the same rule
    network_inputs.clear()
    code, out, _ = run_cli(capsys, "val", config, "model.kwargs={min_size: 128, max_size: 128}", "--json")
    assert code == 0 and json.loads(out)["input_size"]["min_size"] == 128 and network_inputs == [(96, 128)]
    code, _, err = run_cli(capsys, "val", ckpt, "model.kwargs.attention=both")
    assert code == 2
    assert "'model.kwargs.attention=both' cannot apply to a checkpoint" in err and "--input-size" in err
    code, _, err = run_cli(capsys, "val", ckpt, "model.name=solov2_r50")
    assert code == 2 and "'model.name=solov2_r50' cannot apply to a checkpoint" in err
    code, _, err = run_cli(capsys, "val", ckpt, "--input-size", "128", "model.kwargs.min_size=64")
    assert code == 2 and "given twice" in err
    code, _, err = run_cli(capsys, "val", ckpt, "model.kwargs.min_size=abc")
    assert code == 2 and "input size must be whole pixels" in err


def _frame_folder(folder: Path) -> Path:
    folder.mkdir()
    cv2.imwrite(str(folder / "s_color.png"), np.full((FRAME_H, FRAME_W, 3), 120, np.uint8))
    cv2.imwrite(str(folder / "s_depth.png"), np.full((FRAME_H, FRAME_W), 700, np.uint16))
    INTR.scaled(FRAME_W, FRAME_H).save(folder / "intrinsics.json")
    return folder


def test_predict_runs_at_the_checkpoints_size_or_the_flags(trained, capsys, network_inputs):
    tmp, _, ckpt = trained
    frames = _frame_folder(tmp / "frames")
    code, out, _ = run_cli(capsys, "predict", "--model", ckpt, frames, "--out", tmp / "p96", "--reference", "--json")
    assert code == 0
    assert json.loads(out)["input_size"] == {"min_size": 96, "max_size": 96, "source": "the checkpoint"}
    assert network_inputs == [(96, 96)]
    network_inputs.clear()
    code, out, _ = run_cli(capsys, "predict", "--model", ckpt, frames, "--out", tmp / "p", "--input-size", "128x64")
    assert code == 0  # 128x64: shorter side 64, longer at most 128 -> 96x128 * 2/3 = 64x85, padded to 64x96
    assert "input size: shorter side 64, longer side at most 128 (from --input-size)" in out
    assert network_inputs == [(64, 96)]
    code, _, err = run_cli(capsys, "predict", "--masks", "gt", frames, "--out", tmp / "g", "--input-size", "96")
    assert code == 2 and "--input-size" in err


def test_model_info_of_a_checkpoint_says_where_its_size_comes_from(trained, capsys):
    _, _, ckpt = trained
    code, out, _ = run_cli(capsys, "model", "info", ckpt, "--input", f"{FRAME_W}x{FRAME_H}", "--no-latency", "--json")
    assert code == 0
    info = json.loads(out)
    assert info["model"] == "solov2_tiny" and info["checkpoint"] == str(ckpt)
    assert info["input_size"] == {"min_size": 96, "max_size": 96, "source": "the checkpoint"}
    assert info["network_input"] == {"width": 96, "height": 96}  # the 128x96 frame resized, padded
    code, out, _ = run_cli(capsys, "model", "info", ckpt, "--input", f"{FRAME_W}x{FRAME_H}", "--input-size", "128",
                           "--no-latency")
    assert code == 0 and "input size shorter side 128, longer side at most 128 (from --input-size)" in out
    assert "at 128x96" in out


def test_demo_runs_a_checkpoint_at_the_flags_size(trained, capsys, network_inputs):
    tmp, _, ckpt = trained
    code, out, _ = run_cli(capsys, "demo", "--model", ckpt, "--num", "1", "--size", f"{FRAME_W}x{FRAME_H}",
                           "--input-size", "64", "--real", "0", "--out", tmp / "demo", "--json")
    assert code == 0
    assert json.loads(out)["settings"]["input_size"] == {"min_size": 64, "max_size": 64, "source": "--input-size"}
    assert network_inputs == [(64, 64)]  # 96x128 * 0.5 = 48x64, padded to 32
    assert "the model resizes to: shorter side 64, longer side at most 64" in (tmp / "demo" / "report.md").read_text()
