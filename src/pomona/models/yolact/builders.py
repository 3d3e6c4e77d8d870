"""Named YOLACT builders (registered with :func:`pomona.models.register_model`).

Like the other detectors, a builder takes ``num_classes`` (object classes, default 1),
``weights_path`` (a whole-model state dict, e.g. one trained here; class-count dependent layers
that do not fit are skipped with a log line), ``backbone_weights_path`` (a local torchvision
classification state dict for the backbone), ``backbone_kwargs`` and any :func:`build_yolact`
option. Nothing is downloaded; without weights the model is randomly initialised and one log
line says so.
"""

from __future__ import annotations

import os
from typing import Optional, Union

from pomona.models.backbones import build_backbone
from pomona.models.registry import register_model
from pomona.models.yolact.model import YOLACT, build_yolact

__all__ = ["yolact_r50_fpn", "yolact_tiny", "CLASS_DEPENDENT_PREFIXES"]

PathLike = Union[str, "os.PathLike[str]"]

#: Layers whose shapes depend on the class count (skipped when loading weights of another count).
CLASS_DEPENDENT_PREFIXES = ("network.head.cls_out.", "network.semantic_head.")

# mmdetection's YOLACT-R50 trains BatchNorm statistics and every stage (norm_eval False, no frozen stages).
_BACKBONE_DEFAULTS = dict(norm_eval=False, frozen_stages=-1)


def _build(name: str, backbone_name: str, *, num_classes: int, weights_path: Optional[PathLike],
           backbone_weights_path: Optional[PathLike], backbone_kwargs: Optional[dict], defaults: dict,
           **kwargs) -> YOLACT:
    from pomona.models.rcnn import load_detector_weights

    backbone = build_backbone(backbone_name, weights_path=backbone_weights_path, **(backbone_kwargs or {}))
    model = build_yolact(backbone, num_classes=num_classes, **{**defaults, **kwargs})
    if weights_path is not None:
        load_detector_weights(model, weights_path, name, class_dependent=CLASS_DEPENDENT_PREFIXES)
    return model


@register_model("yolact_r50_fpn")
def yolact_r50_fpn(*, num_classes: int = 1, weights_path: Optional[PathLike] = None,
                   backbone_weights_path: Optional[PathLike] = None, backbone_kwargs: Optional[dict] = None,
                   **kwargs) -> YOLACT:
    """YOLACT-R50-FPN as the segmentation paper's Table 2 counts it (mmdetection's configuration):
    ResNet-50, FPN P3-P7 (P6 from C5), a 256-channel shared head with 3 anchors per location,
    a protonet of 32 prototypes on P3, 550 px input. 34.727M parameters with one class (Table 2: 34.73M).

    ``backbone_kwargs`` go to the ResNet-50 builder (default ``norm_eval=False, frozen_stages=-1``).
    """
    backbone_kwargs = {**_BACKBONE_DEFAULTS, **(backbone_kwargs or {})}
    return _build("yolact_r50_fpn", "resnet50", num_classes=num_classes, weights_path=weights_path,
                  backbone_weights_path=backbone_weights_path, backbone_kwargs=backbone_kwargs, defaults={},
                  **kwargs)


@register_model("yolact_tiny")
def yolact_tiny(*, num_classes: int = 1, weights_path: Optional[PathLike] = None,
                backbone_weights_path: Optional[PathLike] = None, backbone_kwargs: Optional[dict] = None,
                **kwargs) -> YOLACT:
    """For tests and smoke runs only: the YOLACT architecture on the tiny trunk, 32 channels,
    8 prototypes, 128 px input (0.38M params)."""
    defaults = dict(fpn_channels=32, head_channels=32, proto_channels=32, num_prototypes=8, min_size=128,
                    max_size=128)
    return _build("yolact_tiny", "tiny_convnet", num_classes=num_classes, weights_path=weights_path,
                  backbone_weights_path=backbone_weights_path, backbone_kwargs=backbone_kwargs, defaults=defaults,
                  **kwargs)
