"""The rough edges a new user hits first (issue 17, item 5): each one checked from the command line."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import pomona

pytestmark = pytest.mark.usefixtures("one_torch_thread")

PACKAGE = Path(pomona.__file__).resolve().parent
BUILTIN = PACKAGE / "resources" / "demo_model.pt"


def _tree(folder: Path):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if "__pycache__" not in p.parts)


@pytest.fixture
def coco_circles(tmp_path):
    """One tiny image with discs, as a COCO file on disk."""
    from test_engine_tiny_model import tiny_circles

    from pomona.data.formats.coco import write_coco

    path = tmp_path / "data" / "val.json"
    write_coco(tiny_circles(1, seed=3), path, categories=["apple"], image_dir=path.parent / "images", write_images=True)
    return path


# --- 1. `pomona val` never writes into the folder of the checkpoint (the package, for the built-in model) ----------

def test_val_of_the_builtin_model_writes_to_the_current_folder_not_the_package(tmp_path, monkeypatch, capsys,
                                                                               coco_circles):
    from pomona.cli import main

    before = _tree(PACKAGE)
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    assert main(["val", str(BUILTIN), "--data", str(coco_circles), "eval.flops=false", "eval.fps_warmup=0",
                 "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert _tree(PACKAGE) == before, "pomona val wrote into the installed package"
    assert Path(metrics["files"]["metrics"]).resolve() == (work / "eval" / "metrics.json").resolve()
    assert json.loads((work / "eval" / "metrics.json").read_text())["checkpoint"] == str(BUILTIN)


def test_val_out_wins_and_a_copied_checkpoints_folder_stays_untouched(tmp_path, monkeypatch, capsys, coco_circles):
    import shutil

    from pomona.cli import main

    ckpt_dir = tmp_path / "weights"
    ckpt_dir.mkdir()
    ckpt = Path(shutil.copy(BUILTIN, ckpt_dir / "model.pt"))
    monkeypatch.chdir(tmp_path)
    assert main(["val", str(ckpt), "--data", str(coco_circles), "--out", str(tmp_path / "mine"),
                 "eval.flops=false", "eval.fps_warmup=0", "--json"]) == 0
    capsys.readouterr()
    assert (tmp_path / "mine" / "metrics.json").is_file()
    assert _tree(ckpt_dir) == ["model.pt"] and not (tmp_path / "eval").exists()
