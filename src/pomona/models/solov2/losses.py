"""SOLOv2 losses: Dice on the masks of positive cells, focal loss over all cells."""

from __future__ import annotations

from typing import Dict, List, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor
from torchvision.ops import sigmoid_focal_loss

from pomona.models.solov2.targets import LevelTargets, mask_targets

__all__ = ["dice_loss", "solov2_losses", "dynamic_masks"]


def dice_loss(mask_logits: Tensor, targets: Tensor, eps: float = 1e-3) -> Tensor:
    """``1 - 2 sum(p t) / (sum(p^2) + sum(t^2))`` per mask, p = sigmoid(logits).

    Shapes: ``[N, H, W], [N, H, W] -> [N]``.
    """
    probs = mask_logits.sigmoid().flatten(1)
    targets = targets.flatten(1)
    inter = (probs * targets).sum(1)
    denom = (probs * probs).sum(1) + eps + (targets * targets).sum(1) + eps
    return 1 - 2 * inter / denom


def dynamic_masks(kernels: Tensor, mask_feats: Tensor) -> Tensor:
    """Mask logits from dynamic 1x1 kernels: ``[N, E] x [E, H, W] -> [N, H, W]`` (one matmul)."""
    channels, height, width = mask_feats.shape
    return (kernels @ mask_feats.reshape(channels, height * width)).reshape(-1, height, width)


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
        kernels: per level [B, E, S, S].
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
        lvl_kernels = lvl_kernels.flatten(2).transpose(1, 2)  # [B, S*S, E]
        for img, (img_kernels, img_index) in enumerate(zip(lvl_kernels, lvl_targets.instance_index)):
            positive = img_index >= 0
            if not bool(positive.any()):
                continue
            pred_masks.append(dynamic_masks(img_kernels[positive], mask_feats[img]))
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
