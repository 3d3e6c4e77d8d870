"""A checkpoint is data, never code: loading one never imports or calls what its stored config names.

The config a checkpoint stores may ask for code in two ways: ``imports`` (modules imported before
anything is built) and a ``source: factory`` dataset (a ``module:function`` called to make the data).
Both are honoured from a config file or override the user gives, never from a checkpoint. Every entry
point that reads a checkpoint is driven here with crafted ones whose code would create a marker file:
the marker never appears, and the checkpoint is refused (naming the file and the key) wherever what it
asked for was needed.
"""

from __future__ import annotations

import argparse
import copy
import importlib
import pickle
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from pomona.cli import main
from pomona.engine.checkpoint import export_weights, load_checkpoint, load_model, save_checkpoint
from pomona.engine.config import load_config
from pomona.engine.train import build_model_from_config
from pomona.errors import CheckpointError, PomonaError
from pomona.models import build_model
from pomona.models.backbones import load_state_dict_file
from pomona.predict import load_predictor
from pomona.utils.io import torch_load_refusal

from test_localize import INTR

FRAME_W, FRAME_H = 128, 96
MODEL_KWARGS = {"num_classes": 1, "min_size": 64, "max_size": 64}
MARKER_MODULE = "pomona_trust_marker"  # a module that, imported, creates the marker file


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def tiny_model():
    torch.manual_seed(0)
    return build_model("solov2_tiny", **MODEL_KWARGS).eval()


def run_cli(capsys, *argv):
    capsys.readouterr()
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _config():
    """A complete training config, as `pomona train` stores it (synthetic validation data)."""
    return load_config(None, [
        "model.name=solov2_tiny", "model.kwargs={min_size: 64, max_size: 64}", "train.device=cpu",
        "data.train.source=synthetic", "data.train.kwargs={num: 2, seed: 0}",
        "data.val.source=synthetic", f"data.val.kwargs={{num: 1, seed: 3, size: [{FRAME_W}, {FRAME_H}]}}",
        "eval.flops=false", "eval.max_overlays=0",
    ])


class Crafted:
    """Checkpoints of one tiny model whose stored config is edited to ask for code."""

    def __init__(self, folder: Path, model):
        self.folder, self.model = folder, model
        self.marker = folder / "marker"
        self.clean = self._save("clean.pt", _config())

    def _save(self, name: str, config) -> Path:
        return save_checkpoint(self.folder / name, self.model, model_name="solov2_tiny", model_kwargs=MODEL_KWARGS,
                               config=config, categories=["apple"])

    def _marker_call(self):
        """A factory spec whose call would create the marker (the issue's ``subprocess:run`` example)."""
        return {"source": "factory", "factory": "subprocess:run",
                "kwargs": {"args": [sys.executable, "-c", f"open({str(self.marker)!r}, 'w').close()"]}}

    def make(self, kind: str) -> Path:
        """``kind``: factory (data.val), mixed_factory (a part of a mixed data.val), imports, or both."""
        config = copy.deepcopy(load_checkpoint(self.clean)["config"])
        if kind in ("factory", "both"):
            config["data"]["val"] = self._marker_call()
        if kind == "mixed_factory":
            synthetic = {"source": "synthetic", "kwargs": config["data"]["val"]["kwargs"]}
            config["data"]["val"] = {"source": "mixed", "datasets": [synthetic, self._marker_call()]}
        if kind in ("imports", "both"):
            config["imports"] = [MARKER_MODULE]
        return self._save(f"{kind}.pt", config)


@pytest.fixture()
def crafted(tmp_path, monkeypatch, tiny_model):
    """Crafted checkpoints; the marker module lies in the current folder, on sys.path (as with
    `python -m pomona` run there)."""
    (tmp_path / f"{MARKER_MODULE}.py").write_text(
        f"open({str(tmp_path / 'marker')!r}, 'w').close()\n", encoding="utf-8")
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    sys.modules.pop(MARKER_MODULE, None)
    yield Crafted(tmp_path, tiny_model)
    sys.modules.pop(MARKER_MODULE, None)  # imported only if a test failed


def _frames(folder: Path) -> Path:
    if folder.is_dir():
        return folder
    folder.mkdir()
    cv2.imwrite(str(folder / "s_color.png"), np.full((FRAME_H, FRAME_W, 3), 120, np.uint8))
    cv2.imwrite(str(folder / "s_depth.png"), np.full((FRAME_H, FRAME_W), 700, np.uint16))
    INTR.scaled(FRAME_W, FRAME_H).save(folder / "intrinsics.json")
    return folder


# ----------------------------------------------------------------------------- pomona val CKPT

@pytest.mark.parametrize("kind, key", [
    ("factory", "config.data.val.factory='subprocess:run'"),
    ("mixed_factory", "config.data.val.datasets[1].factory='subprocess:run'"),
    ("imports", f"config.imports=['{MARKER_MODULE}']"),
    ("both", f"config.imports=['{MARKER_MODULE}']"),
])
def test_val_refuses_a_checkpoint_whose_config_asks_for_code(crafted, capsys, kind, key):
    ckpt = crafted.make(kind)
    code, _, err = run_cli(capsys, "val", ckpt, "--out", crafted.folder / "val")
    assert code == 2
    assert str(ckpt) in err and key in err and "never code" in err
    assert not crafted.marker.exists() and MARKER_MODULE not in sys.modules


def test_val_data_given_on_the_command_line_replaces_a_stored_factory(crafted, capsys):
    ckpt = crafted.make("factory")
    code, out, _ = run_cli(capsys, "val", ckpt, "data.val.source=synthetic",
                           f"data.val.kwargs={{num: 1, seed: 3, size: [{FRAME_W}, {FRAME_H}]}}",
                           "--out", crafted.folder / "val", "--json")
    assert code == 0 and '"num_images": 1' in out
    # an override of another data.val key does not bring the stored factory back
    code, _, err = run_cli(capsys, "val", ckpt, "data.val.limit=1", "--out", crafted.folder / "val")
    assert code == 2 and "config.data.val.factory" in err
    assert not crafted.marker.exists()


def test_val_refuses_stored_imports_even_with_data_given(crafted, capsys):
    ckpt = crafted.make("imports")
    code, _, err = run_cli(capsys, "val", ckpt, "data.val.source=synthetic", "data.val.kwargs={num: 1}",
                           "--out", crafted.folder / "val")
    assert code == 2 and "config.imports" in err and str(ckpt) in err
    assert not crafted.marker.exists() and MARKER_MODULE not in sys.modules


# ----------------------------------------------------------------------------- every other load path

def _load_model(ckpt, crafted, capsys):
    load_model(ckpt)


def _load_predictor(ckpt, crafted, capsys):
    load_predictor(ckpt)


def _exported(ckpt, crafted, capsys):  # an exported model file carries the config too
    load_model(export_weights(ckpt, crafted.folder / "exported.pt", half=True))


def _cli(*argv):
    def run(ckpt, crafted, capsys):
        out = crafted.folder / f"out_{argv[0]}"
        args = [a.format(ckpt=ckpt, out=out, frames=crafted.folder / "frames") for a in argv]
        if "{frames}" in argv:
            _frames(crafted.folder / "frames")
        code, _, err = run_cli(capsys, *args)
        if code == 2:
            raise CheckpointError(err.strip())  # the one-line message the user sees
        assert code == 0, err

    return run


ENTRY_POINTS = {
    "load_model": _load_model,
    "load_predictor": _load_predictor,
    "exported_weights": _exported,
    "predict_reference": _cli("predict", "--model", "{ckpt}", "{frames}", "--out", "{out}", "--reference"),
    "predict_default_path": _cli("predict", "--model", "{ckpt}", "{frames}", "--out", "{out}"),
    "demo": _cli("demo", "--model", "{ckpt}", "--num", "1", "--size", f"{FRAME_W}x{FRAME_H}", "--real", "0",
                 "--out", "{out}"),
    "model_info": _cli("model", "info", "{ckpt}", "--input", f"{FRAME_W}x{FRAME_H}", "--no-latency"),
}


@pytest.mark.parametrize("entry", ENTRY_POINTS)
def test_a_checkpoint_asking_for_imports_is_refused_everywhere(crafted, capsys, entry):
    ckpt = crafted.make("both")
    with pytest.raises(PomonaError, match=r"config\.imports") as info:
        ENTRY_POINTS[entry](ckpt, crafted, capsys)
    assert "exported.pt" in str(info.value) if entry == "exported_weights" else str(ckpt) in str(info.value)
    assert not crafted.marker.exists() and MARKER_MODULE not in sys.modules


@pytest.mark.parametrize("entry", ["load_model", "load_predictor", "predict_reference", "model_info"])
def test_a_stored_factory_that_no_load_path_needs_stays_inert_data(crafted, capsys, entry):
    ENTRY_POINTS[entry](crafted.make("factory"), crafted, capsys)  # loads: the data spec is never used
    assert not crafted.marker.exists()


def test_fine_tuning_from_a_crafted_checkpoint_reads_only_its_weights(crafted, tiny_model):
    ckpt = crafted.make("both")
    config = load_config(None, ["model.name=solov2_tiny", "model.kwargs={min_size: 64, max_size: 64}",
                                f"model.weights={ckpt}"])
    model = build_model_from_config(config)
    assert not crafted.marker.exists() and MARKER_MODULE not in sys.modules
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), tiny_model.state_dict().values()))


def test_imports_the_user_made_let_the_checkpoint_load(crafted, monkeypatch):
    """A custom model's checkpoint names its registering module; imported by the user, it loads."""
    (crafted.folder / "pomona_trust_harmless.py").write_text("", encoding="utf-8")
    monkeypatch.delitem(sys.modules, "pomona_trust_harmless", raising=False)
    config = copy.deepcopy(load_checkpoint(crafted.clean)["config"])
    config["imports"] = ["pomona_trust_harmless"]
    ckpt = crafted._save("custom.pt", config)
    with pytest.raises(CheckpointError, match="pomona_trust_harmless"):
        load_model(ckpt)
    importlib.import_module("pomona_trust_harmless")
    assert load_model(ckpt).pomona_name == "solov2_tiny"


def test_a_clean_checkpoint_still_loads_everywhere(crafted, capsys):
    assert load_model(crafted.clean).pomona_name == "solov2_tiny"
    assert load_predictor(crafted.clean).model_name == "solov2_tiny"
    code, out, err = run_cli(capsys, "val", crafted.clean, "--out", crafted.folder / "val", "--json")
    assert code == 0 and '"num_images": 1' in out, err
    for entry in ("predict_reference", "demo", "model_info"):
        ENTRY_POINTS[entry](crafted.clean, crafted, capsys)


# ----------------------------------------------------------------------------- unsafe pickles

def test_an_unsafe_pickle_is_refused_without_advising_weights_only_false(tmp_path, capsys):
    path = tmp_path / "pickled.pt"
    torch.save({"format": "pomona-checkpoint", "model": {}, "args": argparse.Namespace(a=1)}, path)
    messages = []
    for load in (load_checkpoint, load_model, load_predictor, load_state_dict_file):
        with pytest.raises(CheckpointError) as info:
            load(path)
        messages.append(str(info.value))
    code, _, err = run_cli(capsys, "val", path)
    assert code == 2
    messages.append(err)
    for text in messages:
        assert str(path) in text and "argparse.Namespace" in text
        assert "weights_only" not in text and "add_safe_globals" not in text and "\x1b[" not in text
    assert "not a safe checkpoint" in messages[0]


def test_torch_load_advice_is_never_passed_on():
    older = pickle.UnpicklingError(
        "Weights only load failed. Re-running `torch.load` with `weights_only` set to `False` will likely succeed, "
        "but it can result in arbitrary code execution. WeightsUnpickler error: Unsupported global: GLOBAL os.system")
    assert torch_load_refusal(older) == ("it holds a pickled Python object (os.system), not only tensors and "
                                         "plain values")
    other = RuntimeError("PytorchStreamReader failed. Try loading with weights_only=False.\nmore detail")
    assert torch_load_refusal(other) == "PytorchStreamReader failed."


def test_a_stored_config_cannot_widen_what_the_readers_trust():
    """A checkpoint may not let annotation paths leave the dataset root or raise the readers' limits:
    ``stored_config`` drops those dataset options (also inside a mixed split) and keeps the rest."""
    from pomona.engine.checkpoint import stored_config

    widened = {"allow_outside_root": True, "limits": {"max_image_pixels": 2**40}, "box_to_mask": "ellipse"}
    config = {"data": {
        "val": {"source": "folder", "path": "v.json", "kwargs": dict(widened)},
        "train": {"source": "mixed", "datasets": [{"source": "folder", "path": "t.json", "kwargs": dict(widened)}]},
    }}
    clean, left_out = stored_config({"config": config})
    assert clean["data"]["val"]["kwargs"] == {"box_to_mask": "ellipse"}
    assert clean["data"]["train"]["datasets"][0]["kwargs"] == {"box_to_mask": "ellipse"}
    assert clean["data"]["val"]["path"] == "v.json" and left_out == {}
    assert config["data"]["val"]["kwargs"]["allow_outside_root"] is True  # the checkpoint's dict is not edited
