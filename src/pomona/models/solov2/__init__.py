"""SOLOv2 and the segmentation paper's improved SOLOv2 (EfficientNetV2 + lightweight spatial attention).

Parts: :mod:`.neck` (FPN + unified mask features), :mod:`.head` (kernel + category branches),
:mod:`.targets` (cell assignment), :mod:`.losses` (Dice + focal), :mod:`.postprocess` (maskness,
Matrix NMS, paste back, boxes), :mod:`.model` (composition), :mod:`.builders` (named models,
registered on import).
"""

from pomona.models.solov2 import builders  # noqa: F401  (registers the named builders)
from pomona.models.solov2.model import SOLOv2, SOLOv2Network, build_solov2
from pomona.models.solov2.postprocess import PostprocessConfig

__all__ = ["SOLOv2", "SOLOv2Network", "build_solov2", "PostprocessConfig"]
