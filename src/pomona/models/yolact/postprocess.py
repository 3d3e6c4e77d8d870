"""YOLACT inference after the network: decode boxes, Fast NMS, assemble and crop masks, paste back.

Per image: softmax class scores (background dropped), anchor boxes decoded and clipped to the
image, (anchor, class) pairs above ``score_thr``, Fast NMS per class on the ``nms_pre`` best of
each class, the ``max_per_img`` best kept. Their masks ``sigmoid(prototypes . coefficients)`` are
resized from the prototypes' grid straight to the original image size (one interpolation that
keeps the pixel grid aligned: the padded input maps to ``4 x`` the prototype grid) and cropped by
their box (zero outside it), as YOLACT crops the assembled masks.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import torch
import torch.nn.functional as F
from torch import Tensor
from torchvision.models.detection._utils import BoxCoder
from torchvision.models.detection.transform import resize_boxes
from torchvision.ops import clip_boxes_to_image

from pomona.errors import ModelError
from pomona.models.yolact.losses import box_region
from pomona.ops.fast_nms import batched_fast_nms

__all__ = ["PostprocessConfig", "predict_batch", "assemble_masks", "as_postprocess_config"]


@dataclasses.dataclass
class PostprocessConfig:
    """YOLACT's test settings: score threshold, per-class candidates before Fast NMS, its IoU
    threshold, detections kept per image."""

    score_thr: float = 0.05
    nms_pre: int = 200
    iou_thr: float = 0.5
    max_per_img: int = 100


def as_postprocess_config(value: Union[None, PostprocessConfig, Mapping[str, Any]]) -> PostprocessConfig:
    """A :class:`PostprocessConfig` from itself, a mapping of its fields (a config file's
    ``model.kwargs.test_cfg``) or None (the defaults)."""
    if value is None:
        return PostprocessConfig()
    if isinstance(value, PostprocessConfig):
        return value
    fields = {f.name for f in dataclasses.fields(PostprocessConfig)}
    unknown = sorted(set(value) - fields)
    if unknown:
        raise ModelError(f"unknown test_cfg keys {unknown}; known: {', '.join(sorted(fields))}")
    return PostprocessConfig(**dict(value))


def assemble_masks(prototypes: Tensor, coefficients: Tensor) -> Tensor:
    """``sigmoid(prototypes . coefficients)``: [K, h, w] x [N, K] -> float[N, h, w]."""
    return torch.einsum("khw,nk->nhw", prototypes.float(), coefficients.float()).sigmoid()


def _paste(masks: Tensor, boxes: Tensor, proto_stride: int, image_size: Tuple[int, int],
           original_size: Tuple[int, int]) -> Tensor:
    """Prototype-grid masks [N, h, w] -> [N, 1, H0, W0] at the original size, cropped by ``boxes``
    (original pixels)."""
    (h, w), (oh, ow) = image_size, original_size
    if len(masks) == 0:
        return masks.new_zeros((0, 1, oh, ow))
    scale_y, scale_x = oh / h, ow / w
    size = (max(oh, round(masks.shape[-2] * proto_stride * scale_y)),
            max(ow, round(masks.shape[-1] * proto_stride * scale_x)))
    full = F.interpolate(masks[:, None], size=size, mode="bilinear", align_corners=False)[:, :, :oh, :ow]
    return full * box_region(boxes, (oh, ow))[:, None]


def predict_batch(cls_logits: Tensor, box_deltas: Tensor, coefficients: Tensor, prototypes: Tensor,
                  anchors: Tensor, *, box_coder: BoxCoder, proto_stride: int, image_sizes: Sequence[Tuple[int, int]],
                  original_sizes: Sequence[Tuple[int, int]], cfg: Optional[PostprocessConfig] = None
                  ) -> List[Dict[str, Tensor]]:
    """Network outputs of a batch -> one detection dict per image (pomona's model contract).

    Args:
        cls_logits [B, A, C + 1], box_deltas [B, A, 4], coefficients [B, A, K], prototypes [B, K, h, w];
        anchors [A, 4] in input pixels; image_sizes: (h, w) of each resized image inside the padded
        input; original_sizes: (H0, W0) to paste back to.

    Returns:
        per image ``boxes float32[N, 4]`` (original pixels), ``labels int64[N]`` (1-based), ``scores
        float32[N]``, ``masks float32[N, 1, H0, W0]`` in 0..1 (zero outside the box), best first.
    """
    cfg = cfg or PostprocessConfig()
    results = []
    for index, (image_size, original_size) in enumerate(zip(image_sizes, original_sizes)):
        image_size = (int(image_size[0]), int(image_size[1]))
        probs = F.softmax(cls_logits[index].float(), dim=-1)[:, 1:]  # [A, C]
        anchor_idx, classes = torch.nonzero(probs > cfg.score_thr, as_tuple=True)
        scores = probs[anchor_idx, classes]
        boxes = box_coder.decode_single(box_deltas[index][anchor_idx].float(), anchors[anchor_idx])
        boxes = clip_boxes_to_image(boxes, image_size)
        keep, labels = batched_fast_nms(boxes, scores, classes, cfg.iou_thr, top_k=cfg.nms_pre)
        keep, labels = keep[: cfg.max_per_img], labels[: cfg.max_per_img]
        boxes = resize_boxes(boxes[keep], list(image_size), list(original_size))
        masks = assemble_masks(prototypes[index], coefficients[index][anchor_idx[keep]])
        results.append({
            "boxes": boxes,
            "labels": labels + 1,
            "scores": scores[keep],
            "masks": _paste(masks, boxes, proto_stride, image_size, tuple(int(v) for v in original_size)),
        })
    return results
