"""Atomic file writes: a crash never leaves a half-written output or checkpoint.

A write goes to a temporary file beside its destination (``.<name>.<8 random characters>.tmp``)
and is renamed over it when complete. A process killed outright (``kill -9``, power loss) leaves
that temporary file behind; :func:`remove_stale_temp_files` removes those of one folder.
:func:`torch_load_refusal` words a failed ``torch.load(weights_only=True)`` for our errors.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import re
import tempfile
from pathlib import Path
from typing import IO, Iterator, Union

PathLike = Union[str, "os.PathLike[str]"]

__all__ = ["atomic_open", "atomic_write_text", "atomic_write_bytes", "remove_stale_temp_files", "torch_load_refusal"]

_TEMP_PREFIX, _TEMP_SUFFIX = ".", ".tmp"  # mkstemp adds 8 characters of [a-z0-9_] between name and suffix
_TEMP_NAME = re.compile(rf"^{re.escape(_TEMP_PREFIX)}.+\.[a-z0-9_]{{8}}{re.escape(_TEMP_SUFFIX)}$")


@contextlib.contextmanager
def atomic_open(path: PathLike, mode: str = "w", encoding: str | None = "utf-8") -> Iterator[IO]:
    """Open a temporary file beside ``path``; on success it replaces ``path`` in one rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    binary = "b" in mode
    fd, tmp = tempfile.mkstemp(prefix=f"{_TEMP_PREFIX}{path.name}.", suffix=_TEMP_SUFFIX, dir=path.parent)
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600 files; outputs get the usual mode
        with os.fdopen(fd, mode, encoding=None if binary else encoding) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_text(path: PathLike, text: str) -> None:
    with atomic_open(path, "w") as fh:
        fh.write(text)


def atomic_write_bytes(path: PathLike, data: bytes) -> None:
    with atomic_open(path, "wb") as fh:
        fh.write(data)


def remove_stale_temp_files(folder: PathLike) -> int:
    """Delete the temporary files that interrupted :func:`atomic_open` writes left in ``folder``.

    Only regular files directly in ``folder`` whose names follow the pattern :func:`atomic_open`
    makes (``.<name>.<8 random characters>.tmp``) go; subfolders and every other file stay. Call it
    only where no write into ``folder`` can be under way (e.g. before a run starts writing there).

    Returns:
        how many files were removed (0 when ``folder`` does not exist).
    """
    removed = 0
    try:
        entries = list(os.scandir(folder))
    except FileNotFoundError:
        return 0
    for entry in entries:
        if _TEMP_NAME.match(entry.name) and entry.is_file(follow_symlinks=False):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(entry.path)
                removed += 1
    return removed


_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_GLOBAL = re.compile(r"GLOBAL\s+([\w.]+)")


def torch_load_refusal(exc: BaseException) -> str:
    """One line saying why ``torch.load(weights_only=True)`` failed, for a :class:`~pomona.errors.PomonaError`.

    PyTorch's own message advises re-running with ``weights_only=False`` (or allow-listing the
    class), which would run whatever code the file holds; that advice is never passed on. A refused
    pickle is described by the Python object it holds; other errors keep their first line.
    """
    text = _ANSI.sub("", str(exc)).strip()
    if isinstance(exc, pickle.UnpicklingError):
        found = _GLOBAL.search(text)
        what = f"a pickled Python object ({found.group(1)})" if found else "pickled Python objects"
        return f"it holds {what}, not only tensors and plain values"
    first = text.splitlines()[0] if text else type(exc).__name__
    # cut any sentence that advises loading with weights_only=False
    kept = [s for s in re.split(r"(?<=\.)\s+", first) if "weights_only" not in s]
    return " ".join(kept) or type(exc).__name__
