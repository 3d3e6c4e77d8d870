"""Engine: config parsing and errors, schedule, sampler, augmentation, train -> evaluate, exact resume."""

from __future__ import annotations

import json
import textwrap

import numpy as np
import pytest
import torch

from pomona.data.sample import Instances, Sample
from pomona.data.transforms import TrainAugmentation, color_jitter, hflip, rescale
from pomona.engine.config import DEFAULTS, apply_overrides, dump_config, load_config
from pomona.engine.data import ShardedBatchSampler, sample_to_tensors
from pomona.engine.train import lr_factor, train
from pomona.errors import ConfigError

from test_engine_tiny_model import tiny_circles  # noqa: F401  (registers the test models)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


# ----------------------------------------------------------------------------- config

def _write(path, text):
    path.write_text(textwrap.dedent(text))
    return path


def test_base_inheritance_and_dotted_overrides(tmp_path):
    _write(tmp_path / "base.yaml", """
        model: {name: test_tiny_segmenter, kwargs: {width: 4}}
        solver: {base_lr: 0.02, milestones: [3, 6]}
    """)
    child = _write(tmp_path / "child.yaml", """
        _base_: base.yaml
        solver: {epochs: 8}
        augment: {brightness: 0.1}
    """)
    cfg = load_config(child, ["solver.base_lr=0.005", "solver.milestones=[2,4]", "model.kwargs.width=6",
                              "solver.amp=bf16", "data.train.limit=10", "solver.clip_grad_norm=null"])
    assert cfg["solver"]["base_lr"] == 0.005 and cfg["solver"]["milestones"] == [2, 4]
    assert cfg["solver"]["epochs"] == 8 and cfg["solver"]["momentum"] == DEFAULTS["solver"]["momentum"]
    assert cfg["model"]["kwargs"] == {"width": 6} and cfg["augment"]["brightness"] == 0.1
    assert cfg["solver"]["amp"] == "bf16" and cfg["data"]["train"]["limit"] == 10
    # The dump reloads to the same config.
    again = _write(tmp_path / "dumped.yaml", dump_config(cfg))
    assert load_config(again) == cfg


def test_defaults_are_the_papers_table_1_schedule():
    s = load_config(None)["solver"]
    assert (s["base_lr"], s["momentum"], s["weight_decay"], s["batch_size"], s["epochs"]) == (0.01, 0.9, 1e-4, 4, 40)
    assert s["milestones"] == [16, 32] and s["gamma"] == 0.1 and s["warmup_iters"] > 0


@pytest.mark.parametrize("override, fragment", [
    ("solver.lr=0.1", "unknown key 'solver.lr'"),
    ("solver.base_lr=fast", "solver.base_lr must be"),
    ("solver.epochs=2.5", "solver.epochs must be int"),
    ("solver.amp=fp8", "solver.amp must be one of"),
    ("solver.milestones=[5,3]", "solver.milestones must be increasing"),
    ("augment.scale_range=[1.2,0.8]", "augment.scale_range"),
    ("data.train.source=folder", "data.train.path is required"),
    ("train.progress=3", "train.progress must be bool"),
    ("nokey", "not of the form key=value"),
    ("model.name.x=1", "unknown key 'model.name.x'"),
])
def test_bad_overrides_name_the_key(override, fragment):
    with pytest.raises(ConfigError) as info:
        load_config(None, [override])
    assert fragment in str(info.value)


def test_bad_files_name_the_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.yaml")
    bad = _write(tmp_path / "bad.yaml", "solver: [1, 2\n")
    with pytest.raises(ConfigError, match="bad.yaml: not valid YAML"):
        load_config(bad)
    typo = _write(tmp_path / "typo.yaml", "solver: {base_lrr: 0.1}\n")
    with pytest.raises(ConfigError, match=r"typo.yaml: unknown key 'solver.base_lrr' \(did you mean 'base_lr'\?\)"):
        load_config(typo)
    _write(tmp_path / "a.yaml", "_base_: b.yaml\n")
    _write(tmp_path / "b.yaml", "_base_: a.yaml\n")
    with pytest.raises(ConfigError, match="cycle"):
        load_config(tmp_path / "a.yaml")


def test_override_values_are_parsed_as_yaml():
    cfg = apply_overrides({}, ["model.kwargs.sizes=[1, 2]", "model.kwargs.flag=true", "model.kwargs.name=abc",
                               "seed=7"])
    assert cfg == {"model": {"kwargs": {"sizes": [1, 2], "flag": True, "name": "abc"}}, "seed": 7}


# ----------------------------------------------------------------------------- schedule and data

def test_lr_factor_warmup_and_milestones():
    solver = {"warmup_iters": 10, "warmup_factor": 0.1, "milestones": [2, 4], "gamma": 0.1}
    assert lr_factor(0, 5, solver) == pytest.approx(0.1)
    assert lr_factor(5, 5, solver) == pytest.approx(0.1 + 0.9 * 0.5)
    assert lr_factor(9, 5, solver) == pytest.approx(0.1 + 0.9 * 0.9)
    assert lr_factor(10, 5, solver) == pytest.approx(0.1)  # warmup over; epoch 2 (after 2 epochs) is decayed
    solver["warmup_iters"] = 0
    assert lr_factor(9, 5, solver) == 1.0 and lr_factor(10, 5, solver) == pytest.approx(0.1)
    assert lr_factor(19, 5, solver) == pytest.approx(0.1) and lr_factor(20, 5, solver) == pytest.approx(0.01)


def test_sharded_batches_cover_the_global_batches_and_resume():
    single = ShardedBatchSampler(11, 4, seed=3)
    single.set_epoch(2)
    full = list(single)
    assert len(full) == 2 and all(len(b) == 4 for b in full)
    shards = []
    for rank in range(2):
        s = ShardedBatchSampler(11, 4, rank=rank, world_size=2, seed=3)
        s.set_epoch(2)
        shards.append(list(s))
    for i, batch in enumerate(full):
        assert sorted(shards[0][i] + shards[1][i]) == sorted(batch)
    single.set_epoch(2, start_iter=1)
    assert list(single) == full[1:]
    other = ShardedBatchSampler(11, 4, seed=3)
    other.set_epoch(3)
    assert list(other) != full
    with pytest.raises(ConfigError, match="not divisible"):
        ShardedBatchSampler(11, 3, world_size=2)


def test_dataset_sections_build_seeded_subsets():
    from pomona.engine.data import build_dataset
    from pomona.errors import EmptyDatasetError

    spec = {"source": "factory", "factory": "test_engine_tiny_model:tiny_circles", "kwargs": {"num_images": 10},
            "limit": 4, "subset_seed": 1}
    a, b = build_dataset(spec), build_dataset(spec)
    other = build_dataset(dict(spec, subset_seed=2))
    ids = lambda d: [d[i].image_id for i in range(len(d))]  # noqa: E731
    assert len(a) == 4 and ids(a) == ids(b) and ids(a) != ids(other) and a.categories == ["apple"]
    assert ids(build_dataset(dict(spec, subset_seed=None))) == [1, 2, 3, 4]
    with pytest.raises(ConfigError, match="has no callable 'nope'"):
        build_dataset(dict(spec, factory="test_engine_tiny_model:nope"))
    with pytest.raises(EmptyDatasetError, match="holds no images"):
        build_dataset(dict(spec, kwargs={"num_images": 0}))


def _sample_with_mask():
    mask = np.zeros((1, 20, 30), bool)
    mask[0, 5:9, 2:12] = True
    image = np.random.default_rng(0).integers(0, 255, (20, 30, 3)).astype(np.uint8)
    return Sample(image, Instances(np.array([[2, 5, 12, 9]], np.float32), np.zeros(1, np.int64), mask))


def test_flip_rescale_and_jitter():
    sample = _sample_with_mask()
    flipped = hflip(sample)
    assert flipped.instances.boxes.tolist() == [[18, 5, 28, 9]]
    assert flipped.instances.masks[0, 5:9, 18:28].all() and flipped.instances.masks.sum() == 40
    assert np.array_equal(hflip(flipped).image, sample.image)
    big = rescale(sample, 2.0)
    assert big.image.shape == (40, 60, 3) and big.instances.boxes.tolist() == [[4, 10, 24, 18]]
    assert big.instances.masks.sum() == 160
    tiny = rescale(sample, 0.01)  # the object vanishes and is dropped, not kept with an empty mask
    assert len(tiny.instances) == 0
    rng = np.random.default_rng(0)
    assert color_jitter(sample.image, rng) is sample.image
    jittered = color_jitter(sample.image, np.random.default_rng(0), 0.3, 0.3, 0.3, 0.1)
    assert jittered.shape == sample.image.shape and jittered.dtype == np.uint8
    assert not np.array_equal(jittered, sample.image)


def test_augmentation_is_a_function_of_the_generator():
    aug = TrainAugmentation(0.5, (0.7, 1.3), 0.2, 0.2, 0.2, 0.05)
    sample = _sample_with_mask()
    a = aug(sample, np.random.default_rng([1, 2, 3]))
    b = aug(sample, np.random.default_rng([1, 2, 3]))
    assert np.array_equal(a.image, b.image) and np.array_equal(a.instances.masks, b.instances.masks)
    outs = {aug(sample, np.random.default_rng(k)).image.shape for k in range(12)}
    assert len(outs) > 1  # scale jitter changes the size


def test_sample_to_tensors_follows_the_contract():
    image, target = sample_to_tensors(_sample_with_mask())
    assert image.shape == (3, 20, 30) and image.dtype == torch.float32 and float(image.max()) <= 1.0
    assert target["labels"].tolist() == [1] and target["masks"].dtype == torch.uint8
    assert target["boxes"].dtype == torch.float32 and target["boxes"].shape == (1, 4)


# ----------------------------------------------------------------------------- train / evaluate / resume

def _tiny_config(tmp_path, *extra):
    return load_config(None, [
        "model.name=test_tiny_segmenter", "imports=[test_engine_tiny_model]", f"output_dir={tmp_path}",
        "data.train.source=factory", "data.train.factory=test_engine_tiny_model:tiny_circles",
        "data.train.kwargs={num_images: 8}", "solver.batch_size=2", "solver.epochs=2", "solver.milestones=[1]",
        "solver.warmup_iters=3", "solver.base_lr=0.05", "augment.scale_range=[0.9,1.1]", "augment.brightness=0.1",
        "train.progress=false", "train.log_every=1", "train.evaluate=false", *extra,
    ])


def _weights(path):
    return torch.load(path, weights_only=True)["model"]


def test_tiny_training_run_then_evaluation(tmp_path):
    cfg = _tiny_config(tmp_path, "train.evaluate=true", "data.val.source=factory",
                       "data.val.factory=test_engine_tiny_model:tiny_circles", "data.val.kwargs={num_images: 3, seed: 9}",
                       "eval.max_overlays=1")
    result = train(cfg)
    assert result["iteration"] == result["total_iterations"] == 8 and not result["stopped_early"]
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in records] == list(range(1, 9))
    assert records[0]["lr"] == pytest.approx(0.05 * 0.001)  # warmup starts at warmup_factor
    assert records[-1]["lr"] == pytest.approx(0.005)  # after the milestone at epoch 1
    assert (tmp_path / "metrics.csv").read_text().splitlines()[0].startswith("iteration,epoch,lr")
    metrics = result["metrics"]
    assert metrics["num_images"] == 3 and metrics["segm"] is not None and 0.0 <= metrics["segm"]["AP"] <= 1.0
    assert (tmp_path / "eval" / "metrics.json").is_file() and (tmp_path / "eval" / "pr_curve.png").is_file()
    loaded = torch.load(tmp_path / "checkpoint_last.pt", weights_only=True)
    assert loaded["epoch"] == 2 and loaded["iteration"] == 8 and loaded["config"]["solver"]["epochs"] == 2


@pytest.mark.parametrize("stop_at", [3, 4])  # mid-epoch and exactly at the epoch boundary
def test_interrupted_and_resumed_run_equals_an_uninterrupted_one(tmp_path, stop_at):
    extra = ["model.kwargs={dropout: 0.2}", "solver.clip_grad_norm=1.0"]  # dropout: the torch RNG must resume too
    full = train(_tiny_config(tmp_path / "full", *extra))
    first = train(_tiny_config(tmp_path / "cut", *extra, f"train.stop_after_iters={stop_at}"))
    assert first["stopped_early"] and first["iteration"] == stop_at
    resumed = train(_tiny_config(tmp_path / "cut", *extra), resume=True)
    assert resumed["iteration"] == full["iteration"] == 8
    w_full, w_cut = _weights(tmp_path / "full" / "checkpoint_last.pt"), _weights(tmp_path / "cut" / "checkpoint_last.pt")
    for key in w_full:
        assert torch.equal(w_full[key], w_cut[key]), key
    # The logs of the resumed run read as one run.
    its = [json.loads(line)["iteration"] for line in (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()]
    assert its == list(range(1, 9))


def test_bf16_autocast_and_iteration_checkpoints(tmp_path):
    result = train(_tiny_config(tmp_path, "solver.amp=bf16", "solver.epochs=1", "train.checkpoint_every_iters=2",
                                "train.stop_after_iters=3"))
    assert result["stopped_early"] and np.isfinite(result["last_losses"]["loss"])
    state = torch.load(tmp_path / "checkpoint_last.pt", weights_only=True)
    assert (state["iteration"], state["epoch"], state["epoch_iter"]) == (3, 0, 3)
    with pytest.raises(ConfigError, match="fp16 needs a CUDA device"):
        train(_tiny_config(tmp_path / "fp16", "solver.amp=fp16", "train.device=cpu"))


def test_resume_without_checkpoint_and_with_another_model_fail_clearly(tmp_path):
    from pomona.errors import CheckpointError

    with pytest.raises(CheckpointError, match="no checkpoint to resume from"):
        train(_tiny_config(tmp_path), resume=True)
    train(_tiny_config(tmp_path, "train.stop_after_iters=1"))
    with pytest.raises(CheckpointError, match="weights do not fit"):
        train(_tiny_config(tmp_path, "model.kwargs={width: 4}"), resume=True)


def test_a_run_removes_the_temp_files_that_killed_writes_left_in_its_folder(tmp_path, caplog):
    import logging
    import os
    import tempfile

    run = tmp_path / "run"

    def stale(folder, name):  # the very name an atomic write of `name` makes, left by kill -9
        fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=folder)
        os.close(fd)
        return tmp

    (run / "eval").mkdir(parents=True)
    keep = [run / "notes.tmp", run / ".checkpoint_last.pt.tmp", run / ".keep.abc.tmp", run / "data.txt",
            run / "eval" / ".metrics.json.abcdefgh.tmp"]  # not our pattern, or not this folder
    for path in keep:
        path.write_text("mine")
    for name in ("checkpoint_last.pt", "config.yaml"):
        stale(run, name)
    with caplog.at_level(logging.INFO, logger="pomona.engine"):
        train(_tiny_config(run, "train.stop_after_iters=1"))  # a fresh run
    assert [r.getMessage() for r in caplog.records if "temporary file" in r.getMessage()] == [
        f"removed 2 temporary file(s) of interrupted writes from {run}"]
    stale(run, "checkpoint_last.pt")
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="pomona.engine"):
        result = train(_tiny_config(run, "train.stop_after_iters=2"), resume=True)
    assert result["iteration"] == 2
    assert [r.getMessage() for r in caplog.records if "temporary file" in r.getMessage()] == [
        f"removed 1 temporary file(s) of interrupted writes from {run}"]
    assert not [p.name for p in run.glob(".*.tmp") if p not in keep]
    assert all(path.read_text() == "mine" for path in keep)


@pytest.mark.parametrize("model, kwargs, flops", [
    ("solov2_r18_lite", "{min_size: 64, max_size: 96}", True),
    ("test_tiny_maskrcnn", "{min_size: 64, max_size: 96}", False),  # FLOPs of R-CNNs: slow to count, not needed
])
def test_real_models_train_on_streamed_synthetic_scenes_and_evaluate(tmp_path, model, kwargs, flops):
    pytest.importorskip("pomona.data.synthetic")
    cfg = load_config(None, [
        f"model.name={model}", f"model.kwargs={kwargs}", "imports=[test_engine_tiny_model]", f"output_dir={tmp_path}",
        "data.train.source=synthetic", "data.train.kwargs={num: 2, seed: 0, size: [96, 72]}",
        "data.val.source=synthetic", "data.val.kwargs={num: 1, seed: 50, size: [96, 72]}",
        "solver.batch_size=2", "solver.epochs=1", "solver.warmup_iters=1", "solver.clip_grad_norm=10",
        "train.progress=false", "eval.max_overlays=1", f"eval.flops={str(flops).lower()}",
    ])
    result = train(cfg)
    assert result["iteration"] == 1 and np.isfinite(result["last_losses"]["loss"])
    metrics = result["metrics"]
    assert metrics["segm"] is not None and metrics["num_gt"] > 0
    assert metrics["flops"]["gflops"] > 0 if flops else metrics["flops"] is None
    assert metrics["timing"]["postprocess_ms_per_image"] is None or metrics["timing"]["postprocess_ms_per_image"] > 0
    assert (tmp_path / "eval" / "overlays").is_dir()


def test_every_config_in_the_repo_is_valid():
    from pathlib import Path

    from pomona.engine.config import _read_yaml
    from pomona.models import list_models

    configs = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.yaml"))
    assert len(configs) >= 5
    known = set(list_models())
    for path in configs:
        # Folder splits left to the command line get a path (a path given to another source is an error);
        # a mixed split names its parts' own paths.
        raw = _read_yaml(path.resolve(), [])
        overrides = [f"data.{split}.path={split}.json" for split in ("train", "val")
                     if ((raw.get("data") or {}).get(split) or {}).get("source") == "folder"]
        cfg = load_config(path, overrides)
        assert cfg["model"]["name"] in known, path.name
    base = load_config(configs[0].parent / "base.yaml", ["data.train.path=a", "data.val.path=b"])["solver"]
    assert (base["base_lr"], base["batch_size"], base["epochs"], base["milestones"]) == (0.01, 4, 40, [16, 32])


def test_cli_train_then_val(tmp_path, capsys):
    from pomona.cli import main

    config = tmp_path / "tiny.yaml"
    config.write_text(dump_config(_tiny_config(tmp_path / "run")))
    assert main(["train", str(config), "--out", str(tmp_path / "run"), "solver.epochs=1", "--json"]) == 0
    trained = json.loads(capsys.readouterr().out)
    assert trained["iteration"] == 4 and trained["output_dir"] == str(tmp_path / "run")
    ckpt = tmp_path / "run" / "checkpoint_last.pt"
    code = main(["val", str(ckpt), "data.val.source=factory", "data.val.factory=test_engine_tiny_model:tiny_circles",
                 "data.val.kwargs={num_images: 2, seed: 4}", "--out", str(tmp_path / "val"), "--json"])
    assert code == 0
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["num_images"] == 2 and {"segm", "bbox", "paper", "timing", "flops"} <= set(metrics)
    assert (tmp_path / "val" / "predictions.json").is_file()
    # A run's YAML config finds the run's last checkpoint through output_dir.
    assert main(["val", str(config), "data.val.source=factory", "data.val.factory=test_engine_tiny_model:tiny_circles",
                 "data.val.kwargs={num_images: 1}", "eval.flops=false", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["checkpoint"] == str(ckpt)
    assert (tmp_path / "run" / "eval" / "metrics.json").is_file()
    # --data: any dataset a reader understands (here COCO written from the tiny circles).
    write_coco = pytest.importorskip("pomona.data.formats.coco").write_coco
    circles = tiny_circles(3, seed=11)
    write_coco(circles, tmp_path / "coco" / "val.json", categories=["apple"], image_dir=tmp_path / "coco" / "images",
               write_images=True)
    assert main(["val", str(ckpt), "--data", str(tmp_path / "coco" / "val.json"), "--out", str(tmp_path / "v2"),
                 "--json"]) == 0
    on_coco = json.loads(capsys.readouterr().out)
    assert on_coco["num_images"] == 3 and on_coco["num_gt"] == sum(len(circles[i].instances) for i in range(3))
    assert main(["train", str(config), "solver.lrr=1"]) == 2
    assert "unknown key 'solver.lrr'" in capsys.readouterr().err
    assert main(["val", str(tmp_path / "none.pt")]) == 2
    assert "none.pt: checkpoint file not found" in capsys.readouterr().err


def test_ctrl_c_finishes_the_iteration_writes_a_checkpoint_and_resumes(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    run = tmp_path / "run"
    config = tmp_path / "long.yaml"
    config.write_text(dump_config(_tiny_config(run, "solver.epochs=500")))
    tests_dir = str(Path(__file__).resolve().parent)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([tests_dir, os.environ.get("PYTHONPATH", "")]),
               OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "pomona", "train", str(config), "--json"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = run / "metrics.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and (not log.is_file() or len(log.read_text().splitlines()) < 2):
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err[-2000:]
    report = json.loads(out)
    assert report["stopped_early"] and 2 <= report["iteration"] < 4000
    state = torch.load(run / "checkpoint_last.pt", weights_only=True)
    assert state["iteration"] == report["iteration"]
    resumed = train(_tiny_config(run, "solver.epochs=500", f"train.stop_after_iters={report['iteration'] + 1}"),
                    resume=True)
    assert resumed["iteration"] == report["iteration"] + 1


def test_augmentations_keep_images_without_apples_working():
    """Orchard frames without a reachable apple are common: every augmentation must take them."""
    from pomona.data.sample import Instances, Sample
    from pomona.ops.masks import mask_area

    image = np.full((30, 40, 3), 90, np.uint8)
    empty = Sample(image, Instances.empty(30, 40, with_masks=True))
    for out in (rescale(empty, 0.5), rescale(empty, 1.7), hflip(empty)):
        assert len(out.instances) == 0 and out.instances.masks.shape[0] == 0
        assert out.instances.masks.shape[1:] == out.image.shape[:2]
    assert mask_area(np.zeros((0, 30, 40), bool)).shape == (0,)
    rng = np.random.default_rng(0)
    assert TrainAugmentation(hflip_prob=1.0, scale_range=(0.5, 1.5))(empty, rng).instances.masks.shape[0] == 0
