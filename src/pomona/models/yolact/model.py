"""YOLACT composed of injected parts, following torchvision's detection contract."""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, List, Mapping, Optional, Sequence, Union

import torch.nn as nn
from torch import Tensor
from torchvision.models.detection._utils import BoxCoder, Matcher
from torchvision.models.detection.transform import GeneralizedRCNNTransform

from pomona.errors import ModelError
from pomona.models.backbones import Backbone
from pomona.models.input_size import check_images_fit
from pomona.models.yolact.anchors import DEFAULT_ASPECT_RATIOS, YOLACTAnchors
from pomona.models.yolact.losses import LossConfig, yolact_losses
from pomona.models.yolact.network import ProtoNet, YOLACTHead, YOLACTNeck, YOLACTNetwork
from pomona.models.yolact.postprocess import PostprocessConfig, as_postprocess_config, predict_batch

__all__ = ["YOLACT", "build_yolact", "BOX_CODER_WEIGHTS"]

#: SSD's variances (0.1 for centres, 0.2 for sizes) as torchvision BoxCoder weights.
BOX_CODER_WEIGHTS = (10.0, 10.0, 5.0, 5.0)


class YOLACT(nn.Module):
    """YOLACT (Bolya et al. 2019): one-stage instance segmentation by prototype masks and per-anchor
    coefficients.

    Args:
        network: :class:`~.network.YOLACTNetwork` (backbone, FPN P3-P7, head, protonet, semantic head).
        transform: normalise / resize / pad (torchvision's ``GeneralizedRCNNTransform``).
        anchor_sizes: one per level (None: 3 x stride = YOLACT's 24 ... 384 on P3-P7).
        aspect_ratios: h / w of the anchors at each location (1, 1/2, 2).
        test_cfg: a :class:`~.postprocess.PostprocessConfig` or a mapping of its fields.
        **loss_options: :class:`~.losses.LossConfig` fields (IoU thresholds, OHEM ratio, weights,
            ``masks_to_train``).

    ``forward(images: list[Tensor[3, H, W]] in 0..1, targets=None)``: losses ``loss_cls``,
    ``loss_box_reg``, ``loss_mask``, ``loss_semantic`` in training, else one dict per image
    (boxes, labels 1-based, scores, masks float32[N, 1, H, W]) at the original image size.
    """

    def __init__(self, network: YOLACTNetwork, transform: GeneralizedRCNNTransform, *,
                 anchor_sizes: Optional[Sequence[float]] = None,
                 aspect_ratios: Sequence[float] = DEFAULT_ASPECT_RATIOS,
                 test_cfg: Union[None, PostprocessConfig, Mapping[str, Any]] = None, **loss_options: Any):
        super().__init__()
        self.network = network
        self.transform = transform
        self.anchors = YOLACTAnchors([spec.stride for spec in network.neck.output_shape().values()], anchor_sizes,
                                     aspect_ratios)
        if self.anchors.num_anchors != network.head.num_anchors:
            raise ModelError(f"{self.anchors.num_anchors} anchors per location but the head predicts "
                             f"{network.head.num_anchors}")
        fields = {f.name for f in dataclasses.fields(LossConfig)}
        unknown = sorted(set(loss_options) - fields)
        if unknown:
            raise ModelError(f"unknown YOLACT options {unknown}; loss options: {', '.join(sorted(fields))}")
        self.loss_cfg = LossConfig(**loss_options)
        if not 0 <= self.loss_cfg.negative_iou <= self.loss_cfg.positive_iou <= 1:
            raise ModelError(f"need 0 <= negative_iou <= positive_iou <= 1, got {self.loss_cfg.negative_iou} and "
                             f"{self.loss_cfg.positive_iou}")
        self.test_cfg = as_postprocess_config(test_cfg)
        self.box_coder = BoxCoder(BOX_CODER_WEIGHTS)
        self.matcher = Matcher(self.loss_cfg.positive_iou, self.loss_cfg.negative_iou, allow_low_quality_matches=True)

    @property
    def num_classes(self) -> int:
        return self.network.head.num_classes

    def anchors_for(self, input_size, device=None) -> Tensor:
        """float32[A, 4] anchors (input pixels) of a padded input size (H, W)."""
        return self.anchors(self.network.neck.grid_sizes(tuple(input_size)), device)

    def forward(self, images: List[Tensor], targets: Optional[List[Dict[str, Tensor]]] = None):
        self._check_inputs(images, targets)
        original_sizes = [tuple(int(v) for v in img.shape[-2:]) for img in images]
        image_list, targets = self.transform(images, targets)
        input_size = tuple(image_list.tensors.shape[-2:])
        outputs = self.network(image_list.tensors)
        anchors = self.anchors_for(input_size, image_list.tensors.device)
        if self.training:
            return yolact_losses(outputs, anchors, targets, input_size=input_size,
                                 proto_stride=self.network.proto_stride, num_classes=self.num_classes,
                                 box_coder=self.box_coder, matcher=self.matcher, cfg=self.loss_cfg)
        return predict_batch(outputs.cls_logits, outputs.box_deltas, outputs.coefficients, outputs.prototypes,
                             anchors, box_coder=self.box_coder, proto_stride=self.network.proto_stride,
                             image_sizes=image_list.image_sizes, original_sizes=original_sizes, cfg=self.test_cfg)

    def _check_inputs(self, images, targets) -> None:
        if not isinstance(images, (list, tuple)) or not images:
            raise ModelError("YOLACT expects a non-empty list of image tensors [3, H, W]")
        for img in images:
            if not isinstance(img, Tensor) or img.dim() != 3 or img.shape[0] != 3:
                raise ModelError(f"YOLACT expects image tensors [3, H, W], got {getattr(img, 'shape', type(img))}")
        from pomona.models.input_size import check_images_fit

        check_images_fit(images, self.transform, training=self.training)
        if self.training:
            if targets is None or len(targets) != len(images):
                raise ModelError("training YOLACT needs one target dict per image")
            for target in targets:
                missing = {"boxes", "labels", "masks"} - set(target)
                if missing:
                    raise ModelError(f"YOLACT targets need boxes, labels and masks; missing {sorted(missing)}")
                labels = target["labels"]
                if len(labels) and (int(labels.min()) < 1 or int(labels.max()) > self.num_classes):
                    raise ModelError(f"target labels must be 1..{self.num_classes} (1-based), got "
                                     f"{sorted(set(labels.tolist()))}")


def build_yolact(
    backbone: Backbone,
    *,
    num_classes: int = 1,
    fpn_channels: int = 256,
    head_channels: int = 256,
    head_convs: int = 1,
    num_prototypes: int = 32,
    proto_channels: int = 256,
    aspect_ratios: Sequence[float] = DEFAULT_ASPECT_RATIOS,
    min_size=550,
    max_size: int = 550,
    image_mean: Optional[Sequence[float]] = None,
    image_std: Optional[Sequence[float]] = None,
    **kwargs: Any,
) -> YOLACT:
    """Compose YOLACT around ``backbone``; every channel and stride comes from its contract.

    Args:
        backbone: C3-C5 (its last three levels) feed the FPN.
        num_classes: object classes (the classifier adds background).
        fpn_channels, head_channels, head_convs: FPN width, the shared head's conv width and count (256, 1).
        num_prototypes, proto_channels: K prototypes (32) and the protonet's width (256).
        aspect_ratios: anchors per location (1, 1/2, 2).
        min_size, max_size: resize (shorter side, cap on the longer side; YOLACT: 550 px). The
            aspect ratio is kept, unlike YOLACT's 550 x 550 stretch, so ``--input-size`` means what it
            means for every pomona model.
        image_mean, image_std: override the backbone's normalisation.
        **kwargs: :class:`YOLACT` options (``anchor_sizes``, ``test_cfg``, loss options).
    """
    if not isinstance(num_classes, int) or isinstance(num_classes, bool) or num_classes < 1:
        raise ModelError(f"num_classes counts object classes and must be an int >= 1, got {num_classes!r}")
    neck = YOLACTNeck(backbone.output_shape(), fpn_channels)
    head = YOLACTHead(fpn_channels, num_classes, len(aspect_ratios), num_prototypes, head_channels, head_convs)
    protonet = ProtoNet(fpn_channels, proto_channels, num_prototypes)
    semantic_head = nn.Conv2d(fpn_channels, num_classes, 1)
    transform = GeneralizedRCNNTransform(
        min_size, max_size,
        list(image_mean if image_mean is not None else backbone.pixel_mean),
        list(image_std if image_std is not None else backbone.pixel_std),
        size_divisible=backbone.size_divisibility,
    )
    network = YOLACTNetwork(backbone, neck, head, protonet, semantic_head)
    return YOLACT(network, transform, aspect_ratios=aspect_ratios, **kwargs)
