"""SOLOv2 inference: score filtering, dynamic masks, maskness, Matrix NMS, paste back, boxes.

Runs after the network graph (also on onnxruntime outputs converted to tensors), so the
data-dependent steps never enter an exported graph.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor
from torchvision.ops import masks_to_boxes

from pomona.models.solov2.losses import dynamic_masks
from pomona.ops.matrix_nms import matrix_nms

__all__ = ["PostprocessConfig", "point_nms", "predict_image", "paste_masks", "empty_result"]


@dataclass
class PostprocessConfig:
    """SOLOv2's test settings (mmdetection's defaults, as the paper uses them)."""

    score_thr: float = 0.1
    mask_thr: float = 0.5
    nms_pre: int = 500
    update_thr: float = 0.05
    max_per_img: int = 100
    kernel: str = "gaussian"
    sigma: float = 2.0


def point_nms(heat: Tensor, kernel: int = 2) -> Tensor:
    """Keep a cell's score only where it is the maximum of its 2x2 neighbourhood: [B, C, S, S]."""
    hmax = F.max_pool2d(heat, kernel, stride=1, padding=1)
    return heat * (hmax[:, :, :-1, :-1] == heat).to(heat.dtype)


def empty_result(original_size: Tuple[int, int], device=None) -> Dict[str, Tensor]:
    height, width = original_size
    return {
        "boxes": torch.zeros((0, 4), dtype=torch.float32, device=device),
        "labels": torch.zeros((0,), dtype=torch.int64, device=device),
        "scores": torch.zeros((0,), dtype=torch.float32, device=device),
        "masks": torch.zeros((0, 1, height, width), dtype=torch.float32, device=device),
    }


def paste_masks(
    mask_probs: Tensor, input_size: Tuple[int, int], image_size: Tuple[int, int], original_size: Tuple[int, int]
) -> Tensor:
    """Soft masks at the mask-feature size back to the original image.

    ``[N, h, w]`` (covering the padded input ``input_size``) -> upsample to ``input_size`` -> crop
    the unpadded resized image ``image_size`` -> resize to ``original_size``: ``[N, 1, H0, W0]``.
    """
    up = F.interpolate(mask_probs[None], size=input_size, mode="bilinear", align_corners=False)
    up = up[:, :, : image_size[0], : image_size[1]]
    return F.interpolate(up, size=original_size, mode="bilinear", align_corners=False)[0][:, None]


def predict_image(
    cate_scores: Sequence[Tensor],
    kernels: Sequence[Tensor],
    mask_feats: Tensor,
    *,
    strides: Sequence[int],
    input_size: Tuple[int, int],
    image_size: Tuple[int, int],
    original_size: Tuple[int, int],
    cfg: PostprocessConfig,
) -> Dict[str, Tensor]:
    """Detections of one image.

    Args:
        cate_scores: per level float[C, S, S] sigmoid scores after :func:`point_nms`.
        kernels: per level float[E, S, S].
        mask_feats: float[E, h, w] at 1/4 of ``input_size``.
        strides: the strides the heads see, per level (a mask must cover more pixels than this).
        input_size: (H, W) of the padded network input; image_size: (H, W) of the resized image in
            it; original_size: (H, W) of the image given to the model.

    Returns:
        The contract's dict: boxes float32[N, 4], labels int64[N] (1-based), scores float32[N],
        masks float32[N, 1, H0, W0] in 0..1.
    """
    num_classes = cate_scores[0].shape[0]
    scores = torch.cat([lvl.reshape(num_classes, -1).t() for lvl in cate_scores])  # [sum S^2, C]
    flat_kernels = torch.cat([lvl.reshape(lvl.shape[0], -1).t() for lvl in kernels])  # [sum S^2, E]
    cell_strides = torch.cat(
        [torch.full((lvl.shape[-2] * lvl.shape[-1],), float(s), device=scores.device) for lvl, s in zip(kernels, strides)]
    )
    cells, classes = (scores > cfg.score_thr).nonzero(as_tuple=True)
    if len(cells) == 0:
        return empty_result(original_size, mask_feats.device)
    cell_scores = scores[cells, classes]
    if cfg.nms_pre > 0 and len(cells) > cfg.nms_pre:
        # Bounds the dynamic-mask cost; Matrix NMS keeps the same top nms_pre again below.
        top = cell_scores.topk(cfg.nms_pre).indices
        cells, classes, cell_scores = cells[top], classes[top], cell_scores[top]

    mask_probs = dynamic_masks(flat_kernels[cells], mask_feats).sigmoid()
    binary = mask_probs > cfg.mask_thr
    area = binary.flatten(1).sum(1).float()
    keep = area > cell_strides[cells]
    if not bool(keep.any()):
        return empty_result(original_size, mask_feats.device)
    mask_probs, binary, area = mask_probs[keep], binary[keep], area[keep]
    classes, cell_scores = classes[keep], cell_scores[keep]
    maskness = (mask_probs * binary).flatten(1).sum(1) / area
    cell_scores = cell_scores * maskness

    scores_out, labels_out, _, keep_inds = matrix_nms(
        binary, classes, cell_scores, kernel=cfg.kernel, sigma=cfg.sigma, filter_thr=cfg.update_thr,
        nms_pre=cfg.nms_pre, max_num=cfg.max_per_img, mask_area=area,
    )
    if len(keep_inds) == 0:
        return empty_result(original_size, mask_feats.device)
    masks = paste_masks(mask_probs[keep_inds], input_size, image_size, original_size)
    final_binary = masks[:, 0] > cfg.mask_thr
    # A mask that vanishes when resized to the original size has no box: drop it.
    present = final_binary.flatten(1).any(1)
    masks, scores_out, labels_out, final_binary = masks[present], scores_out[present], labels_out[present], final_binary[present]
    boxes = masks_to_boxes(final_binary) if len(masks) else torch.zeros((0, 4), device=masks.device)
    # masks_to_boxes gives inclusive pixel indices; +1 makes xyxy boxes that enclose the pixels.
    boxes = boxes + torch.tensor([0.0, 0.0, 1.0, 1.0], device=boxes.device)
    return {
        "boxes": boxes.float(),
        "labels": labels_out.long() + 1,
        "scores": scores_out.float(),
        "masks": masks.float(),
    }


def predict_batch(
    cate_logits: Sequence[Tensor],
    kernels: Sequence[Tensor],
    mask_feats: Tensor,
    *,
    strides: Sequence[int],
    input_size: Tuple[int, int],
    image_sizes: Sequence[Tuple[int, int]],
    original_sizes: Sequence[Tuple[int, int]],
    cfg: PostprocessConfig,
) -> List[Dict[str, Tensor]]:
    """:func:`predict_image` for every image of a batch of raw network outputs (logits)."""
    cate_scores = [point_nms(lvl.sigmoid()) for lvl in cate_logits]
    return [
        predict_image(
            [lvl[b] for lvl in cate_scores], [lvl[b] for lvl in kernels], mask_feats[b],
            strides=strides, input_size=input_size, image_size=tuple(image_sizes[b]),
            original_size=tuple(original_sizes[b]), cfg=cfg,
        )
        for b in range(len(image_sizes))
    ]
