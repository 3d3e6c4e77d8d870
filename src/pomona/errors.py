"""One exception family for everything pomona reports to its users.

Every message names the input (a file, a topic, a config key) and the problem, so
that the command line can print it as a single line. Catch :class:`PomonaError`
to catch them all.
"""

from __future__ import annotations

import os
from typing import Optional, Union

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
