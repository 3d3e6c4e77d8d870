"""SOLOv2 losses: Dice on the masks of positive cells, focal loss over all cells."""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor
from torchvision.ops import sigmoid_focal_loss

from pomona.models.solov2.targets import LevelTargets, mask_targets

__all__ = ["dice_loss", "solov2_losses", "dynamic_masks", "PRIOR_TERMS", "prior_monomials", "cell_centres"]

#: Terms of the position prior: (1, dx, dy, dx^2, dy^2, dx dy) in grid cells from the cell centre.
PRIOR_TERMS = 6


def dice_loss(mask_logits: Tensor, targets: Tensor, eps: float = 1e-3) -> Tensor:
    """``1 - 2 sum(p t) / (sum(p^2) + sum(t^2))`` per mask, p = sigmoid(logits).

    Shapes: ``[N, H, W], [N, H, W] -> [N]``.
    """
    probs = mask_logits.sigmoid().flatten(1)
    targets = targets.flatten(1)
    inter = (probs * targets).sum(1)
    denom = (probs * probs).sum(1) + eps + (targets * targets).sum(1) + eps
    return 1 - 2 * inter / denom


def prior_monomials(height: int, width: int, device=None, dtype=torch.float32) -> Tensor:
    """``[6, h * w]``: (1, u, v, u^2, v^2, u v) at the pixel centres of an ``h x w`` mask-feature map,
    with ``u, v`` in [0, 1] across the padded input (the span the grids divide)."""
    u = (torch.arange(width, device=device, dtype=dtype) + 0.5) / width
    v = (torch.arange(height, device=device, dtype=dtype) + 0.5) / height
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    uu, vv = uu.reshape(-1), vv.reshape(-1)
    return torch.stack([torch.ones_like(uu), uu, vv, uu * uu, vv * vv, uu * vv])


def cell_centres(grid: int, device=None) -> Tensor:
    """``float[S*S, 3]``: (column + 0.5, row + 0.5, S) of every cell of an S x S grid, row-major."""
    idx = torch.arange(grid * grid, device=device)
    return torch.stack([(idx % grid).float() + 0.5, (idx // grid).float() + 0.5,
                        torch.full((grid * grid,), float(grid), device=device)], 1)


def _prior_to_monomials(coef: Tensor, centres: Tensor) -> Tensor:
    """Coefficients ``a [N, 6]`` of (1, dx, dy, dx^2, dy^2, dx dy), with ``dx = S u - cx`` (grid cells),
    re-expressed over the monomials of :func:`prior_monomials`: ``[N, 6]``."""
    a0, a1, a2, a3, a4, a5 = coef.unbind(1)
    cx, cy, s = centres[:, 0], centres[:, 1], centres[:, 2]
    return torch.stack([
        a0 - a1 * cx - a2 * cy + a3 * cx * cx + a4 * cy * cy + a5 * cx * cy,
        s * (a1 - 2 * a3 * cx - a5 * cy),
        s * (a2 - 2 * a4 * cy - a5 * cx),
        s * s * a3,
        s * s * a4,
        s * s * a5,
    ], 1)


def dynamic_masks(kernels: Tensor, mask_feats: Tensor, centres: Optional[Tensor] = None) -> Tensor:
    """Mask logits from dynamic 1x1 kernels: ``[N, E] x [E, H, W] -> [N, H, W]`` (one matmul).

    With the position prior the kernels are ``[N, E + 6]``: their last 6 entries weigh a quadratic
    in the offset (in grid cells) from the centre of the cell that predicted them, ``centres``
    ``[N, 3]`` = (cx, cy, S) from :func:`cell_centres` -- a per-instance ellipse-shaped logit that
    lets a mask be local from the first iterations (round fruit), which the features then refine.
    """
    channels, height, width = mask_feats.shape
    feats = mask_feats.reshape(channels, height * width)
    extra = kernels.shape[1] - channels
    if extra == 0:
        return (kernels @ feats).reshape(-1, height, width)
    if extra != PRIOR_TERMS or centres is None:
        raise ValueError(f"kernels have {kernels.shape[1]} entries for {channels} mask features"
                         + ("" if extra == PRIOR_TERMS else f" (the position prior needs exactly +{PRIOR_TERMS})")
                         + ("; the position prior needs the cell centres" if centres is None else ""))
    coef = _prior_to_monomials(kernels[:, channels:].float(), centres.float()).to(feats.dtype)
    basis = prior_monomials(height, width, feats.device, feats.dtype)
    return (kernels[:, :channels] @ feats + coef @ basis).reshape(-1, height, width)


def solov2_losses(
    cate_logits: Sequence[Tensor],
    kernels: Sequence[Tensor],
    mask_feats: Tensor,
    level_targets: Sequence[LevelTargets],
    targets: Sequence[dict],
    input_size: tuple,
    *,
    num_classes: int,
    dice_weight: float = 3.0,
    focal_weight: float = 1.0,
    focal_alpha: float = 0.25,
    focal_gamma: float = 2.0,
) -> Dict[str, Tensor]:
    """``loss_ins`` (Dice, mean over positives, x3) and ``loss_cate`` (focal / (positives + 1)).

    Args:
        cate_logits: per level [B, C, S, S].
        kernels: per level [B, E, S, S] ([B, E + 6, S, S] with the position prior).
        mask_feats: [B, E, H/4, W/4].
        level_targets: from :func:`~pomona.models.solov2.targets.build_targets`.
        targets: the (resized) per-image targets whose ``masks`` the cells index.
        input_size: (H, W) of the padded batch.
    """
    feat_size = tuple(mask_feats.shape[-2:])
    img_mask_targets = [mask_targets(t["masks"], input_size, feat_size) for t in targets]
    pred_masks: List[Tensor] = []
    true_masks: List[Tensor] = []
    for lvl_kernels, lvl_targets in zip(kernels, level_targets):
        centres = cell_centres(lvl_kernels.shape[-1], lvl_kernels.device)
        lvl_kernels = lvl_kernels.flatten(2).transpose(1, 2)  # [B, S*S, E (+ prior terms)]
        for img, (img_kernels, img_index) in enumerate(zip(lvl_kernels, lvl_targets.instance_index)):
            positive = img_index >= 0
            if not bool(positive.any()):
                continue
            pred_masks.append(dynamic_masks(img_kernels[positive], mask_feats[img], centres[positive]))
            true_masks.append(img_mask_targets[img][img_index[positive]])
    num_pos = sum(len(m) for m in pred_masks)
    if num_pos > 0:
        loss_ins = dice_loss(torch.cat(pred_masks), torch.cat(true_masks)).mean() * dice_weight
    else:
        # Keeps every parameter in the graph (DDP) while contributing nothing.
        loss_ins = mask_feats.sum() * 0.0 + sum(k.sum() for k in kernels) * 0.0

    flat_logits = torch.cat([lvl.permute(0, 2, 3, 1).reshape(-1, num_classes) for lvl in cate_logits])
    flat_labels = torch.cat([lvl.labels.reshape(-1) for lvl in level_targets])
    one_hot = F.one_hot(flat_labels, num_classes + 1)[:, :num_classes].to(flat_logits.dtype)
    loss_cate = sigmoid_focal_loss(flat_logits, one_hot, alpha=focal_alpha, gamma=focal_gamma, reduction="sum")
    loss_cate = loss_cate / (num_pos + 1) * focal_weight
    return {"loss_ins": loss_ins, "loss_cate": loss_cate}
