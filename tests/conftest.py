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
