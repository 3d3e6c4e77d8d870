"""Giving freed heap back to the system: the resident size falls where glibc can trim."""

from __future__ import annotations

import ctypes.util
import sys

import numpy as np
import pytest

from pomona.utils.memory import release_free_heap


def _rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * 4096 / 2**20


@pytest.mark.skipif(not sys.platform.startswith("linux") or not ctypes.util.find_library("c"),
                    reason="resident size via /proc and malloc_trim need Linux with glibc")
def test_freed_small_blocks_are_given_back():
    blocks = [np.ones(100_000 // 8) for _ in range(1500)]  # 150 MB of 100 kB blocks: the heap, not mmap
    keep = np.ones(100_000 // 8)  # allocated last: the heap's top stays in use, so free() alone keeps it all
    before = _rss_mb()
    del blocks
    after_free = _rss_mb()
    assert release_free_heap() is True
    after_release = _rss_mb()
    assert before - after_release > 100, (before, after_free, after_release)
    assert after_free - after_release > 100, (before, after_free, after_release)  # the release did it
    assert keep.sum() == 100_000 // 8
