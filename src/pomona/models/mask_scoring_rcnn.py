"""Mask Scoring R-CNN (Huang et al. 2019): torchvision's Mask R-CNN plus a MaskIoU head.

The MaskIoU head regresses, for each mask the model predicts, the IoU of that mask with its
ground truth, so the detection score can say how good the *mask* is, not only the box's class:

* input: the RoI's 14x14 mask features (the RoIAlign output the mask head reads) concatenated with
  the predicted mask probabilities of its class, max-pooled from 28x28 to 14x14 (257 channels);
* 4 3x3 convs (256 channels, the last with stride 2) -> fc 1024 -> fc 1024 -> one IoU per class
  (mmdetection's ``MaskIoUHead``, whose 16.26M parameters give the segmentation paper's 60.23M);
* training target (:func:`mask_iou_targets`): the IoU of the binarised predicted mask (probability
  > 0.5) with the ground-truth mask in the RoI (its 28x28 projection, binarised at 0.5), no
  gradient; loss 0.5 x mean squared error over the positive RoIs whose target is above 0
  (mmdetection's choice). The reference implementations divide the ground truth's in-RoI area by
  the fraction of its full area inside the RoI, so a RoI that cuts the object scores lower; here
  the IoU is the one inside the RoI, the only part of the object the RoI's 28x28 mask can cover;
* test time: the IoU of each detection's mask for its predicted class, clamped to [0, 1],
  multiplies its classification score (the ``scores`` returned), and detections are sorted by it.

Registered builders: ``mask_scoring_rcnn_r50_fpn`` (torchvision's Mask R-CNN R50-FPN v1 with
background + ``num_classes`` classes, 60.235M parameters with one class; Table 2: 60.23M) and
``mask_scoring_rcnn_tiny`` (tests). Weights as in :mod:`pomona.models.rcnn`: nothing is downloaded.
"""

from __future__ import annotations

import os
from typing import Dict, List, Optional, Sequence, Tuple, Union

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor
from torchvision.models.detection import MaskRCNN
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.backbone_utils import BackboneWithFPN
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor
from torchvision.models.detection.roi_heads import (RoIHeads, fastrcnn_loss, maskrcnn_loss,
                                                    project_masks_on_boxes)
from torchvision.models.detection.rpn import RPNHead

from pomona.errors import ModelError
from pomona.models.backbones import build_backbone
from pomona.models.rcnn import _check_num_classes, _resnet50_fpn
from pomona.models.rcnn import _finish as _finish_detector
from pomona.models.registry import register_model

__all__ = ["MaskIoUHead", "MaskScoringRoIHeads", "mask_iou_targets", "add_mask_scoring",
           "mask_scoring_rcnn_r50_fpn", "mask_scoring_rcnn_tiny"]

PathLike = Union[str, "os.PathLike[str]"]

_CLASS_DEPENDENT_PREFIXES = ("roi_heads.box_predictor.", "roi_heads.mask_predictor.mask_fcn_logits.",
                             "roi_heads.mask_iou_head.fc_out.")


class MaskIoUHead(nn.Module):
    """Predicts the IoU of each RoI's mask with its ground truth, one value per object class.

    Args:
        in_channels: channels of the mask RoI features (256).
        num_classes: object classes (no background).
        conv_channels, num_convs: 3x3 conv tower (256, 4; the last conv has stride 2).
        fc_channels, num_fcs: fully connected layers after it (1024, 2).
        roi_size: side of the mask RoI features (14); the predicted masks are twice that.

    ``forward(features [K, in_channels, s, s], mask_probs [K, 2s, 2s]) -> [K, num_classes]``.
    """

    def __init__(self, in_channels: int = 256, num_classes: int = 1, conv_channels: int = 256, num_convs: int = 4,
                 fc_channels: int = 1024, num_fcs: int = 2, roi_size: int = 14):
        super().__init__()
        layers: List[nn.Module] = []
        for index in range(num_convs):
            stride = 2 if index == num_convs - 1 else 1
            layers += [nn.Conv2d(in_channels + 1 if index == 0 else conv_channels, conv_channels, 3, stride, 1),
                       nn.ReLU(inplace=True)]
        self.convs = nn.Sequential(*layers)
        pooled = roi_size // 2 if num_convs else roi_size
        fcs: List[nn.Module] = []
        for index in range(num_fcs):
            fcs += [nn.Linear(conv_channels * pooled**2 if index == 0 else fc_channels, fc_channels),
                    nn.ReLU(inplace=True)]
        self.fcs = nn.Sequential(*fcs)
        self.fc_out = nn.Linear(fc_channels if num_fcs else conv_channels * pooled**2, num_classes)
        for module in self.convs:
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
                nn.init.zeros_(module.bias)
        for module in self.fcs:
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                nn.init.zeros_(module.bias)
        nn.init.normal_(self.fc_out.weight, std=0.01)
        nn.init.zeros_(self.fc_out.bias)

    def forward(self, features: Tensor, mask_probs: Tensor) -> Tensor:
        pooled = F.max_pool2d(mask_probs[:, None].to(features.dtype), kernel_size=2, stride=2)
        x = self.convs(torch.cat([features, pooled], dim=1))
        return self.fc_out(self.fcs(x.flatten(1)))


def mask_iou_targets(mask_probs: Tensor, gt_masks: Tensor, threshold: float = 0.5) -> Tensor:
    """IoU of ``mask_probs > threshold`` with ``gt_masks >= 0.5``, per RoI: [K, M, M] x [K, M, M] -> [K].

    Both masks empty gives 0 (nothing predicted, nothing to find: no IoU to learn).
    """
    pred = mask_probs > threshold
    gt = gt_masks >= 0.5
    inter = (pred & gt).flatten(1).sum(1).float()
    union = (pred | gt).flatten(1).sum(1).float()
    return inter / union.clamp(min=1.0)


class MaskScoringRoIHeads(RoIHeads):
    """torchvision's ``RoIHeads`` (box and mask branches unchanged) with a :class:`MaskIoUHead`.

    Build it from a Mask R-CNN's heads with :meth:`from_roi_heads`. Training adds ``loss_mask_iou``
    to torchvision's losses; evaluation returns torchvision's per-image dicts with ``masks``
    (probabilities [N, 1, 28, 28] before pasting) and ``scores`` = class score x predicted mask IoU.
    """

    def __init__(self, *args, mask_iou_head: MaskIoUHead, mask_iou_weight: float = 0.5, **kwargs):
        super().__init__(*args, **kwargs)
        if self.mask_roi_pool is None or self.mask_head is None or self.mask_predictor is None:
            raise ModelError("Mask Scoring R-CNN needs the mask branch of a Mask R-CNN")
        self.mask_iou_head = mask_iou_head
        self.mask_iou_weight = float(mask_iou_weight)

    @classmethod
    def from_roi_heads(cls, heads: RoIHeads, mask_iou_head: MaskIoUHead, mask_iou_weight: float = 0.5
                       ) -> "MaskScoringRoIHeads":
        """The same parts and settings as ``heads`` (a Mask R-CNN's), plus the MaskIoU head."""
        return cls(
            heads.box_roi_pool, heads.box_head, heads.box_predictor,
            heads.proposal_matcher.high_threshold, heads.proposal_matcher.low_threshold,
            heads.fg_bg_sampler.batch_size_per_image, heads.fg_bg_sampler.positive_fraction,
            heads.box_coder.weights, heads.score_thresh, heads.nms_thresh, heads.detections_per_img,
            mask_roi_pool=heads.mask_roi_pool, mask_head=heads.mask_head, mask_predictor=heads.mask_predictor,
            mask_iou_head=mask_iou_head, mask_iou_weight=mask_iou_weight,
        )

    def _masks(self, features: Dict[str, Tensor], boxes: List[Tensor], image_shapes) -> Tuple[Tensor, Tensor]:
        """(mask RoI features [K, C, 14, 14], mask logits [K, classes + 1, 28, 28]) of ``boxes``."""
        mask_features = self.mask_roi_pool(features, boxes, image_shapes)
        return mask_features, self.mask_predictor(self.mask_head(mask_features))

    def forward(self, features: Dict[str, Tensor], proposals: List[Tensor], image_shapes: List[Tuple[int, int]],
                targets: Optional[List[Dict[str, Tensor]]] = None):
        if self.training:
            return self._forward_train(features, proposals, image_shapes, targets)
        box_features = self.box_head(self.box_roi_pool(features, proposals, image_shapes))
        class_logits, box_regression = self.box_predictor(box_features)
        boxes, scores, labels = self.postprocess_detections(class_logits, box_regression, proposals, image_shapes)
        mask_features, mask_logits = self._masks(features, boxes, image_shapes)
        all_labels = torch.cat(labels)
        rows = torch.arange(len(all_labels), device=all_labels.device)
        mask_probs = mask_logits[rows, all_labels].sigmoid()  # torchvision's maskrcnn_inference
        mask_iou = self.mask_iou_head(mask_features, mask_probs)[rows, all_labels - 1].float().clamp(0.0, 1.0)
        result = []
        for image_boxes, image_scores, image_labels, probs, iou in zip(
                boxes, scores, labels, mask_probs.split([len(b) for b in boxes]), mask_iou.split([len(b) for b in boxes])):
            rescored = image_scores * iou
            order = torch.argsort(rescored, descending=True)
            result.append({"boxes": image_boxes[order], "labels": image_labels[order], "scores": rescored[order],
                           "masks": probs[order][:, None]})
        return result, {}

    def _forward_train(self, features, proposals, image_shapes, targets):
        if targets is None or any("masks" not in t for t in targets):
            raise ModelError("training Mask Scoring R-CNN needs targets with boxes, labels and masks")
        proposals, matched_idxs, labels, regression_targets = self.select_training_samples(proposals, targets)
        box_features = self.box_head(self.box_roi_pool(features, proposals, image_shapes))
        class_logits, box_regression = self.box_predictor(box_features)
        loss_classifier, loss_box_reg = fastrcnn_loss(class_logits, box_regression, labels, regression_targets)
        positive = [torch.where(image_labels > 0)[0] for image_labels in labels]
        mask_proposals = [p[pos] for p, pos in zip(proposals, positive)]
        pos_matched_idxs = [m[pos] for m, pos in zip(matched_idxs, positive)]
        mask_features, mask_logits = self._masks(features, mask_proposals, image_shapes)
        gt_masks = [t["masks"] for t in targets]
        gt_labels = [t["labels"] for t in targets]
        losses = {"loss_classifier": loss_classifier, "loss_box_reg": loss_box_reg,
                  "loss_mask": maskrcnn_loss(mask_logits, mask_proposals, gt_masks, gt_labels, pos_matched_idxs)}
        losses["loss_mask_iou"] = self._mask_iou_loss(mask_features, mask_logits, mask_proposals, gt_masks, gt_labels,
                                                      pos_matched_idxs)
        return [], losses

    def _mask_iou_loss(self, mask_features: Tensor, mask_logits: Tensor, mask_proposals: List[Tensor],
                       gt_masks: List[Tensor], gt_labels: List[Tensor], matched_idxs: List[Tensor]) -> Tensor:
        """0.5 x MSE between the predicted and the true IoU of each positive RoI's mask (target > 0)."""
        size = mask_logits.shape[-1]
        roi_labels = torch.cat([lab[idx] for lab, idx in zip(gt_labels, matched_idxs)])
        rows = torch.arange(len(roi_labels), device=roi_labels.device)
        mask_probs = mask_logits[rows, roi_labels].sigmoid()
        predicted = self.mask_iou_head(mask_features, mask_probs)[rows, roi_labels - 1].float()
        with torch.no_grad():
            gt_crops = torch.cat([project_masks_on_boxes(m, p, i, size)
                                  for m, p, i in zip(gt_masks, mask_proposals, matched_idxs)])
            target = mask_iou_targets(mask_probs.float(), gt_crops)
            valid = (target > 0).float()
        squared = (predicted - target) ** 2 * valid
        return self.mask_iou_weight * squared.sum() / valid.sum().clamp(min=1.0)


def add_mask_scoring(model: MaskRCNN, *, mask_iou_weight: float = 0.5, **head_options) -> MaskRCNN:
    """Replace a torchvision Mask R-CNN's ``roi_heads`` by :class:`MaskScoringRoIHeads` (in place).

    The MaskIoU head's input width and RoI size are read off the mask branch; ``head_options``
    go to :class:`MaskIoUHead` (``conv_channels``, ``fc_channels``, ...). Returns ``model``.
    """
    heads = model.roi_heads
    num_classes = heads.mask_predictor.mask_fcn_logits.out_channels - 1  # torchvision counts background
    in_channels = heads.mask_head[0][0].in_channels
    roi_size = heads.mask_roi_pool.output_size[0]
    iou_head = MaskIoUHead(in_channels, num_classes, roi_size=roi_size, **head_options)
    model.roi_heads = MaskScoringRoIHeads.from_roi_heads(heads, iou_head, mask_iou_weight)
    return model


def _finish(model: MaskRCNN, name: str, weights_path: Optional[PathLike], backbone_weights_path: Optional[PathLike]
            ) -> MaskRCNN:
    return _finish_detector(model, name, weights_path, backbone_weights_path,
                            class_dependent=_CLASS_DEPENDENT_PREFIXES)


@register_model("mask_scoring_rcnn_r50_fpn")
def mask_scoring_rcnn_r50_fpn(
    *,
    num_classes: int = 1,
    min_size: int = 800,
    max_size: int = 1333,
    weights_path: Optional[PathLike] = None,
    backbone_weights_path: Optional[PathLike] = None,
    trainable_backbone_layers: Optional[int] = None,
    mask_iou_weight: float = 0.5,
    **kwargs,
) -> MaskRCNN:
    """torchvision's ``maskrcnn_resnet50_fpn`` (v1, ``num_classes + 1`` classes) + the MaskIoU head.

    60.235M parameters with one class and no weights (Mask R-CNN 43.976M + MaskIoU head 16.259M;
    Table 2: 60.23M, whose Mask R-CNN part counts mmdetection's class-agnostic layout, 4.4k fewer).
    ``weights_path``: a whole-model state dict; ``backbone_weights_path``: torchvision ``resnet50``
    state dict (BatchNorm then frozen, as for :func:`pomona.models.rcnn.mask_rcnn_r50_fpn`).
    ``**kwargs`` go to torchvision's ``MaskRCNN`` (e.g. ``box_score_thresh``).
    """
    _check_num_classes(num_classes)
    backbone = _resnet50_fpn(backbone_weights_path, trainable_backbone_layers)
    model = MaskRCNN(backbone, num_classes=num_classes + 1, min_size=min_size, max_size=max_size, **kwargs)
    add_mask_scoring(model, mask_iou_weight=mask_iou_weight)
    return _finish(model, "mask_scoring_rcnn_r50_fpn", weights_path, backbone_weights_path)


@register_model("mask_scoring_rcnn_tiny")
def mask_scoring_rcnn_tiny(
    *,
    num_classes: int = 1,
    min_size: int = 128,
    max_size: int = 128,
    weights_path: Optional[PathLike] = None,
    anchor_sizes: Sequence[int] = (16, 32, 64, 128, 256),
    **kwargs,
) -> MaskRCNN:
    """For tests and smoke runs only: the same architecture on the tiny trunk with 32-channel FPN,
    RPN, mask head and MaskIoU convs, 128-wide fc layers and a 128 px input (0.82M params)."""
    _check_num_classes(num_classes)
    trunk = build_backbone("tiny_convnet")
    channels = [spec.channels for spec in trunk.output_shape().values()]
    backbone = BackboneWithFPN(trunk.body, {"1": "0", "2": "1", "3": "2", "4": "3"}, channels, 32)
    anchors = AnchorGenerator(tuple((s,) for s in anchor_sizes), ((0.5, 1.0, 2.0),) * len(anchor_sizes))
    defaults = dict(rpn_pre_nms_top_n_train=300, rpn_post_nms_top_n_train=150, rpn_pre_nms_top_n_test=300,
                    rpn_post_nms_top_n_test=100, box_batch_size_per_image=64)
    model = MaskRCNN(
        backbone, num_classes=None, min_size=min_size, max_size=max_size, rpn_anchor_generator=anchors,
        rpn_head=RPNHead(32, anchors.num_anchors_per_location()[0]),
        box_head=TwoMLPHead(32 * 7 * 7, 128), box_predictor=FastRCNNPredictor(128, num_classes + 1),
        mask_head=MaskRCNNHeads(32, (32, 32, 32, 32), 1), mask_predictor=MaskRCNNPredictor(32, 32, num_classes + 1),
        **{**defaults, **kwargs},
    )
    add_mask_scoring(model, conv_channels=32, fc_channels=128)
    return _finish(model, "mask_scoring_rcnn_tiny", weights_path, None)
