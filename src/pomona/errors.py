"""One exception family for everything pomona reports to its users.

Every message names the input (a file, a topic, a config key) and the problem, so
that the command line can print it as a single line. Catch :class:`PomonaError`
to catch them all.
"""

from __future__ import annotations

import itertools
import os
import reprlib
from typing import Any, Optional, Union

PathLike = Union[str, "os.PathLike[str]"]

__all__ = [
    "PomonaError",
    "DataError",
    "ImageReadError",
    "DepthError",
    "SizeMismatchError",
    "AnnotationError",
    "EmptyDatasetError",
    "CameraError",
    "ConfigError",
    "ModelError",
    "CheckpointError",
    "SourceError",
    "short_repr",
]


class PomonaError(Exception):
    """Base class of every error pomona raises on purpose.

    Args:
        problem: what is wrong, in words a user understands.
        source: the file, folder, topic or argument the problem is in (optional).
    """

    def __init__(self, problem: str, source: Optional[PathLike] = None):
        self.problem = str(problem)
        self.source = None if source is None else os.fspath(source)
        super().__init__(self.problem if self.source is None else f"{self.source}: {self.problem}")


class DataError(PomonaError):
    """Input data (images, depth, annotations) cannot be used as given."""


class ImageReadError(DataError):
    """An image file is missing, unreadable, truncated or of an unexpected kind."""


class DepthError(DataError):
    """A depth image has the wrong dtype, shape or an absurd range for its unit."""


class SizeMismatchError(DataError):
    """Colour, depth, masks or intrinsics disagree about the image size."""


class AnnotationError(DataError):
    """An annotation file is malformed or refers to things that do not exist."""


class EmptyDatasetError(DataError):
    """A dataset holds no images (or no usable ones)."""


class CameraError(PomonaError):
    """Camera intrinsics are missing, malformed or inconsistent."""


class ConfigError(PomonaError):
    """A configuration file, override or argument is invalid."""


class ModelError(PomonaError):
    """A model name, architecture option or input is invalid."""


class CheckpointError(PomonaError):
    """A checkpoint cannot be read, is unsafe, or does not fit the model."""


class SourceError(PomonaError):
    """A camera, recording or bag cannot deliver frames."""


class _BoundedRepr(reprlib.Repr):
    """``reprlib.Repr`` whose cost is bounded by its limits, whatever the value: dict keys are not
    sorted (sorting a million-key dict is slow), huge integers are not converted to decimal and
    ``bytes`` are cut before they are shown. Nested containers stop at ``maxlevel`` and show at most
    ``maxlist`` / ``maxdict`` ... items, so an expanded YAML alias bomb costs no more than a small list."""

    def __init__(self) -> None:
        super().__init__()
        self.maxlevel = 3
        self.maxtuple = self.maxlist = self.maxarray = self.maxset = self.maxfrozenset = self.maxdeque = 6
        self.maxdict = 4
        self.maxstring = self.maxother = self.maxlong = 40

    def repr_int(self, x: int, level: int) -> str:
        if abs(x) >= 10**30:  # no decimal conversion (quadratic in the digits; refused past 4300)
            digits = int((x.bit_length() - 1) * 0.30102999566398120) + 1
            digits += abs(x) >= 10**digits  # exact: 10**(digits - 1) <= |x| < 10**digits
            return f"<an integer of {digits} digits>"
        return super().repr_int(x, level)

    def repr_dict(self, x: dict, level: int) -> str:
        if not x:
            return "{}"
        if level <= 0:
            return "{...}"
        parts = [f"{self.repr1(k, level - 1)}: {self.repr1(v, level - 1)}"
                 for k, v in itertools.islice(x.items(), self.maxdict)]
        if len(x) > self.maxdict:
            parts.append("...")
        return "{" + ", ".join(parts) + "}"

    def repr_bytes(self, x: bytes, level: int) -> str:
        text = repr(x[: self.maxstring])
        return text if len(x) <= self.maxstring else text[:-1] + "...'"

    def repr_instance(self, x: Any, level: int) -> str:
        if isinstance(x, (bytes, bytearray)):
            return self.repr_bytes(bytes(x[: self.maxstring + 1]), level)
        if isinstance(x, dict):  # dict subclasses (e.g. OrderedDict)
            return self.repr_dict(x, level)
        return f"<{type(x).__name__}>" if _costly(x) else super().repr_instance(x, level)


def _costly(x: Any) -> bool:
    """Whether ``repr(x)`` may be expensive (a container of unknown type with many items)."""
    try:
        return len(x) > 1000
    except Exception:  # noqa: BLE001 (no len(), or a len() that fails)
        return False


_SHORT = _BoundedRepr()


def short_repr(value: Any, limit: int = 40) -> str:
    """A ``repr`` of a user's value for a message: at most ``limit`` characters, computed in time
    bounded by that limit however large or deep ``value`` is (an expanded YAML alias bomb, a
    400-digit integer, a million-name list)."""
    try:
        text = _SHORT.repr(value)
    except Exception:  # noqa: BLE001 (a value whose repr fails)
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[: limit - 3] + "..."
