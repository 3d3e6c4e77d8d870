"""YOLACT's training targets and losses (Bolya et al. 2019, and its reference code's weights).

Per image, every anchor is matched to the ground-truth box of highest IoU (torchvision's
``Matcher``): IoU >= 0.5 positive, < 0.4 negative, in between ignored, and each ground truth's
best anchors positive whatever their IoU. Then, with ``P`` = positives of the whole batch:

* ``loss_cls``: softmax cross-entropy over the positives and the hardest negatives, at most
  ``negpos_ratio`` (3) negatives per positive of the image (OHEM, ranked by their background loss),
  x 1 / P;
* ``loss_box_reg``: smooth L1 on the encoded boxes (torchvision's ``BoxCoder`` with weights 10, 10,
  5, 5 = SSD's variances 0.1 / 0.2) of the positives, x 1.5 / P;
* ``loss_mask``: per positive (at most ``masks_to_train`` per image, drawn at random), the mask
  ``sigmoid(prototypes . coefficients)`` against the matched ground-truth mask downsampled to the
  prototypes' size, binary cross-entropy averaged over the ground-truth box (the crop), x 6.125 / P;
* ``loss_semantic``: per-pixel sigmoid cross-entropy of the semantic head on P3 against the union
  of each class's masks, summed over classes, averaged over pixels and images, x 1.

An image without objects gives no positives and hence, by the 3:1 ratio, no mined negatives, as in
YOLACT; it still trains the semantic head (all background). Every loss stays connected to the
graph so a batch of such images back-propagates zeros instead of failing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Mapping, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor
from torchvision.models.detection._utils import BoxCoder, Matcher
from torchvision.ops import box_iou

__all__ = ["LossConfig", "match_anchors", "ohem_cross_entropy", "box_region", "downsample_masks", "yolact_losses"]


@dataclass(frozen=True)
class LossConfig:
    """YOLACT's loss settings (its ``yolact_base`` config)."""

    positive_iou: float = 0.5
    negative_iou: float = 0.4
    negpos_ratio: int = 3
    cls_weight: float = 1.0
    box_weight: float = 1.5
    mask_weight: float = 6.125
    semantic_weight: float = 1.0
    masks_to_train: int = 100


def match_anchors(gt_boxes: Tensor, anchors: Tensor, matcher: Matcher) -> Tensor:
    """``int64[A]``: the matched ground-truth index per anchor, ``Matcher.BELOW_LOW_THRESHOLD`` (-1)
    for negatives and ``Matcher.BETWEEN_THRESHOLDS`` (-2) for ignored anchors; all -1 without ground truth."""
    if len(gt_boxes) == 0:
        return torch.full((len(anchors),), Matcher.BELOW_LOW_THRESHOLD, dtype=torch.int64, device=anchors.device)
    return matcher(box_iou(gt_boxes, anchors))


def ohem_cross_entropy(logits: Tensor, labels: Tensor, positive: Tensor, negative: Tensor,
                       negpos_ratio: int) -> Tensor:
    """Sum of the cross-entropy of the positives and of the ``negpos_ratio x positives`` negatives
    with the highest loss (hard negative mining).

    Args:
        logits: float[A, C + 1]; labels: int64[A] (0 = background); positive, negative: bool[A].
    """
    loss = F.cross_entropy(logits.float(), labels, reduction="none")
    num_neg = min(int(negpos_ratio) * int(positive.sum()), int(negative.sum()))
    hardest = loss.masked_fill(~negative, float("-inf")).topk(num_neg).values if num_neg else loss[:0]
    return loss[positive].sum() + hardest.sum()


def box_region(boxes: Tensor, size: Tuple[int, int]) -> Tensor:
    """``bool[N, H, W]``: the pixels a box (xyxy, in pixels of that grid) touches, for the crop.

    Pixel column ``x`` is inside when ``floor(x1) <= x < ceil(x2)``, so any box of positive size
    covers at least one pixel.
    """
    height, width = size
    cols = torch.arange(width, device=boxes.device, dtype=boxes.dtype)
    rows = torch.arange(height, device=boxes.device, dtype=boxes.dtype)
    x1, y1 = boxes[:, 0:1].floor(), boxes[:, 1:2].floor()
    x2, y2 = boxes[:, 2:3].ceil(), boxes[:, 3:4].ceil()
    inside_x = (cols[None] >= x1) & (cols[None] < x2)  # [N, W]
    inside_y = (rows[None] >= y1) & (rows[None] < y2)  # [N, H]
    return inside_y[:, :, None] & inside_x[:, None, :]


def downsample_masks(masks: Tensor, padded_size: Tuple[int, int], size: Tuple[int, int]) -> Tensor:
    """``uint8/bool[G, h, w]`` masks of the resized image -> ``float[G, size]`` 0/1: zero-padded
    to the network input ``padded_size``, bilinearly resized, thresholded at 0.5."""
    if len(masks) == 0:
        return masks.new_zeros((0, *size), dtype=torch.float32)
    h, w = masks.shape[-2:]
    padded = F.pad(masks.float(), (0, padded_size[1] - w, 0, padded_size[0] - h))
    return (F.interpolate(padded[None], size=size, mode="bilinear", align_corners=False)[0] > 0.5).float()


def _mask_loss(prototypes: Tensor, coefficients: Tensor, gt_masks: Tensor, gt_boxes: Tensor,
               proto_stride: float) -> Tensor:
    """Sum over instances of the BCE averaged over each ground-truth box's crop.

    prototypes [K, h, w]; coefficients [P, K]; gt_masks float[P, h, w]; gt_boxes [P, 4] input pixels.
    """
    logits = torch.einsum("khw,pk->phw", prototypes.float(), coefficients.float())
    region = box_region(gt_boxes / proto_stride, tuple(logits.shape[-2:])).float()
    bce = F.binary_cross_entropy_with_logits(logits, gt_masks, reduction="none")
    return ((bce * region).sum((1, 2)) / region.sum((1, 2)).clamp(min=1.0)).sum()


def yolact_losses(outputs, anchors: Tensor, targets: Sequence[Mapping[str, Tensor]], *, input_size: Tuple[int, int],
                  proto_stride: int, num_classes: int, box_coder: BoxCoder, matcher: Matcher,
                  cfg: LossConfig) -> Dict[str, Tensor]:
    """The four losses of a batch (see the module docstring).

    Args:
        outputs: :class:`~.network.NetworkOutputs` of the batch.
        anchors: float[A, 4] for this input size.
        targets: per image ``boxes [G, 4]``, ``labels [G]`` (1-based), ``masks uint8[G, h, w]`` in the
            resized image's pixels (the transform's output).
        input_size: padded network input (H, W).
        proto_stride: input pixels per prototype pixel (4).
    """
    cls_logits, box_deltas, coefficients, prototypes, semantic_logits = outputs
    proto_size = tuple(prototypes.shape[-2:])
    semantic_size = tuple(semantic_logits.shape[-2:])
    totals: List[Tensor] = []
    num_pos_total = 0
    for index, target in enumerate(targets):
        gt_boxes, gt_labels = target["boxes"], target["labels"]
        matched = match_anchors(gt_boxes, anchors, matcher)
        positive = matched >= 0
        labels = torch.zeros_like(matched)
        labels[positive] = gt_labels[matched[positive]]
        cls = ohem_cross_entropy(cls_logits[index], labels, positive, matched == Matcher.BELOW_LOW_THRESHOLD,
                                 cfg.negpos_ratio)
        pos_idx = torch.nonzero(positive).flatten()
        box_targets = box_coder.encode_single(gt_boxes[matched[pos_idx]], anchors[pos_idx])
        box = F.smooth_l1_loss(box_deltas[index][pos_idx].float(), box_targets, reduction="sum")
        if len(pos_idx) > cfg.masks_to_train:  # YOLACT trains at most this many masks per image
            pos_idx = pos_idx[torch.randperm(len(pos_idx), device=pos_idx.device)[: cfg.masks_to_train]]
        gt_proto = downsample_masks(target["masks"], input_size, proto_size)
        mask = _mask_loss(prototypes[index], coefficients[index][pos_idx], gt_proto[matched[pos_idx]],
                          gt_boxes[matched[pos_idx]], float(proto_stride))
        semantic = _semantic_loss(semantic_logits[index], target["masks"], gt_labels, input_size, semantic_size,
                                  num_classes)
        totals.append(torch.stack([cls, box, mask, semantic]))
        num_pos_total += int(positive.sum())
    cls, box, mask, semantic = torch.stack(totals).sum(0)
    num_pos = max(num_pos_total, 1)
    return {
        "loss_cls": cfg.cls_weight * cls / num_pos,
        "loss_box_reg": cfg.box_weight * box / num_pos,
        "loss_mask": cfg.mask_weight * mask / num_pos,
        "loss_semantic": cfg.semantic_weight * semantic / len(targets),
    }


def _semantic_loss(logits: Tensor, masks: Tensor, labels: Tensor, input_size: Tuple[int, int],
                   size: Tuple[int, int], num_classes: int) -> Tensor:
    """BCE of ``logits [C, h, w]`` against the union of each class's masks, summed over classes,
    averaged over pixels."""
    down = downsample_masks(masks, input_size, size)
    target = logits.new_zeros((num_classes, *size), dtype=torch.float32)
    for label in torch.unique(labels).tolist():
        target[label - 1] = down[labels == label].amax(0)
    bce = F.binary_cross_entropy_with_logits(logits.float(), target, reduction="none")
    return bce.sum(0).mean()
