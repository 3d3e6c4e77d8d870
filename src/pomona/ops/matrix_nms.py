"""Matrix NMS (SOLOv2, Wang et al. 2020): parallel soft suppression of duplicate masks."""

from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor

__all__ = ["matrix_nms"]


def _empty(masks: Tensor, scores: Tensor, labels: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    return (
        scores.new_zeros(0),
        labels.new_zeros(0),
        masks.new_zeros((0,) + tuple(masks.shape[-2:])),
        labels.new_zeros(0, dtype=torch.int64),
    )


def matrix_nms(
    masks: Tensor,
    labels: Tensor,
    scores: Tensor,
    *,
    kernel: str = "gaussian",
    sigma: float = 2.0,
    filter_thr: float = -1.0,
    nms_pre: int = -1,
    max_num: int = -1,
    mask_area: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """Decay every mask's score by its overlap with higher-scoring masks of the same label.

    For mask j, with IoU_ij against each higher-scoring mask i of its label and
    comp_i = max IoU of mask i with masks above *it*, the decay is
    ``min_i f(IoU_ij) / f(comp_i)`` with ``f(x) = exp(-sigma x^2)`` (gaussian) or ``1 - x`` (linear).

    Args:
        masks: bool/float[N, H, W] binary masks.
        labels: int64[N] category per mask.
        scores: float[N].
        kernel: ``"gaussian"`` or ``"linear"``.
        sigma: gaussian kernel width.
        filter_thr: drop masks whose decayed score is below this (<= 0: keep all).
        nms_pre: keep only the top ``nms_pre`` scores before NMS (<= 0: all).
        max_num: keep at most this many after NMS (<= 0: all).
        mask_area: float[N] areas of ``masks`` when already known.

    Returns:
        ``(scores float[M], labels int64[M], masks [M, H, W], keep_inds int64[M])`` sorted by
        decayed score, ``keep_inds`` indexing the inputs.
    """
    if kernel not in ("gaussian", "linear"):
        raise ValueError(f"kernel must be 'gaussian' or 'linear', got {kernel!r}")
    if not (len(masks) == len(labels) == len(scores)):
        raise ValueError(f"masks ({len(masks)}), labels ({len(labels)}) and scores ({len(scores)}) differ in length")
    if len(scores) == 0:
        return _empty(masks, scores, labels)

    flat = masks.reshape(len(masks), -1)
    area = flat.sum(1, dtype=torch.float32) if mask_area is None else mask_area.float()
    scores, order = scores.sort(descending=True)
    if nms_pre > 0:
        order, scores = order[:nms_pre], scores[:nms_pre]
    area, sorted_labels = area[order], labels[order]

    inter = _pairwise_intersections(flat, order)
    union = area[:, None] + area[None, :] - inter
    # iou[i, j] for i ranked above j only; empty-vs-empty union is 0 and counts as no overlap.
    iou = torch.where(union > 0, inter / union.clamp(min=1e-6), torch.zeros_like(inter)).triu(diagonal=1)
    same_label = (sorted_labels[:, None] == sorted_labels[None, :]).triu(diagonal=1)
    decay_iou = iou * same_label
    # Each suppressor i is itself suppressed by its own largest overlap: compensate for it.
    compensate_iou = decay_iou.max(0).values[:, None].expand_as(decay_iou)
    if kernel == "gaussian":
        decay = torch.exp(-sigma * (decay_iou**2 - compensate_iou**2))
    else:
        decay = (1 - decay_iou) / (1 - compensate_iou).clamp(min=1e-6)
    scores = scores * decay.min(0).values

    keep_inds = order
    if filter_thr > 0:
        keep = scores >= filter_thr
        if not bool(keep.any()):
            return _empty(masks, scores, labels)
        scores, keep_inds, sorted_labels = scores[keep], keep_inds[keep], sorted_labels[keep]
    scores, resort = scores.sort(descending=True)
    if max_num > 0:
        resort, scores = resort[:max_num], scores[:max_num]
    keep_inds = keep_inds[resort]
    return scores, sorted_labels[resort], masks[keep_inds], keep_inds


#: elements of one float block of :func:`_pairwise_intersections` (4 MB)
_BLOCK_ELEMENTS = 1 << 20


def _pairwise_intersections(flat: Tensor, order: Tensor) -> Tensor:
    """``float32[n, n]``: ``flat[order] @ flat[order].T`` for binary ``flat [N, P]``, accumulated
    over blocks of pixel columns, so only one small float block of the masks exists at a time
    (at 1280x720 a float copy of 120 masks at 1/4 scale is 28 MB). Sums of 0/1 products stay
    exact integers in float32 below 2^24 pixels, as in a single matmul."""
    n, pixels = len(order), flat.shape[1]
    inter = torch.zeros((n, n), dtype=torch.float32, device=flat.device)
    step = max(4096, _BLOCK_ELEMENTS // max(n, 1))
    for start in range(0, pixels, step):
        block = flat[order, start : start + step].float()
        inter.addmm_(block, block.t())
    return inter
