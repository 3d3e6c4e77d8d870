"""The rough edges a new user hits first, each checked the way a user meets it (mostly from the command line)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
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

    before = _tree(BUILTIN.parent)  # the folder val wrote eval/ into (other files of the package may change meanwhile)
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    assert main(["val", str(BUILTIN), "--data", str(coco_circles), "eval.flops=false", "eval.fps_warmup=0",
                 "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert set(_tree(BUILTIN.parent)) <= set(before), "pomona val wrote into the installed package"
    assert not list(PACKAGE.rglob("metrics.json"))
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


# --- 2. a dataset's source changed: no inherited kwargs of the other source; a path nobody reads is an error --------

REPO = Path(__file__).resolve().parents[1]
SYNTHETIC_CONFIG = REPO / "configs" / "cpu_synthetic.yaml"


def test_synthetic_config_pointed_at_a_real_dataset_reads_it(coco_circles):
    from pomona.engine.config import load_config
    from pomona.engine.data import build_dataset

    config = load_config(SYNTHETIC_CONFIG, ["data.train.source=folder", f"data.train.path={coco_circles}"])
    assert config["data"]["train"]["kwargs"] == {}  # not the generator's num / seed / size
    dataset = build_dataset(config["data"]["train"], "data.train")
    assert len(dataset) == 1 and dataset[0].image.shape == (48, 64, 3)
    # Keys given with the new source are kept, in any order; source-neutral keys (limit) are kept too.
    config = load_config(SYNTHETIC_CONFIG, ["data.train.kwargs.box_to_mask=ellipse", "data.val.limit=2",
                                            "data.train.source=folder", f"data.train.path={coco_circles}",
                                            "data.val.source=folder", f"data.val.path={coco_circles}"])
    assert config["data"]["train"]["kwargs"] == {"box_to_mask": "ellipse"}
    assert config["data"]["val"]["kwargs"] == {} and config["data"]["val"]["limit"] == 2


def test_a_path_or_factory_the_source_does_not_read_is_an_error():
    from pomona.engine.config import load_config
    from pomona.errors import ConfigError

    with pytest.raises(ConfigError, match=r"data\.train\.path is read only when the source is 'folder' "
                                          r"\(the source is 'synthetic'"):
        load_config(SYNTHETIC_CONFIG, ["data.train.path=/nope"])
    with pytest.raises(ConfigError, match=r"data\.val\.factory is read only when the source is 'factory'"):
        load_config(SYNTHETIC_CONFIG, ["data.val.factory=a:b"])
    with pytest.raises(ConfigError, match=r"data\.train\.datasets\[1\]\.path is read only"):
        load_config(REPO / "configs" / "cpu_synthetic_mixed.yaml", ["data.train.datasets[1].path=/nope"])


def test_kwargs_a_reader_or_factory_does_not_take_are_a_config_error_naming_the_key(coco_circles):
    from pomona.engine.data import build_dataset
    from pomona.errors import ConfigError

    with pytest.raises(ConfigError, match=r"data\.train\.kwargs: a folder dataset \(load_dataset\) takes no "
                                          r"argument 'num' \(it takes: fmt, image_root, box_to_mask"):
        build_dataset({"source": "folder", "path": str(coco_circles), "kwargs": {"num": 3}}, "data.train")
    with pytest.raises(ConfigError, match=r"data\.val\.kwargs: the factory test_engine_tiny_model:tiny_circles "
                                          r"takes no argument 'size'"):
        build_dataset({"source": "factory", "factory": "test_engine_tiny_model:tiny_circles",
                       "kwargs": {"size": [4, 4]}}, "data.val")


def test_a_child_config_or_a_mixed_part_that_changes_source_starts_afresh(tmp_path, coco_circles):
    from pomona.engine.config import load_config

    (tmp_path / "real.yaml").write_text(f"_base_: {SYNTHETIC_CONFIG}\n"
                                        f"data:\n  train: {{source: folder, path: {coco_circles}}}\n")
    assert load_config(tmp_path / "real.yaml")["data"]["train"]["kwargs"] == {}
    config = load_config(REPO / "configs" / "cpu_synthetic_mixed.yaml",
                         ["data.train.datasets[1].source=folder", f"data.train.datasets[1].path={coco_circles}"])
    parts = config["data"]["train"]["datasets"]
    assert parts[1]["kwargs"] == {} and parts[1]["weight"] == 1.0 and parts[0]["kwargs"]["num"] == 48
    # Back from mixed to one dataset: the parts and epoch_size go with the old source.
    single = load_config(REPO / "configs" / "cpu_synthetic_mixed.yaml", ["data.train.source=synthetic"])["data"]
    assert single["train"]["datasets"] == [] and single["train"]["epoch_size"] is None


def test_a_checkpoint_config_with_an_inherited_unread_path_still_loads():
    from pomona.engine.checkpoint import stored_config
    from pomona.engine.config import load_config

    stored = {"config": {"data": {"train": {"source": "synthetic", "path": "old/train.json", "kwargs": {"num": 2}},
                                  "val": {"source": "folder", "path": "val.json"}}}}
    config, _ = stored_config(stored)
    loaded = load_config(None, [], base=config)["data"]
    assert loaded["train"]["path"] is None and loaded["train"]["kwargs"] == {"num": 2}
    assert loaded["val"]["path"] == "val.json"


# --- 3. one argument convention: key=value overrides before, between or after the options, for every verb -----------

def _verb_parsers(parser=None, prefix=()):
    """Every (sub)command's parser by its words, e.g. ("experiment", "ablation")."""
    import argparse

    from pomona.cli import build_parser

    parser = parser or build_parser()
    found = {prefix: parser}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                found.update(_verb_parsers(sub, (*prefix, name)))
    return found


def test_every_verb_that_takes_overrides_takes_them_after_its_options(tmp_path):
    from pomona.cli import parse_args

    takes = {words for words, p in _verb_parsers().items() if any(a.dest == "overrides" for a in p._actions)}
    assert {("train",), ("val",), ("experiment", "ablation"), ("experiment", "compare"),
            ("experiment", "learning-curve"), ("experiment", "foreground")} <= takes
    for words in takes:
        argv = [*words, "FILE", "solver.epochs=1", "--out", str(tmp_path), "eval.limit=2", "--json", "seed=3"]
        args = parse_args(argv)
        assert args.overrides == ["solver.epochs=1", "eval.limit=2", "seed=3"], words
        assert args.out == str(tmp_path) and args.json, words


def test_left_over_options_and_overrides_to_verbs_without_them_are_still_usage_errors(capsys):
    from pomona.cli import parse_args

    with pytest.raises(SystemExit) as exc:
        parse_args(["train", "FILE", "a=1", "--no-such-option"])
    assert exc.value.code == 2 and "unrecognized arguments: --no-such-option" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse_args(["synth", "--out", "scenes", "solver.epochs=1"])  # synth has no config to override
    assert "unrecognized arguments: solver.epochs=1" in capsys.readouterr().err


# --- 4. a 10000x10 image: one clear error naming the image on every path, never torchvision's RuntimeError ----------

@pytest.fixture
def thin_coco(tmp_path):
    """A COCO file of two 10000x10 images (one box each)."""
    import cv2

    folder = tmp_path / "thin"
    folder.mkdir()
    images, annotations = [], []
    for i in (1, 2):
        cv2.imwrite(str(folder / f"strip{i}.png"), (np.ones((10, 10000, 3)) * 100).astype(np.uint8))
        images.append({"id": i, "file_name": f"strip{i}.png", "width": 10000, "height": 10})
        annotations.append({"id": i, "image_id": i, "category_id": 1, "bbox": [10, 1, 8, 8], "area": 64,
                            "iscrowd": 0, "segmentation": [[10, 1, 18, 1, 18, 9, 10, 9]]})
    path = folder / "strips.json"
    path.write_text(json.dumps({"images": images, "annotations": annotations,
                                "categories": [{"id": 1, "name": "apple"}]}))
    return path


def _thin_config(tmp_path, *extra):
    from pomona.engine.config import load_config

    return load_config(None, ["model.name=test_tiny_maskrcnn", "imports=[test_engine_tiny_model]",
                              f"output_dir={tmp_path / 'run'}", "solver.batch_size=2", "solver.epochs=1",
                              "train.progress=false", "train.evaluate=false", *extra])


def test_val_of_a_10000x10_image_names_it(tmp_path, monkeypatch, capsys, thin_coco):
    from pomona.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(["val", str(BUILTIN), "--data", str(thin_coco), "eval.flops=false"]) == 2
    err = capsys.readouterr().err
    assert "strip1.png: the image is 10000x10 px (aspect ratio 1000:1)" in err and "Traceback" not in err
    assert "needs at least 4 px a side" in err


def test_predict_of_a_10000x10_image_names_it(tmp_path, capsys, thin_coco):
    from pomona.cli import main

    assert main(["predict", str(thin_coco.parent / "strip1.png"), "--out", str(tmp_path / "picks")]) == 2
    err = capsys.readouterr().err
    assert "strip1.png" in err and "10000x10 px" in err and "Traceback" not in err


def test_training_on_10000x10_images_is_refused_before_training_naming_them(tmp_path, thin_coco):
    from pomona.engine.train import train
    from pomona.errors import ModelError

    config = _thin_config(tmp_path, "data.train.source=folder", f"data.train.path={thin_coco}")
    with pytest.raises(ModelError, match=r"data\.train \(.*strips\.json\): 2 of 2 images cannot be resized for the "
                                         r"model \(strip1\.png, strip2\.png\); strip1\.png: the image is 10000x10 px"):
        train(config)
    assert not (tmp_path / "run" / "checkpoint_last.pt").exists()


def test_training_on_samples_without_records_is_refused_at_the_batch(tmp_path):
    """A dataset with no annotation records (a plain list, like the generator) is checked batch by batch."""
    from pomona.data.sample import Instances, Sample
    from pomona.engine.train import train
    from pomona.errors import ModelError

    boxes = np.array([[10, 1, 18, 9]], np.float32)
    samples = [Sample(image=np.full((10, 10000, 3), 100, np.uint8),
                      instances=Instances(boxes=boxes, labels=np.zeros(1, np.int64),
                                          masks=np.ones((1, 10, 10000), bool)), image_id=i + 1)
               for i in range(2)]
    with pytest.raises(ModelError, match=r"data\.train: the image is 10000x10 px"):
        train(_thin_config(tmp_path), train_dataset=samples)


# --- 5. readable help; `model list` says which model is the paper's, the default edge model and the baselines -------

def test_no_verb_prints_rest_markup_in_its_help():
    import re

    for words, parser in _verb_parsers().items():
        text = parser.format_help()
        markup = re.findall(r"``|:(?:mod|func|class|meth|data|attr|obj):`", text)
        assert not markup, f"pomona {' '.join(words)} --help prints reST markup {markup}"
    bench = _verb_parsers()[("bench",)].format_help()
    assert "picking points" in bench and "pip install --no-deps ultralytics" in bench


def _sections(text):
    sections, heading = {}, None
    for line in text.splitlines():
        if line and not line.startswith(" "):
            heading = line
            sections[heading] = []
        elif line.strip():
            sections[heading].append(line.split()[0])
    return sections


def test_model_list_names_the_papers_model_the_default_edge_model_and_the_baselines(capsys):
    import torch

    from pomona.cli import main
    from pomona.models import list_models

    assert main(["model", "list"]) == 0
    sections = _sections(capsys.readouterr().out)
    paper = next(names for h, names in sections.items() if h.startswith("the paper's model"))
    default = next(names for h, names in sections.items() if h.startswith("the default edge model"))
    baselines = next(names for h, names in sections.items() if h.startswith("baselines"))
    assert paper == ["solov2_effv2s_att"]
    # The default edge model is the one the built-in weights were trained as.
    assert default == [torch.load(BUILTIN, weights_only=True)["model_name"]] == ["solov2_lite0_att"]
    assert {"solov2_r50", "mask_rcnn_r50_fpn", "faster_rcnn_vgg16", "faster_rcnn_zf"} <= set(baselines)
    listed = [name for names in sections.values() for name in names]
    assert sorted(listed) == list_models()  # every model once
    assert main(["model", "list", "--json"]) == 0
    roles = json.loads(capsys.readouterr().out)
    assert roles["solov2_effv2s_att"]["role"] == "paper" and roles["solov2_lite0_att"]["role"] == "default"
    assert roles["solov2_tiny"]["role"] == "test" and "Att-Blocks" in roles["solov2_effv2s_att"]["summary"]


# --- 7. the docs speak to a reader: no "this machine", no issues or scripts the reader cannot see ---------------------

_UNSEEN = re.compile(r"\bthis machine\b|\bthrowaway\b|\bissues? #?\d+|\bthe issue'?s?\b", re.IGNORECASE)


def test_docs_and_docstrings_name_the_hardware_and_refer_to_nothing_a_reader_cannot_see():
    files = [REPO / "README.md", REPO / "SECURITY.md"]
    for folder in ("src", "benchmarks", "configs", "docs", "scripts"):
        files += [p for p in (REPO / folder).rglob("*") if p.suffix in (".py", ".md", ".yaml", ".yml", ".txt")]
    found = []
    for path in files:
        if path.name == "MODEL_CARD.md" or "__pycache__" in path.parts:
            continue
        for number, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), start=1):
            if _UNSEEN.search(line):
                found.append(f"{path.relative_to(REPO)}:{number}: {line.strip()[:100]}")
    assert not found, "\n".join(found)
    benchmarks = (REPO / "benchmarks" / "README.md").read_text(encoding="utf-8")
    assert "Intel Xeon with AMX" in benchmarks and "AMD EPYC" in benchmarks and "24 GiB" in benchmarks


def test_the_benchmark_report_states_the_cpu_it_ran_on():
    from pomona.bench.common import cpu_description
    from pomona.bench.report import format_report

    cpu = cpu_description()
    assert re.fullmatch(r".+, \d+ cores, bf16 units: .+", cpu)
    result = {"frame": {"width": 640, "height": 480, "apples": 3}, "torch": "x", "threads": 1, "repeats": 1,
              "warmup": 0, "detections": 30, "matmul_peak_gflops": {"fp32": 100.0}, "rows": [], "targets": [],
              "cpu": cpu}
    assert f"CPU: {cpu}" in format_report(result).splitlines()
