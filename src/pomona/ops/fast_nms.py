"""Fast NMS (YOLACT, Bolya et al. 2019): box suppression as one matrix operation.

Standard NMS visits boxes in score order and lets only *kept* boxes suppress; Fast NMS lets every
higher-scoring box suppress, kept or not, so the decision for all boxes is one upper-triangular
IoU matrix and a column maximum: box j survives iff ``max_{i ranked above j} IoU(i, j) <= thr``.
It removes slightly more boxes than standard NMS (a box suppressed by an already-suppressed box
is removed too) and runs without a sequential loop.
"""

from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor
from torchvision.ops import box_iou

__all__ = ["fast_nms", "batched_fast_nms"]


def fast_nms(boxes: Tensor, scores: Tensor, iou_threshold: float, top_k: int = -1) -> Tensor:
    """Indices of the boxes Fast NMS keeps, by descending score.

    Args:
        boxes: float[N, 4] xyxy.
        scores: float[N].
        iou_threshold: a box whose IoU with any higher-scoring box exceeds this is removed.
        top_k: only the ``top_k`` highest scores take part (the rest are dropped; <= 0: all).

    Returns:
        int64[M] indices into ``boxes``, highest score first. Ties keep the input order.
    """
    if boxes.dim() != 2 or boxes.shape[-1] != 4 or scores.shape != boxes.shape[:1]:
        raise ValueError(f"boxes must be [N, 4] and scores [N], got {tuple(boxes.shape)} and {tuple(scores.shape)}")
    order = torch.argsort(scores, descending=True, stable=True)
    if top_k > 0:
        order = order[:top_k]
    if order.numel() == 0:
        return order
    iou = box_iou(boxes[order].float(), boxes[order].float()).triu_(diagonal=1)  # [i, j]: i ranked above j
    max_iou_above = iou.max(dim=0).values
    return order[max_iou_above <= iou_threshold]


def batched_fast_nms(boxes: Tensor, scores: Tensor, labels: Tensor, iou_threshold: float,
                     top_k: int = -1) -> Tuple[Tensor, Tensor]:
    """Fast NMS within each label (boxes of different labels never suppress each other).

    ``top_k`` applies per label, as YOLACT does. Returns ``(keep int64[M], labels int64[M])``,
    ``keep`` indexing the inputs, ordered by descending score over all labels.
    """
    kept = [torch.nonzero(labels == label).flatten()[fast_nms(boxes[labels == label], scores[labels == label],
                                                              iou_threshold, top_k)]
            for label in torch.unique(labels)]
    if not kept:
        return labels.new_zeros(0, dtype=torch.int64), labels.new_zeros(0, dtype=torch.int64)
    keep = torch.cat(kept)
    keep = keep[torch.argsort(scores[keep], descending=True, stable=True)]
    return keep, labels[keep]
