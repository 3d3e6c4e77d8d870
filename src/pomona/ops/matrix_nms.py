"""Matrix NMS (SOLOv2, Wang et al. 2020): parallel soft suppression of duplicate masks."""

from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor

from pomona.ops.bool_reductions import any_along, count_on, extent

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

    area = count_on(masks) if mask_area is None else mask_area.float()
    scores, order = scores.sort(descending=True)
    if nms_pre > 0:
        order, scores = order[:nms_pre], scores[:nms_pre]
    area, sorted_labels = area[order], labels[order]

    inter = _pairwise_intersections(masks, order, area)  # (its diagonal is not used below)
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


def _overlap_clusters(masks: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Bounding boxes ``(y0, y1, x0, x1)`` of ``masks [n, H, W]`` and a cluster label per mask:
    masks whose boxes overlap, directly or through others, share a label (label propagation on
    the box-overlap graph); an empty mask is a cluster of its own."""
    rows, cols = any_along(masks, 2), any_along(masks, 1)
    y0, y1 = extent(rows)
    x0, x1 = extent(cols)
    present = y1 >= 0
    adjacent = ((y0[:, None] <= y1[None, :]) & (y0[None, :] <= y1[:, None]) & (x0[:, None] <= x1[None, :])
                & (x0[None, :] <= x1[:, None]) & present[:, None] & present[None, :])
    adjacent |= torch.eye(len(masks), dtype=torch.bool, device=masks.device)
    label = torch.arange(len(masks), device=masks.device)
    while True:  # converges in as many rounds as the longest chain of overlaps
        new = torch.where(adjacent, label[None, :], len(masks)).amin(1)
        if torch.equal(new, label):
            return y0, y1, x0, x1, label
        label = new


def _pairwise_intersections(masks: Tensor, order: Tensor, area: Optional[Tensor] = None) -> Tensor:
    """``float32[n, n]``: ``flat @ flat.T`` for the binary masks ``masks[order]`` (``[N, H, W]``)
    flattened, computed only where it can be non-zero: per cluster of masks whose bounding boxes
    overlap (:func:`_overlap_clusters`), over the cluster's box, a band of rows at a time (one
    small float block of the masks exists at a time; a float copy of 120 masks at 1/4 scale of
    1280x720 would be 28 MB). Duplicates of one fruit form a cluster, separate fruit do not, so
    this is a fraction of the full product; masks spread over the whole frame make it the full
    product. Exact: integer counts in float32 below 2^24 pixels, as in a single matmul.
    ``area``: the ranked masks' pixel counts when the caller has them (the diagonal), else counted."""
    if masks.dim() == 2:
        masks = masks[:, None, :]
    ranked = masks[order]
    n = len(ranked)
    inter = torch.zeros((n, n), dtype=torch.float32, device=masks.device)
    if n == 0:
        return inter
    y0, y1, x0, x1, label = _overlap_clusters(ranked)
    inter[torch.arange(n), torch.arange(n)] = count_on(ranked) if area is None else area.float()
    sizes = torch.bincount(label, minlength=n)
    for root in (sizes > 1).nonzero().flatten().tolist():
        members = (label == root).nonzero().flatten()
        top, bottom = int(y0[members].min()), int(y1[members].max()) + 1
        left, right = int(x0[members].min()), int(x1[members].max()) + 1
        band = max(1, _BLOCK_ELEMENTS // max(len(members) * (right - left), 1))
        block_inter = torch.zeros((len(members), len(members)), dtype=torch.float32, device=masks.device)
        crop = ranked[members]
        for start in range(top, bottom, band):
            block = crop[:, start : min(start + band, bottom), left:right].reshape(len(members), -1).float()
            block_inter.addmm_(block, block.t())
        inter[members[:, None], members[None, :]] = block_inter
    return inter
