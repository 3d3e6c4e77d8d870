"""`pomona bench --weights`: YOLO peers with weights Ultralytics trained on synthetic scenes (cached,
rebuilt when absent or unreadable) and pomona rows of the built-in model's architecture with the
built-in weights; every row says which weights it used.

The Ultralytics tests skip where the benchmark-only package is not installed (CI installs
``pomona[test]``, which does not include it)."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import pathlib

import pytest
import torch

from pomona.bench import peer_weights as pw
from pomona.bench.common import BenchConfig, _bench_frame
from pomona.errors import CheckpointError

pw.ultralytics_env()
HAS_ULTRALYTICS = importlib.util.find_spec("ultralytics") is not None
needs_ultralytics = pytest.mark.skipif(not HAS_ULTRALYTICS, reason="ultralytics (benchmark-only) is not installed")

#: a recipe that trains in seconds: enough to check caching, not a useful model
TINY = pw.YoloRecipe(scenes=4, val_scenes=2, scene_size=(128, 96), imgsz=96, epochs=1, batch=2, nbs=2)
MODEL = "yolov8n-seg"


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory):
    """The tiny recipe trained once into a fresh cache folder; (folder, path, number of trainings)."""
    folder = tmp_path_factory.mktemp("peer-cache")
    calls = []
    real = pw._train

    def counted(*args, **kwargs):
        calls.append(args)
        return real(*args, **kwargs)

    pw._train = counted
    try:
        torch.set_num_threads(1)
        messages = []
        entry, path = pw.trained_yolo_weights(MODEL, TINY, folder, log=messages.append)
        yield folder, path, calls, messages, counted
    finally:
        pw._train = real


def _segmentation_model():
    from ultralytics.nn.tasks import SegmentationModel

    return SegmentationModel(f"{MODEL}.yaml", nc=1, verbose=False).eval()


@needs_ultralytics
def test_cache_key_follows_everything_that_makes_the_weights(monkeypatch, tmp_path):
    key = pw.cache_key(MODEL, TINY)
    assert key == pw.cache_key(MODEL, pw.YoloRecipe(**dataclasses.asdict(TINY)))  # stable
    changed = [dataclasses.replace(TINY, epochs=2), dataclasses.replace(TINY, data_seed=7),
               dataclasses.replace(TINY, scenes=5), dataclasses.replace(TINY, imgsz=128)]
    keys = {key, pw.cache_key("yolov8s-seg", TINY), *(pw.cache_key(MODEL, r) for r in changed)}
    assert len(keys) == 6
    monkeypatch.setattr(pw, "RECIPE_VERSION", pw.RECIPE_VERSION + 1)
    assert pw.cache_key(MODEL, TINY) != key
    monkeypatch.setenv("POMONA_CACHE", str(tmp_path))
    assert pw.cache_dir() == tmp_path / "bench"
    assert pw.cache_path(MODEL, TINY) == tmp_path / "bench" / f"{MODEL}-{pw.cache_key(MODEL, TINY)}.pt"
    monkeypatch.delenv("POMONA_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert pw.cache_dir() == tmp_path / "xdg" / "pomona" / "bench"


@needs_ultralytics
@pytest.mark.slow
def test_tiny_recipe_trains_once_then_loads_from_the_cache(tiny_weights):
    folder, path, calls, messages, _ = tiny_weights
    assert len(calls) == 1 and path.parent == folder and path.name == f"{MODEL}-{pw.cache_key(MODEL, TINY)}.pt"
    assert messages[0].startswith(f"training {MODEL} peer weights with Ultralytics") and "min on" in messages[0]
    assert not [p for p in folder.iterdir() if p != path]  # the scratch folder and temp files are gone
    mtime = path.stat().st_mtime_ns
    entry, again = pw.trained_yolo_weights(MODEL, TINY, folder)
    assert again == path and len(calls) == 1 and path.stat().st_mtime_ns == mtime
    assert entry["description"].startswith("trained: Ultralytics ") and "4 synthetic 128x96 scenes" in entry["description"]
    # weights_only-safe file whose state fits a fresh model and differs from its random init
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == pw.FORMAT and raw["recipe"] == dataclasses.asdict(TINY)
    model = _segmentation_model()
    fresh = {k: v.clone() for k, v in model.state_dict().items()}
    description = pw.load_weights_file(model, MODEL, path)
    assert description == entry["description"]
    loaded = model.state_dict()
    assert set(loaded) == set(fresh)
    assert any(not torch.equal(loaded[k], fresh[k]) for k in fresh if fresh[k].is_floating_point())
    assert all(torch.equal(loaded[k], entry["state_dict"][k]) for k in loaded)


@needs_ultralytics
def test_unreadable_cache_files_are_trained_again_or_refused(tmp_path, monkeypatch):
    key = pw.cache_key(MODEL, TINY)
    path = tmp_path / f"{MODEL}-{key}.pt"
    calls = []

    def fake_train(model, recipe, folder):  # what _train returns, without the minutes
        calls.append(model)
        return {"state_dict": {"w": torch.ones(2)}, "description": "trained: fake", "recipe": {}, "ultralytics": "x",
                "metrics": {}, "train_s": 0.0}

    monkeypatch.setattr(pw, "_train", fake_train)
    for bad in (b"not a torch file", b"PK\x03\x04 cut off"):
        path.write_bytes(bad)
        messages = []
        entry, got = pw.trained_yolo_weights(MODEL, TINY, tmp_path, log=messages.append)
        assert got == path and entry["description"] == "trained: fake"
        assert str(path) in messages[0] and "training them again" in messages[0]
    # a pickled object (not weights_only-safe) and another model's file are refused, naming the file
    torch.save({"format": pw.FORMAT, "state_dict": {}, "x": pathlib.PurePosixPath("x")}, path)
    with pytest.raises(CheckpointError, match="cannot read the peer weights") as exc:
        pw.load_weights(path, MODEL, key)
    assert str(path) in str(exc.value)
    torch.save({"format": pw.FORMAT, "state_dict": {}, "model": "yolov8s-seg", "key": key}, path)
    with pytest.raises(CheckpointError, match="not 'yolov8n-seg'"):
        pw.load_weights(path, MODEL, key)
    with pytest.raises(CheckpointError, match="not found"):
        pw.load_weights_file(_segmentation_model(), MODEL, tmp_path / "missing.pt")
    # weights that do not fit the model: pomona's error naming the file
    pw.trained_yolo_weights(MODEL, TINY, tmp_path)  # (rewrites the file from fake_train)
    with pytest.raises(CheckpointError, match="do not fit the model"):
        pw.load_weights_file(_segmentation_model(), MODEL, path)
    assert len(calls) == 3


@needs_ultralytics
@pytest.mark.slow
def test_yolo_rows_say_which_weights_they_used(tiny_weights, monkeypatch):
    from pomona.bench.memory import _memory_child
    from pomona.bench.peers import bench_peer
    from pomona.bench.report import format_report

    folder, path, calls, _, _ = tiny_weights
    frame, _ = _bench_frame((128, 96), 0)
    cfg = BenchConfig(size=(128, 96), repeats=1, warmup=0, detections=5, fast_only=True, peer_recipe=TINY,
                      peer_cache=str(folder))
    trained = bench_peer(MODEL, cfg, frame, localize_ms=1.0)
    assert trained.weights.startswith("trained: Ultralytics") and trained.weights_file == str(path)
    assert len(calls) == 1  # loaded from the cache
    rand = bench_peer(MODEL, dataclasses.replace(cfg, weights="random"), frame, localize_ms=1.0)
    assert rand.weights == "random" and rand.weights_file is None
    assert trained.detections == rand.detections == 5
    rows = [dataclasses.asdict(r) | {"total_ms": r.total_ms} for r in (trained, rand)]
    result = {"frame": {"width": 128, "height": 96, "apples": 1}, "torch": "x", "threads": 1, "repeats": 1,
              "warmup": 0, "detections": 5, "matmul_peak_gflops": {"fp32": 100.0}, "rows": rows, "targets": []}
    text = format_report(json.loads(json.dumps(result)))
    lines = text.splitlines()
    start = lines.index("weights per row:")
    assert lines[start + 1].split() [:2] == [MODEL, "trained:"] and lines[start + 1].endswith(f"cached at {path}")
    assert lines[start + 2].split() == [MODEL, "random"]
    from pomona.bench import memory as memory_module

    posts = []
    real_pipeline = memory_module.yolo_pipeline

    def spying_pipeline(*args, **kwargs):
        pre, post = real_pipeline(*args, **kwargs)
        return pre, lambda *a: posts.append(post(*a)) or posts[-1]

    monkeypatch.setattr(memory_module, "yolo_pipeline", spying_pipeline)
    memory = _memory_child(MODEL, 128, 96, 5, "eager", "trained", str(path))
    assert memory["peak_mb"] >= memory["after_build_mb"] > 0
    # the memory row post-processes like the timed row: 5 masks of the frame's size, every frame
    assert len(posts) == 4 and all(p.shape == (5, 96, 128) for p in posts)


@needs_ultralytics
def test_the_detection_check_tells_random_weights_from_apple_detections():
    torch.manual_seed(0)
    check = pw._detection_check(_segmentation_model(), dataclasses.replace(TINY, scene_size=(320, 240), imgsz=320))
    assert check["apples"] > 0 and check["best_score"] < 0.05 and check["detections"] == 0
    assert check["top_median_side_px"] > 4 * check["apple_median_side_px"]  # random init: frame-sized boxes
    assert not pw.detects_apples(check)
    good = dict(check, detections=check["apples"] // 2, top_median_side_px=1.2 * check["apple_median_side_px"])
    assert pw.detects_apples(good)
    assert not pw.detects_apples(dict(good, top_median_side_px=3 * check["apple_median_side_px"]))
    assert not pw.detects_apples(dict(good, detections=0))


def test_pomona_rows_of_the_builtin_architecture_use_the_builtin_weights():
    from pomona.bench.ours import build_pomona_model
    from pomona.engine.checkpoint import inference_state, load_checkpoint
    from pomona.resources import builtin_model_path

    try:
        path = builtin_model_path()
    except Exception:
        pytest.skip("this install has no built-in model")
    data = load_checkpoint(path)
    name = data["model_name"]
    model = build_pomona_model(f"{name}@160x128", (160, 128), 5)
    assert model.pomona_weights == f"built-in weights ({path.name})"
    stored = inference_state(data)
    state = model.state_dict()
    assert all(torch.equal(state[k], stored[k].to(state[k].dtype)) for k in stored)
    assert model.test_cfg.max_per_img == 5  # the benchmark's equal-work settings, not the checkpoint's
    rand = build_pomona_model(f"{name}@160x128", (160, 128), 5, weights="random")
    assert rand.pomona_weights == "random"
    assert build_pomona_model("solov2_tiny", (160, 128), 5).pomona_weights == "random"


def test_bench_refuses_unknown_weights(capsys):
    from pomona.bench import run_benchmark
    from pomona.cli import main
    from pomona.errors import ConfigError

    with pytest.raises(ConfigError, match="weights must be"):
        run_benchmark(BenchConfig(models=["solov2_tiny"], peers=[], weights="imagenet"))
    with pytest.raises(SystemExit):
        main(["bench", "--weights", "imagenet"])
    assert "invalid choice" in capsys.readouterr().err


@needs_ultralytics
def test_yolo_nms_gets_the_candidate_budget_solov2_gets(monkeypatch):
    # at score threshold 0 Ultralytics' NMS would take every anchor; both sides get 4 x detections candidates
    from ultralytics.utils import nms

    from pomona.bench.common import CANDIDATES_PER_DETECTION
    from pomona.bench.peers import bench_peer

    seen = []
    real = nms.non_max_suppression

    def recording(*args, **kwargs):
        seen.append(kwargs.get("max_nms"))
        return real(*args, **kwargs)

    monkeypatch.setattr(nms, "non_max_suppression", recording)
    frame, _ = _bench_frame((128, 96), 0)
    cfg = BenchConfig(size=(128, 96), repeats=1, warmup=0, detections=5, fast_only=True, weights="random")
    row = bench_peer(MODEL, cfg, frame, localize_ms=1.0)
    assert seen and set(seen) == {CANDIDATES_PER_DETECTION * 5} and row.detections == 5
