"""Faster / Mask R-CNN baselines on torchvision: the detection paper's ZFNet and VGG16 detectors,
and torchvision's R50-FPN Faster and Mask R-CNN.

All four follow torchvision's detection contract (see :mod:`pomona.models`) and are registered
by name (``faster_rcnn_zf``, ``faster_rcnn_vgg16``, ``faster_rcnn_r50_fpn``, ``mask_rcnn_r50_fpn``).
``num_classes`` counts object classes (1 = apple); torchvision's class count adds background.

ZFNet / VGG16 follow py-faster-rcnn's ``faster_rcnn_end2end`` models, which the detection paper
(Caffe, "k is 9") used:

* one stride-16 feature map (ZF conv5, 256 channels; VGG16 conv5_3, 512 channels);
* RPN: a 3x3 conv with as many channels as the feature map, k = 9 anchors = sizes 128/256/512
  (base 16 x scales 8/16/32) x aspect ratios 0.5/1/2;
* RoI max pooling at 1/16 (6x6 for ZF, 7x7 for VGG16, as py-faster-rcnn) -> fc6 4096 -> ReLU ->
  dropout 0.5 -> fc7 4096 -> ReLU -> dropout 0.5 -> class scores and class-specific boxes;
* py-faster-rcnn's sampling and test settings: 600/1000 px input, RPN pre/post-NMS 12000/2000
  (train) and 6000/300 (test), 128 RoIs per image with 25 % foreground, box NMS 0.3.

Known differences from Caffe (torchvision's parts): the RPN scores each anchor with one sigmoid
logit, not a 2-way softmax (9 instead of 18 outputs); RoIs with IoU < 0.5 are all background
(py-faster-rcnn: [0.1, 0.5)); no minimum proposal size of 16 px; PyTorch pooling rounds down.

The default anchors are py-faster-rcnn's (PASCAL objects at 600 px); apples of 40-65 px in a
1920x1080 frame are 20-35 px at 600 px, so for real work pass ``anchor_sizes`` that bracket the
training boxes (e.g. ``(16, 32, 64)``: still k = 9), or run the ``_r50_fpn`` models (32..512 on P2..P6).

Weights: nothing is downloaded. ``backbone_weights_path`` is a local state dict of the ImageNet
classification model (torchvision ``vgg16`` / ``resnet50`` layout; ``ZFNetFeatures`` layout for ZF);
for VGG16 its fc6/fc7 also initialise the box head, as py-faster-rcnn does. ``weights_path`` is
a state dict of the whole detector (e.g. one trained here, or torchvision's COCO file: class-count
dependent predictor weights that do not fit are skipped with a log line). Both are read with
``torch.load(weights_only=True)``; without them the model is randomly initialised (one log line).
"""

from __future__ import annotations

import logging
import os
from collections import OrderedDict
from typing import Dict, List, Optional, Sequence, Tuple, Union

import torch
import torch.nn as nn
import torch.nn.functional as F
import torchvision
from torch import Tensor
from torchvision.models.detection import FasterRCNN, MaskRCNN
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.backbone_utils import resnet_fpn_backbone
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor
from torchvision.models.detection.rpn import RPNHead
from torchvision.ops import MultiScaleRoIAlign, RoIPool
from torchvision.ops.misc import FrozenBatchNorm2d

from pomona.errors import CheckpointError, ModelError
from pomona.models.backbones import FeatureSpec, load_state_dict_file
from pomona.models.registry import register_model
from pomona.models.zfnet import ZFNetFeatures

__all__ = [
    "PY_FASTER_RCNN_ANCHOR_SIZES",
    "PY_FASTER_RCNN_ASPECT_RATIOS",
    "SingleMapBackbone",
    "SingleMapRoIPool",
    "FCBoxHead",
    "load_detector_weights",
    "faster_rcnn_zf",
    "faster_rcnn_vgg16",
    "faster_rcnn_r50_fpn",
    "mask_rcnn_r50_fpn",
]

logger = logging.getLogger("pomona.models")

PathLike = Union[str, "os.PathLike[str]"]

# py-faster-rcnn generate_anchors: base 16 x scales (8, 16, 32), ratios (0.5, 1, 2) -> k = 9.
PY_FASTER_RCNN_ANCHOR_SIZES: Tuple[int, ...] = (128, 256, 512)
PY_FASTER_RCNN_ASPECT_RATIOS: Tuple[float, ...] = (0.5, 1.0, 2.0)

# py-faster-rcnn lib/fast_rcnn/config.py (TRAIN / TEST) in torchvision's argument names.
_PY_FASTER_RCNN_SETTINGS = dict(
    rpn_pre_nms_top_n_train=12000,
    rpn_post_nms_top_n_train=2000,
    rpn_pre_nms_top_n_test=6000,
    rpn_post_nms_top_n_test=300,
    rpn_nms_thresh=0.7,
    rpn_fg_iou_thresh=0.7,
    rpn_bg_iou_thresh=0.3,
    rpn_batch_size_per_image=256,
    rpn_positive_fraction=0.5,
    box_batch_size_per_image=128,
    box_positive_fraction=0.25,
    box_fg_iou_thresh=0.5,
    box_bg_iou_thresh=0.5,
    box_nms_thresh=0.3,
    box_score_thresh=0.05,
)

# Predictor layers whose shapes depend on the class count (skipped when fine-tuning from COCO).
_CLASS_DEPENDENT_PREFIXES = ("roi_heads.box_predictor.", "roi_heads.mask_predictor.mask_fcn_logits.")


# ----------------------------------------------------------------------------- parts


class SingleMapBackbone(nn.Module):
    """A plain conv trunk as a torchvision detection backbone with one named output.

    ``forward``: [B, 3, H, W] -> ``OrderedDict{name: [B, C, H/stride, W/stride]}``. ``out_channels``
    is an int, as torchvision's ``FasterRCNN`` requires; ``output_shape()`` gives
    ``{name: FeatureSpec(channels, stride)}`` like :mod:`pomona.models.backbones` (names there are
    ``c<log2 stride>``, so a stride-16 map is ``c4``).
    """

    def __init__(self, body: nn.Module, out_channels: int, stride: int, name: str = "c4"):
        super().__init__()
        self.body = body
        self.out_channels = int(out_channels)
        self.stride = int(stride)
        self.feature_name = name

    def forward(self, x: Tensor) -> "OrderedDict[str, Tensor]":
        return OrderedDict([(self.feature_name, self.body(x))])

    def output_shape(self) -> "OrderedDict[str, FeatureSpec]":
        return OrderedDict([(self.feature_name, FeatureSpec(self.out_channels, self.stride))])


class SingleMapRoIPool(nn.Module):
    """Fast R-CNN's RoI max pooling on one feature map, with ``MultiScaleRoIAlign``'s call signature.

    Args:
        featmap_name: the feature map to pool from.
        output_size: pooled side (6 for ZF, 7 for VGG16 in py-faster-rcnn).
        spatial_scale: feature-map pixels per input pixel (1/16).
    """

    def __init__(self, featmap_name: str, output_size: int, spatial_scale: float):
        super().__init__()
        self.featmap_name = featmap_name
        self.pool = RoIPool(output_size, spatial_scale)

    def forward(
        self, features: Dict[str, Tensor], proposals: List[Tensor], image_shapes: List[Tuple[int, int]]
    ) -> Tensor:
        """features[name]: [B, C, h, w]; proposals: B x [K_i, 4] xyxy -> [sum K_i, C, s, s]."""
        feature = features[self.featmap_name]
        if feature.dtype in (torch.float16, torch.bfloat16):
            # torchvision's RoI pooling has no half-precision CPU kernel (and no autocast rule);
            # pool in float32 under autocast, the box head casts back.
            return self.pool(feature.float(), [p.float() for p in proposals])
        return self.pool(feature, proposals)


class FCBoxHead(nn.Module):
    """fc6 -> ReLU -> dropout -> fc7 -> ReLU -> dropout, as in the Caffe ZF / VGG16 detectors.

    Layer names ``fc6``/``fc7`` match torchvision's ``TwoMLPHead``. [K, C, s, s] -> [K, hidden].
    """

    def __init__(self, in_features: int, hidden: int = 4096, dropout: float = 0.5):
        super().__init__()
        self.fc6 = nn.Linear(in_features, hidden)
        self.fc7 = nn.Linear(hidden, hidden)
        self.dropout = dropout

    def forward(self, x: Tensor) -> Tensor:
        x = F.dropout(F.relu(self.fc6(x.flatten(start_dim=1))), self.dropout, self.training)
        return F.dropout(F.relu(self.fc7(x)), self.dropout, self.training)


# ----------------------------------------------------------------------------- helpers


def _check_num_classes(num_classes: int) -> None:
    if not isinstance(num_classes, int) or isinstance(num_classes, bool) or num_classes < 1:
        raise ModelError(f"num_classes counts object classes and must be an int >= 1, got {num_classes!r}")


def load_detector_weights(model: nn.Module, path: PathLike, name: str,
                          class_dependent: Sequence[str] = _CLASS_DEPENDENT_PREFIXES) -> None:
    """Load a whole-detector state dict; class-count dependent predictor weights may be skipped.

    ``class_dependent``: key prefixes whose shapes depend on the class count (default: the R-CNN
    predictors). Raises :class:`CheckpointError` naming ``path`` when other keys are missing,
    unexpected or of the wrong shape.
    """
    state = load_state_dict_file(path)
    own = model.state_dict()
    skipped = [
        k for k, v in state.items()
        if k in own and v.shape != own[k].shape and k.startswith(tuple(class_dependent))
    ]
    state = {k: v for k, v in state.items() if k not in skipped}
    missing = [k for k in own if k not in state and k not in skipped]
    unexpected = [k for k in state if k not in own]
    wrong_shape = [k for k in state if k in own and state[k].shape != own[k].shape]
    if missing or unexpected or wrong_shape:
        raise CheckpointError(
            f"weights do not fit model {name}: {len(missing)} missing keys (e.g. {missing[:3]}), "
            f"{len(unexpected)} unexpected (e.g. {unexpected[:3]}), wrong shapes for {wrong_shape[:3]}",
            path,
        )
    model.load_state_dict(state, strict=False)
    if skipped:
        logger.info("%s: class predictor weights of another class count skipped: %s", name, skipped)
    logger.info("%s: loaded weights from %s", name, os.fspath(path))


def _load_matching(module: nn.Module, state: Dict[str, Tensor], path: PathLike, name: str) -> None:
    """Strictly load ``state`` (already renamed to ``module``'s keys) or raise CheckpointError."""
    own = module.state_dict()
    missing = [k for k in own if k not in state]
    wrong_shape = [k for k in own if k in state and state[k].shape != own[k].shape]
    if missing or wrong_shape:
        raise CheckpointError(
            f"backbone weights do not fit {name}: missing {missing[:3]}, wrong shapes for {wrong_shape[:3]}", path
        )
    module.load_state_dict({k: state[k] for k in own})


def _single_map_faster_rcnn(
    backbone: SingleMapBackbone,
    *,
    num_classes: int,
    min_size: int,
    max_size: int,
    roi_output_size: int,
    roi_op: str,
    anchor_sizes: Sequence[int],
    aspect_ratios: Sequence[float],
    hidden: int,
    **kwargs,
) -> FasterRCNN:
    """Faster R-CNN with py-faster-rcnn's head on a single stride-16 map (sizes from the backbone)."""
    anchor_generator = AnchorGenerator(sizes=(tuple(anchor_sizes),), aspect_ratios=(tuple(aspect_ratios),))
    rpn_head = RPNHead(backbone.out_channels, anchor_generator.num_anchors_per_location()[0])
    if roi_op not in ("pool", "align"):
        raise ModelError(f"roi_op must be 'pool' (Fast R-CNN RoI max pooling) or 'align', got {roi_op!r}")
    box_head = FCBoxHead(backbone.out_channels * roi_output_size**2, hidden)
    settings = {**_PY_FASTER_RCNN_SETTINGS, **kwargs}
    model = FasterRCNN(
        backbone,
        num_classes=None,
        min_size=min_size,
        max_size=max_size,
        rpn_anchor_generator=anchor_generator,
        rpn_head=rpn_head,
        box_roi_pool=MultiScaleRoIAlign([backbone.feature_name], roi_output_size, sampling_ratio=2),
        box_head=box_head,
        box_predictor=FastRCNNPredictor(hidden, num_classes + 1),
        **settings,
    )
    if roi_op == "pool":
        # FasterRCNN's constructor only accepts MultiScaleRoIAlign; RoIHeads calls any module
        # with the same signature, so the Fast R-CNN pooling is swapped in afterwards.
        model.roi_heads.box_roi_pool = SingleMapRoIPool(backbone.feature_name, roi_output_size, 1.0 / backbone.stride)
    return model


def _finish(
    model: nn.Module, name: str, weights_path: Optional[PathLike], backbone_weights_path: Optional[PathLike],
    **load_kwargs,
) -> nn.Module:
    """Load whole-detector weights if given (``load_kwargs`` go to :func:`load_detector_weights`); say in one
    log line what was initialised how."""
    if weights_path is not None:
        load_detector_weights(model, weights_path, name, **load_kwargs)
    elif backbone_weights_path is not None:
        logger.info("%s: backbone weights from %s, heads randomly initialised", name, os.fspath(backbone_weights_path))
    else:
        logger.warning("%s: no weights_path or backbone_weights_path given, using random initialisation", name)
    return model


# ----------------------------------------------------------------------------- builders


@register_model("faster_rcnn_zf")
def faster_rcnn_zf(
    *,
    num_classes: int = 1,
    min_size: int = 600,
    max_size: int = 1000,
    weights_path: Optional[PathLike] = None,
    backbone_weights_path: Optional[PathLike] = None,
    roi_op: str = "pool",
    anchor_sizes: Sequence[int] = PY_FASTER_RCNN_ANCHOR_SIZES,
    aspect_ratios: Sequence[float] = PY_FASTER_RCNN_ASPECT_RATIOS,
    **kwargs,
) -> FasterRCNN:
    """Faster R-CNN with the ZFNet trunk (5 convs, 256 ch at stride 16), RoI pool 6x6, fc 4096.

    Args:
        num_classes: object classes (background is added).
        min_size, max_size: torchvision resize limits (py-faster-rcnn: 600 / 1000).
        weights_path: whole-detector state dict; ``backbone_weights_path``: ``ZFNetFeatures`` state dict.
        roi_op: ``"pool"`` (Fast R-CNN RoI max pooling, as the paper) or ``"align"`` (RoIAlign).
        anchor_sizes, aspect_ratios: anchors per location = len(sizes) * len(ratios) (9).
        **kwargs: any other ``torchvision FasterRCNN`` argument (e.g. ``box_score_thresh``).
    """
    _check_num_classes(num_classes)
    trunk = ZFNetFeatures()
    if backbone_weights_path is not None:
        state = load_state_dict_file(backbone_weights_path)
        _load_matching(trunk, state, backbone_weights_path, "ZFNet")
    backbone = SingleMapBackbone(trunk, ZFNetFeatures.out_channels, ZFNetFeatures.stride)
    model = _single_map_faster_rcnn(
        backbone, num_classes=num_classes, min_size=min_size, max_size=max_size, roi_output_size=6,
        roi_op=roi_op, anchor_sizes=anchor_sizes, aspect_ratios=aspect_ratios, hidden=4096, **kwargs,
    )
    return _finish(model, "faster_rcnn_zf", weights_path, backbone_weights_path)


@register_model("faster_rcnn_vgg16")
def faster_rcnn_vgg16(
    *,
    num_classes: int = 1,
    min_size: int = 600,
    max_size: int = 1000,
    weights_path: Optional[PathLike] = None,
    backbone_weights_path: Optional[PathLike] = None,
    roi_op: str = "pool",
    anchor_sizes: Sequence[int] = PY_FASTER_RCNN_ANCHOR_SIZES,
    aspect_ratios: Sequence[float] = PY_FASTER_RCNN_ASPECT_RATIOS,
    **kwargs,
) -> FasterRCNN:
    """Faster R-CNN with VGG16's 13 convs (conv5_3: 512 ch at stride 16), RoI pool 7x7, fc6/fc7 4096.

    ``backbone_weights_path``: torchvision ``vgg16`` state dict; its ``features`` initialise the trunk
    and ``classifier.0``/``classifier.3`` (fc6/fc7) the box head. Other arguments as
    :func:`faster_rcnn_zf`.
    """
    _check_num_classes(num_classes)
    vgg = torchvision.models.vgg16(weights=None)
    if backbone_weights_path is not None:
        state = load_state_dict_file(backbone_weights_path)
        _load_matching(vgg.features, _strip_prefix(state, "features."), backbone_weights_path, "VGG16 features")
    # Drop pool5: RoI pooling takes its place, leaving conv5_3 at stride 16.
    trunk = nn.Sequential(*list(vgg.features.children())[:-1])
    backbone = SingleMapBackbone(trunk, 512, 16)
    model = _single_map_faster_rcnn(
        backbone, num_classes=num_classes, min_size=min_size, max_size=max_size, roi_output_size=7,
        roi_op=roi_op, anchor_sizes=anchor_sizes, aspect_ratios=aspect_ratios, hidden=4096, **kwargs,
    )
    if backbone_weights_path is not None:
        head_state = {
            "fc6.weight": state.get("classifier.0.weight"), "fc6.bias": state.get("classifier.0.bias"),
            "fc7.weight": state.get("classifier.3.weight"), "fc7.bias": state.get("classifier.3.bias"),
        }
        if all(v is not None for v in head_state.values()):
            _load_matching(model.roi_heads.box_head, head_state, backbone_weights_path, "VGG16 fc6/fc7")
        else:
            logger.info("faster_rcnn_vgg16: %s has no classifier weights; fc6/fc7 stay random", backbone_weights_path)
    return _finish(model, "faster_rcnn_vgg16", weights_path, backbone_weights_path)


def _strip_prefix(state: Dict[str, Tensor], prefix: str) -> Dict[str, Tensor]:
    return {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}


def _resnet50_fpn(backbone_weights_path: Optional[PathLike], trainable_layers: Optional[int]) -> nn.Module:
    """torchvision's R50-FPN exactly as its builders make it, optionally from a local resnet50 file.

    With ImageNet weights BatchNorm is frozen and 3 stages train (torchvision's choice); without,
    BatchNorm is regular and all 5 stages train (torchvision's ``weights_backbone=None`` path).
    """
    pretrained = backbone_weights_path is not None
    layers = trainable_layers if trainable_layers is not None else (3 if pretrained else 5)
    norm_layer = FrozenBatchNorm2d if pretrained else nn.BatchNorm2d
    backbone = resnet_fpn_backbone(
        backbone_name="resnet50", weights=None, norm_layer=norm_layer, trainable_layers=layers
    )
    if pretrained:
        state = {k: v for k, v in load_state_dict_file(backbone_weights_path).items() if not k.startswith("fc.")}
        state = {k: v for k, v in state.items() if not k.endswith("num_batches_tracked")}
        _load_matching(backbone.body, state, backbone_weights_path, "resnet50")
    return backbone


@register_model("faster_rcnn_r50_fpn")
def faster_rcnn_r50_fpn(
    *,
    num_classes: int = 1,
    min_size: int = 800,
    max_size: int = 1333,
    weights_path: Optional[PathLike] = None,
    backbone_weights_path: Optional[PathLike] = None,
    trainable_backbone_layers: Optional[int] = None,
    **kwargs,
) -> FasterRCNN:
    """torchvision ``fasterrcnn_resnet50_fpn`` (v1) with ``num_classes + 1`` classes, nothing downloaded.

    ``backbone_weights_path``: torchvision ``resnet50`` state dict. ``**kwargs`` go to ``FasterRCNN``.
    """
    _check_num_classes(num_classes)
    backbone = _resnet50_fpn(backbone_weights_path, trainable_backbone_layers)
    model = FasterRCNN(backbone, num_classes=num_classes + 1, min_size=min_size, max_size=max_size, **kwargs)
    return _finish(model, "faster_rcnn_r50_fpn", weights_path, backbone_weights_path)


@register_model("mask_rcnn_r50_fpn")
def mask_rcnn_r50_fpn(
    *,
    num_classes: int = 1,
    min_size: int = 800,
    max_size: int = 1333,
    weights_path: Optional[PathLike] = None,
    backbone_weights_path: Optional[PathLike] = None,
    trainable_backbone_layers: Optional[int] = None,
    **kwargs,
) -> MaskRCNN:
    """torchvision ``maskrcnn_resnet50_fpn`` (v1) with ``num_classes + 1`` classes, nothing downloaded.

    With 1 class and no weights it has 43.976M parameters (the segmentation paper's Table 2: 43.97M);
    with ``backbone_weights_path`` BatchNorm is frozen (affine terms become buffers): 43.922M.
    ``backbone_weights_path``: torchvision ``resnet50`` state dict. ``**kwargs`` go to ``MaskRCNN``.
    """
    _check_num_classes(num_classes)
    backbone = _resnet50_fpn(backbone_weights_path, trainable_backbone_layers)
    model = MaskRCNN(backbone, num_classes=num_classes + 1, min_size=min_size, max_size=max_size, **kwargs)
    return _finish(model, "mask_rcnn_r50_fpn", weights_path, backbone_weights_path)
