"""pomona: RGB-D apple instance segmentation and picking-point localization."""

from pomona.errors import PomonaError

__version__ = "0.1.0"

__all__ = ["PomonaError", "__version__"]
