"""`pomona bench`'s targets and trained checkpoints for pomona rows (no timing: tiny models, hand-made rows)."""

import pytest
import torch

from pomona.bench import (DEFAULT_MODELS, DEFAULT_PEERS, EDGE_DESIGN, MEMORY_TARGETS, TARGETS, build_pomona_model,
                          evaluate_targets)
from pomona.errors import CheckpointError, ConfigError


def _row(name, total, model, memory=None, family="peer"):
    pre = 1.0
    return {"name": name, "family": family, "stages_ms": {"preprocess": pre, "model": model, "postprocess": total - model - pre,
                                                          "localize": 0.0},
            "total_ms": total, "memory_mb": memory or {}, "gflops": None, "dtype": "fp32"}


def _by_target(targets):
    return {t["target"]: t for t in targets}


def test_the_edge_design_targets_are_end_to_end_forward_and_memory():
    assert MEMORY_TARGETS == ((EDGE_DESIGN, "yolov8n-seg", "1280x720"),)
    assert EDGE_DESIGN in DEFAULT_MODELS and EDGE_DESIGN + "@320x240" in DEFAULT_MODELS
    assert "yolov8s-seg" not in DEFAULT_PEERS and "yolov8n-seg@320x240" in DEFAULT_PEERS
    mem = lambda peak, inf: {"1280x720": {"after_import_mb": 500.0, "after_build_mb": 600.0, "peak_mb": peak,
                                          "inference_peak_mb": inf}}
    rows = [_row(EDGE_DESIGN, 80.0, 50.0, mem(900.0, 700.0), "pomona"),
            _row("yolov8n-seg", 100.0, 48.0, mem(850.0, 750.0)),
            _row(EDGE_DESIGN + "@320x240", 30.0, 20.0, family="pomona"),
            _row("yolov8n-seg@320x240", 40.0, 22.0)]
    got = _by_target(evaluate_targets({"rows": rows, "matmul_peak_gflops": {}}))
    e2e = got[f"{EDGE_DESIGN} at least 1.25x faster than yolov8n-seg (end to end)"]
    assert e2e["ratio"] == pytest.approx(100 / 80) and e2e["met"] and e2e["forward_ratio"] == pytest.approx(48 / 50)
    fwd = got[f"{EDGE_DESIGN} forward at least 1x as fast as yolov8n-seg's"]
    assert fwd["ratio"] == pytest.approx(48 / 50) and not fwd["met"] and fwd["shortfall"] == pytest.approx(50 / 48)
    small = got[f"{EDGE_DESIGN}@320x240 at least 1.25x faster than yolov8n-seg@320x240 (end to end)"]
    assert small["ratio"] == pytest.approx(40 / 30) and small["met"]
    assert got[f"{EDGE_DESIGN}@320x240 forward at least 1x as fast as yolov8n-seg@320x240's"]["met"]
    # memory: the peak while inferring when both rows have it (the process peak would say the opposite here)
    memory = got[f"{EDGE_DESIGN} peak memory at 1280x720 below yolov8n-seg's (inference peak)"]
    assert (memory["ours_mb"], memory["peer_mb"]) == (700.0, 750.0) and memory["met"]
    assert memory["ratio"] == pytest.approx(750 / 700)
    # a target whose rows did not run is left out; without inference peaks the process peaks decide
    rows[1]["memory_mb"]["1280x720"].pop("inference_peak_mb")
    got = _by_target(evaluate_targets({"rows": rows[:2], "matmul_peak_gflops": {}}))
    assert not any("320x240" in t for t in got)
    memory = got[f"{EDGE_DESIGN} peak memory at 1280x720 below yolov8n-seg's (peak)"]
    assert not memory["met"] and memory["shortfall"] == pytest.approx(900 / 850)
    assert [ours for ours, _, _, forward in TARGETS if forward is not None] == [EDGE_DESIGN, EDGE_DESIGN + "@320x240"]


def test_memory_is_measured_on_the_timed_path_and_eager_and_the_leaner_reported():
    from pomona.bench.memory import leanest, memory_backends

    assert memory_backends("fp32/openvino") == ("openvino", "eager")
    assert memory_backends("bf16/onnxruntime") == ("onnxruntime", "eager")
    assert memory_backends("fp32+cl+fuse/eager") == memory_backends("fp32 eager") == ("eager",)
    fields = {"after_import_mb": 500.0, "after_build_mb": 800.0}
    measured = {"openvino": {**fields, "peak_mb": 1200.0, "inference_peak_mb": 1150.0},
                "eager": {**fields, "peak_mb": 1080.0, "inference_peak_mb": 1010.0}}
    lean = leanest(measured)
    assert lean["backend"] == "eager" and lean["inference_peak_mb"] == 1010.0 and lean["peak_mb"] == 1080.0
    assert lean["paths"] == {"openvino": 1150.0, "eager": 1010.0}
    # without inference peaks the process peaks decide; a path that failed is reported, not chosen
    measured = {"openvino": {**fields, "peak_mb": 990.0}, "eager": {"error": "ModelError: no"}}
    lean = leanest(measured)
    assert lean["backend"] == "openvino" and lean["paths"] == {"openvino": 990.0, "eager": "ModelError: no"}
    assert leanest({"eager": {"error": "boom"}}) == {"error": "boom", "paths": {"eager": "boom"}}
    # the target compares the leaner paths, and says which they were
    rows = [_row(EDGE_DESIGN, 80.0, 50.0, {"1280x720": leanest({"openvino": {**fields, "peak_mb": 1180.0,
                                                                              "inference_peak_mb": 1130.0}})}, "pomona"),
            _row("yolov8n-seg", 100.0, 48.0, {"1280x720": leanest(measured | {"eager": {
                **fields, "peak_mb": 1050.0, "inference_peak_mb": 1020.0}})})]
    got = _by_target(evaluate_targets({"rows": rows, "matmul_peak_gflops": {}}))
    memory = got[f"{EDGE_DESIGN} peak memory at 1280x720 below yolov8n-seg's (peak)"]
    assert not memory["met"] and (memory["ours_backend"], memory["peer_backend"]) == ("openvino", "openvino")
    assert (memory["ours_mb"], memory["peer_mb"]) == (1180.0, 990.0)


def test_the_edge_design_is_the_one_model_list_calls_the_default_edge_design():
    from pomona.model_info import MODEL_ROLES

    assert [name for name, role in MODEL_ROLES.items() if role == "edge"] == [EDGE_DESIGN]


def _tiny_checkpoint(tmp_path, name="solov2_tiny", **kwargs):
    from pomona.engine.checkpoint import attach_identity, save_checkpoint
    from pomona.models import build_model

    torch.manual_seed(3)
    model = attach_identity(build_model(name, **kwargs), name, kwargs)  # as pomona train stores it
    return model, save_checkpoint(tmp_path / "trained.pt", model)


def test_a_trained_checkpoint_gives_a_pomona_row_its_weights_and_settings(tmp_path):
    # settings the checkpoint stores (scale ranges, grid reference) come with it; the input size is the bench's
    ranges = ((1.0, 20.0), (10.0, 40.0), (20.0, 80.0), (40.0, 160.0), (80.0, 2048.0))
    trained, path = _tiny_checkpoint(tmp_path, scale_ranges=ranges, grid_reference=128)
    model = build_pomona_model("solov2_tiny@96x64", (160, 128), 5, "random", str(path))
    assert model.pomona_weights == f"trained checkpoint ({path})"
    assert model.scale_ranges == ranges and model.network.head.grid_reference == 128
    state, want = model.state_dict(), trained.state_dict()
    assert state.keys() == want.keys() and all(torch.equal(state[k], want[k]) for k in want)
    assert model.test_cfg.max_per_img == 5 and model.test_cfg.score_thr == 0.0
    random = build_pomona_model("solov2_tiny", (160, 128), 5, "random")
    assert random.pomona_weights == "random" and not all(torch.equal(random.state_dict()[k], want[k]) for k in want)
    with pytest.raises(CheckpointError, match="trained.pt: holds weights of 'solov2_tiny', not of 'solov2_r18_lite'"):
        build_pomona_model("solov2_r18_lite", (160, 128), 5, "random", str(path))


def test_bench_checkpoint_option_is_checked_before_anything_is_timed(tmp_path, capsys):
    from pomona.cli import main

    _, path = _tiny_checkpoint(tmp_path)
    base = ["bench", "--models", "solov2_tiny", "--peers", "--memory", "--repeats", "1"]
    assert main([*base, "--checkpoint", "solov2_tiny"]) == 2
    assert "--checkpoint: must look like NAME=PATH" in capsys.readouterr().err
    for item, message in ((f"solov2_r50={path}", "checkpoint for 'solov2_r50', which is not among the models timed "
                                                   "(solov2_tiny)"),
                          (f"solov2_tiny={tmp_path / 'missing.pt'}", "missing.pt: checkpoint file not found")):
        assert main([*base, "--checkpoint", item]) == 2
        assert message in capsys.readouterr().err


def test_the_peak_while_inferring_is_measured_apart_from_the_build():
    import numpy as np

    from pomona.bench.memory import _peak_rss_mb, _reset_peak_rss

    if not _reset_peak_rss():
        pytest.skip("this kernel does not let a process reset its resident high-water mark")
    block = np.ones(200 * 2**20 // 8)  # 200 MB resident, then freed
    high = _peak_rss_mb()
    del block
    assert _reset_peak_rss()
    assert _peak_rss_mb() < high - 150


def test_a_pomona_memory_row_runs_its_whole_pipeline_on_the_benchmark_frame(monkeypatch):
    from pomona.bench.memory import _memory_child
    from pomona.inference.runner import SOLOv2Inference

    calls = []
    real = SOLOv2Inference.postprocess

    def counting(self, *args, **kwargs):
        calls.append(args[-1])  # the original frame sizes
        return real(self, *args, **kwargs)

    monkeypatch.setattr(SOLOv2Inference, "postprocess", counting)
    memory = _memory_child(EDGE_DESIGN, 128, 96, 5, "eager", "random")
    assert calls == [[(96, 128)]] * 4  # the first frame and the three measured ones, post-processed
    assert memory["peak_mb"] >= memory["after_build_mb"] > memory["after_import_mb"] > 0
    if "inference_peak_mb" in memory:
        assert 0 < memory["inference_peak_mb"] <= memory["peak_mb"] + 1


def test_bench_ratios_reads_runs_and_gives_the_medians(tmp_path, capsys):
    import json
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import bench_ratios

    mem = lambda inf: {"1280x720": {"after_import_mb": 1.0, "after_build_mb": 1.0, "peak_mb": inf, "inference_peak_mb": inf}}
    paths = []
    for k, (ours_total, peer_total) in enumerate([(80.0, 100.0), (90.0, 99.0), (50.0, 100.0)]):
        rows = [_row(EDGE_DESIGN, ours_total, 40.0, mem(1200.0), "pomona"), _row("yolov8n-seg", peer_total, 44.0, mem(1000.0))]
        for r in rows:
            r["stages_ms"]["localize"] = 10.0
        paths.append(tmp_path / f"run{k}.json")
        paths[-1].write_text(json.dumps({"rows": rows}))
    assert bench_ratios.main([*map(str, paths), "--json"]) == 0
    found = json.loads(capsys.readouterr().out)
    speed, memory = found  # the 320x240 pair is in no run, so it is left out
    assert (speed["ours"], speed["peer"]) == (EDGE_DESIGN, "yolov8n-seg")
    assert speed["median"]["end to end"] == pytest.approx(100 / 80)  # runs 1.25, 1.1, 2.0
    assert speed["median"]["forward"] == pytest.approx(1.1)
    assert speed["median"]["end to end without localization"] == pytest.approx(90 / 70)  # 1.29, 1.11, 2.25
    assert memory["median"]["peak memory at 1280x720"] == pytest.approx(1000 / 1200)
    assert "forward, rows back to back" not in speed["values"]  # runs of a bench without interleaved timing
    for path in paths:  # the same runs as interleaved ones: their back-to-back medians are compared too
        result = json.loads(path.read_text())
        for r in result["rows"]:
            r["sequential_stages_ms"] = {**r["stages_ms"], "model": 20.0 if r["family"] == "pomona" else 30.0}
        path.write_text(json.dumps(result))
    assert bench_ratios.main([*map(str, paths), "--json"]) == 0
    speed = json.loads(capsys.readouterr().out)[0]
    assert speed["median"]["forward"] == pytest.approx(1.1)  # the reported (interleaved) figures stay
    assert speed["values"]["forward, rows back to back"] == pytest.approx([1.5, 1.5, 1.5])
    assert speed["values"]["end to end, rows back to back"][0] == pytest.approx((110 - 14) / (90 - 20))  # + localize 10
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    with pytest.raises(SystemExit, match="bad.json: not a `pomona bench --out` file"):
        bench_ratios.main([str(bad)])
