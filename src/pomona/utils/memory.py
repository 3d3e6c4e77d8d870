"""Giving freed heap back to the operating system."""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import gc

__all__ = ["release_free_heap"]


@functools.lru_cache(maxsize=1)
def _malloc_trim():
    """glibc's ``malloc_trim``, or None where the C library has none (musl, macOS, Windows)."""
    name = ctypes.util.find_library("c")
    if not name:
        return None
    try:
        return getattr(ctypes.CDLL(name), "malloc_trim", None)
    except OSError:
        return None


def release_free_heap() -> bool:
    """Collect garbage and return the C heap's free pages to the system (glibc's ``malloc_trim``).

    Exporting a graph and compiling it for a runtime frees hundreds of MB in many small blocks
    that the allocator keeps mapped, so a process that exported in-process stays that much larger
    than one that loaded the same graph from a file. After this call it is not. False where the C
    library cannot trim (the memory is then only collected)."""
    gc.collect()
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True
