"""Shared fixtures. Real data lives in ../shared/data beside the checkout (or $POMONA_SHARED_DATA)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

_REPO = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    env = os.environ.get("POMONA_SHARED_DATA")
    return Path(env) if env else _REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real-data folder; tests using it are skipped with a clear message when it is absent."""
    path = shared_data_dir()
    if not path.is_dir():
        pytest.skip(f"real data folder {path} is absent (set POMONA_SHARED_DATA to point at shared/data)")
    return path


@pytest.fixture(scope="module")
def one_torch_thread():
    """One intra-op thread for a module's tests (``pytestmark = pytest.mark.usefixtures("one_torch_thread")``):
    on 2 shared cores two threads per process oversubscribe them and run far slower."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def watched_fifo(tmp_path):
    """``make(name) -> path``: a named pipe in tmp_path. Should a reader ever block opening it, a watchdog
    gives it a writer that closes at once after 5 s, so a regression fails the test instead of hanging."""
    import os
    import threading

    if not hasattr(os, "mkfifo"):
        pytest.skip("no named pipes here")
    timers = []

    def make(name: str) -> Path:
        fifo = tmp_path / name
        os.mkfifo(fifo)

        def unblock():
            try:
                os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
            except OSError:
                pass  # no reader waiting: the fix held

        timers.append(threading.Timer(5.0, unblock))
        timers[-1].start()
        return fifo

    yield make
    for timer in timers:
        timer.cancel()


# ----------------------------------------------------------------------------- tiny detectors


@pytest.fixture
def tiny_detector_run(tmp_path):
    """``make(model_name, *overrides) -> config``: one training iteration of a tiny detector at a
    64/96 px input on two synthetic scenes, one scene to evaluate, writing into ``tmp_path``."""
    pytest.importorskip("pomona.data.synthetic")
    from pomona.engine.config import load_config

    def make(model_name: str, *overrides: str):
        return load_config(None, [
            f"model.name={model_name}", "model.kwargs={min_size: 64, max_size: 96}", f"output_dir={tmp_path}",
            "data.train.source=synthetic", "data.train.kwargs={num: 2, seed: 0, size: [96, 72]}",
            "data.val.source=synthetic", "data.val.kwargs={num: 1, seed: 50, size: [96, 72]}",
            "solver.batch_size=2", "solver.epochs=1", "solver.warmup_iters=1", "solver.base_lr=0.001",
            "train.progress=false", "eval.max_overlays=0", *overrides,
        ])

    return make


@pytest.fixture
def blank_scene():
    """``(image, target)``: a 96 x 120 noise image with no apples and its empty target (masks included)."""
    torch.manual_seed(0)
    image = torch.rand(3, 96, 120)
    target = {"boxes": torch.zeros(0, 4), "labels": torch.zeros(0, dtype=torch.int64),
              "masks": torch.zeros(0, 96, 120, dtype=torch.uint8)}
    return image, target
