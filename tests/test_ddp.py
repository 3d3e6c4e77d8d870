"""DDP under torchrun on the CPU (gloo): 2 processes x batch b == 1 process x batch 2b."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from pomona.engine.config import dump_config, load_config
from pomona.engine.train import train
from pomona.models import build_model

import test_engine_tiny_model  # noqa: F401  (registers the test models)

TESTS = Path(__file__).resolve().parent

OVERRIDES = [
    "model.name=test_tiny_segmenter", "imports=[test_engine_tiny_model]",
    "data.train.source=factory", "data.train.factory=test_engine_tiny_model:tiny_circles",
    "data.train.kwargs={num_images: 8}", "solver.batch_size=4", "solver.epochs=2", "solver.milestones=[1]",
    "solver.warmup_iters=2", "solver.base_lr=0.05", "solver.clip_grad_norm=5.0",
    "augment.scale_range=[0.9,1.1]", "augment.brightness=0.1",
    "train.progress=false", "train.log_every=1", "train.evaluate=false",
]


@pytest.mark.slow
def test_two_gloo_processes_match_one_process_with_the_global_batch(tmp_path):
    single_dir, ddp_dir = tmp_path / "single", tmp_path / "ddp"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        train(load_config(None, OVERRIDES), out_dir=single_dir)
    finally:
        torch.set_num_threads(threads)

    config_file = tmp_path / "ddp.yaml"
    config_file.write_text(dump_config(load_config(None, OVERRIDES)))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]),
               OMP_NUM_THREADS="1")
    env.pop("WORLD_SIZE", None), env.pop("RANK", None)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "pomona", "train", str(config_file), "train.device=cpu", "--out", str(ddp_dir), "--json"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout[proc.stdout.index("{"):])  # only rank 0 prints its result
    assert report["world_size"] == 2 and report["iteration"] == 4

    single = torch.load(single_dir / "checkpoint_last.pt", weights_only=True)
    ddp = torch.load(ddp_dir / "checkpoint_last.pt", weights_only=True)
    assert ddp["world_size"] == 2 and len(ddp["rng"]) == 2 and ddp["iteration"] == single["iteration"] == 4
    for key, value in single["model"].items():
        torch.testing.assert_close(ddp["model"][key], value, rtol=1e-5, atol=1e-6, msg=key)
    # The comparison means something only if training moved the weights well beyond the tolerance.
    torch.manual_seed(0)  # the config's seed: the initial weights of both runs
    initial = build_model("test_tiny_segmenter", num_classes=1).state_dict()
    assert max(float((single["model"][k] - initial[k]).abs().max()) for k in initial) > 1e-2
    # Rank 0 alone logs: one record per iteration, not two.
    its = [json.loads(line)["iteration"] for line in (ddp_dir / "metrics.jsonl").read_text().splitlines()]
    assert its == [1, 2, 3, 4]
    losses_single = [json.loads(line)["loss"] for line in (single_dir / "metrics.jsonl").read_text().splitlines()]
    losses_ddp = [json.loads(line)["loss"] for line in (ddp_dir / "metrics.jsonl").read_text().splitlines()]
    assert losses_ddp == pytest.approx(losses_single, rel=1e-5)  # logged losses are averaged over ranks
