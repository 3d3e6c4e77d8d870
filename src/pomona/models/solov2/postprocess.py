"""SOLOv2 inference: score filtering, dynamic masks, maskness, Matrix NMS, paste back, boxes.

Runs after the network graph (also on onnxruntime outputs converted to tensors), so the
data-dependent steps never enter an exported graph.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor
from torchvision.ops import masks_to_boxes

from pomona.models.solov2.losses import cell_centres, dynamic_masks, prior_unit
from pomona.ops.bool_reductions import any_along, count_on, extent
from pomona.ops.matrix_nms import matrix_nms

__all__ = ["PostprocessConfig", "point_nms", "predict_image", "predict_batch", "paste_masks", "paste_masks_in_boxes",
           "bilinear_matrix", "empty_result"]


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
    paste: str = "full",
    score_floor: float = 0.0,
) -> Dict[str, Tensor]:
    """Detections of one image.

    Args:
        cate_scores: per level float[C, S, S] sigmoid scores after :func:`point_nms`.
        kernels: per level float[E, S, S] (float[E + 6, S, S] with the position prior).
        mask_feats: float[E, h, w] at 1/4 of ``input_size``.
        strides: the strides the heads see, per level (a mask must cover more pixels than this).
        input_size: (H, W) of the padded network input; image_size: (H, W) of the resized image in
            it; original_size: (H, W) of the image given to the model.
        paste: ``"full"`` (the reference: every kept soft mask resized to the whole image) or
            ``"box"`` (:func:`paste_masks_in_boxes`: binary masks computed only where they can be
            on; the inference fast path).
        score_floor: detections scoring below it after Matrix NMS are dropped before pasting
            (0: keep all, as evaluation needs).

    Returns:
        The contract's dict: boxes float32[N, 4], labels int64[N] (1-based), scores float32[N],
        masks float32[N, 1, H0, W0] in 0..1 (``paste="box"``: bool[N, 1, H0, W0]).
    """
    if paste not in ("full", "box"):
        raise ValueError(f"paste must be 'full' or 'box', got {paste!r}")
    num_classes = cate_scores[0].shape[0]
    scores = torch.cat([lvl.reshape(num_classes, -1).t() for lvl in cate_scores])  # [sum S^2, C]
    flat_kernels = torch.cat([lvl.reshape(lvl.shape[0], -1).t() for lvl in kernels])  # [sum S^2, E]
    cell_strides = torch.cat(
        [torch.full((lvl.shape[-2] * lvl.shape[-1],), float(s), device=scores.device) for lvl, s in zip(kernels, strides)]
    )
    prior = flat_kernels.shape[1] != mask_feats.shape[0]  # kernels carry the position prior's terms
    cells, classes = (scores > cfg.score_thr).nonzero(as_tuple=True)
    if len(cells) == 0:
        return empty_result(original_size, mask_feats.device)
    cell_scores = scores[cells, classes]
    if cfg.nms_pre > 0 and len(cells) > cfg.nms_pre:
        # Bounds the dynamic-mask cost; Matrix NMS keeps the same top nms_pre again below.
        top = cell_scores.topk(cfg.nms_pre).indices
        cells, classes, cell_scores = cells[top], classes[top], cell_scores[top]

    if prior:
        feat_size = tuple(mask_feats.shape[-2:])
        centres = torch.cat([cell_centres(tuple(lvl.shape[-2:]), feat_size, prior_unit(s, input_size, feat_size),
                                          scores.device) for lvl, s in zip(kernels, strides)])[cells]
    else:
        centres = None
    cell_kernels = flat_kernels[cells]
    mask_probs, binary, area, prob_sums = _candidate_masks(cell_kernels, mask_feats, centres, cfg.mask_thr)
    keep = area > cell_strides[cells]
    if not bool(keep.any()):
        return empty_result(original_size, mask_feats.device)
    if not bool(keep.all()):  # (indexing copies every mask: skip it when nothing is dropped)
        binary, area, prob_sums = binary[keep], area[keep], prob_sums[keep]
        mask_probs = mask_probs[keep] if mask_probs is not None else None
        cell_kernels, centres = cell_kernels[keep], centres[keep] if centres is not None else None
        classes, cell_scores = classes[keep], cell_scores[keep]
    cell_scores = cell_scores * (prob_sums / area)  # maskness

    scores_out, labels_out, _, keep_inds = matrix_nms(
        binary, classes, cell_scores, kernel=cfg.kernel, sigma=cfg.sigma, filter_thr=cfg.update_thr,
        nms_pre=cfg.nms_pre, max_num=cfg.max_per_img, mask_area=area,
    )
    if score_floor > 0 and len(keep_inds):
        # Detections the caller will discard anyway are never pasted back to full size.
        above = scores_out >= score_floor
        scores_out, labels_out, keep_inds = scores_out[above], labels_out[above], keep_inds[above]
    if len(keep_inds) == 0:
        return empty_result(original_size, mask_feats.device)
    if mask_probs is not None:
        kept_probs, kept_binary = mask_probs[keep_inds], binary[keep_inds]
    else:  # the kept candidates' soft masks again (a few of them), as _candidate_masks made them
        kept_probs = dynamic_masks(cell_kernels[keep_inds], mask_feats,
                                   centres[keep_inds] if centres is not None else None).sigmoid_()
        kept_binary = kept_probs > cfg.mask_thr
    if paste == "box":
        final_binary, boxes = paste_masks_in_boxes(kept_probs, kept_binary, input_size, image_size,
                                                   original_size, cfg.mask_thr)
        present = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
        if not bool(present.all()):  # (indexing copies every full-size mask: only when some vanished)
            final_binary, boxes, labels_out, scores_out = (final_binary[present], boxes[present], labels_out[present],
                                                           scores_out[present])
        return {"boxes": boxes, "labels": labels_out.long() + 1, "scores": scores_out.float(),
                "masks": final_binary[:, None]}
    masks = paste_masks(kept_probs, input_size, image_size, original_size)
    final_binary = masks[:, 0] > cfg.mask_thr
    # A mask that vanishes when resized to the original size has no box: drop it.
    present = any_along(final_binary.flatten(1), 1)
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


#: candidates' soft masks above this many bytes are made a chunk at a time (:func:`_candidate_masks`)
CANDIDATE_BYTES = 16 << 20


def _sum_where(probs: Tensor, binary: Tensor, chunk: int = 16) -> Tensor:
    """``(probs * binary).flatten(1).sum(1)`` a few masks at a time: no full-size product
    (28 MB for 120 candidates at 1280x720)."""
    out = probs.new_empty(len(probs))
    for start in range(0, len(probs), chunk):
        out[start : start + chunk] = (probs[start : start + chunk] * binary[start : start + chunk]).flatten(1).sum(1)
    return out


def _candidate_masks(kernels: Tensor, mask_feats: Tensor, centres, mask_thr: float, chunk: int = 16,
                     max_bytes: Optional[int] = None):
    """The candidates' soft masks ``sigmoid(dynamic_masks)``, their binary masks (``> mask_thr``),
    pixel counts and the sums of their probabilities over those pixels (maskness' numerator):
    ``(probs or None, bool[N, h, w], float[N], float[N])``.

    Where the soft masks of all candidates together would exceed ``max_bytes`` (120 candidates at
    1/4 of 1280x720 are 28 MB of fp32) they are made ``chunk`` candidates at a time and not kept
    (``probs`` is ``None``): post-processing remakes the soft masks of the few it keeps, which costs
    a fraction of the matmul and holds only their share of the memory. ``max_bytes``: default
    :data:`CANDIDATE_BYTES`."""
    count, (height, width) = len(kernels), mask_feats.shape[-2:]
    if count * height * width * 4 <= (CANDIDATE_BYTES if max_bytes is None else max_bytes):
        probs = dynamic_masks(kernels, mask_feats, centres).sigmoid_()
        binary = probs > mask_thr
        return probs, binary, count_on(binary), _sum_where(probs, binary)
    binary = torch.empty((count, height, width), dtype=torch.bool, device=mask_feats.device)
    area = torch.empty(count, dtype=torch.float32, device=mask_feats.device)
    sums = torch.empty(count, dtype=torch.float32, device=mask_feats.device)
    for start in range(0, count, chunk):
        part = slice(start, start + chunk)
        probs = dynamic_masks(kernels[part], mask_feats, centres[part] if centres is not None else None).sigmoid_()
        on = torch.gt(probs, mask_thr, out=binary[part])
        area[part] = count_on(on)
        sums[part] = probs.mul_(on).flatten(1).sum(1)
    return None, binary, area, sums


def bilinear_matrix(in_size: int, out_size: int) -> Tensor:
    """``float64[out_size, in_size]``: 1-D bilinear resize as a matrix, exactly as
    ``F.interpolate(mode="bilinear", align_corners=False)`` with ``size=`` computes it
    (source ``(i + 0.5) * in / out - 0.5`` clamped at 0, neighbour clamped at the last pixel)."""
    scale = in_size / out_size
    src = ((torch.arange(out_size, dtype=torch.float64) + 0.5) * scale - 0.5).clamp(min=0.0)
    lo = src.floor().long().clamp(max=in_size - 1)
    hi = (lo + 1).clamp(max=in_size - 1)
    frac = src - lo
    matrix = torch.zeros(out_size, in_size, dtype=torch.float64)
    rows = torch.arange(out_size)
    matrix.index_put_((rows, lo), 1.0 - frac, accumulate=True)
    matrix.index_put_((rows, hi), frac, accumulate=True)
    return matrix


_PASTE_CACHE: Dict[tuple, Tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]] = {}


def _paste_axis(low: int, padded: int, resized: int, original: int):
    """The composed resize of one axis (low-res -> padded input, crop, -> original) as a matrix
    ``float32[original, low]``, with, per low-res index, the first/last output index it reaches and,
    per output index, the first/last low-res index it reads."""
    up = bilinear_matrix(low, padded)[:resized]
    matrix = up if resized == original else bilinear_matrix(resized, original) @ up
    nonzero = matrix > 0
    out_idx = torch.arange(original)[:, None].expand_as(matrix)
    in_idx = torch.arange(low)[None, :].expand_as(matrix)
    big = original + low + 1
    first_out = torch.where(nonzero, out_idx, big).amin(0)
    last_out = torch.where(nonzero, out_idx, -1).amax(0)
    first_in = torch.where(nonzero, in_idx, big).amin(1)
    last_in = torch.where(nonzero, in_idx, -1).amax(1)
    return matrix.float(), first_out, last_out, first_in, last_in


def _paste_geometry(low_hw, input_size, image_size, original_size):
    key = (tuple(low_hw), tuple(input_size), tuple(image_size), tuple(original_size))
    if key not in _PASTE_CACHE:
        if len(_PASTE_CACHE) > 32:
            _PASTE_CACHE.clear()
        _PASTE_CACHE[key] = (
            _paste_axis(low_hw[0], input_size[0], image_size[0], original_size[0]),
            _paste_axis(low_hw[1], input_size[1], image_size[1], original_size[1]),
        )
    return _PASTE_CACHE[key]


def paste_masks_in_boxes(
    mask_probs: Tensor,
    binary: Tensor,
    input_size: Tuple[int, int],
    image_size: Tuple[int, int],
    original_size: Tuple[int, int],
    mask_thr: float = 0.5,
) -> Tuple[Tensor, Tensor]:
    """:func:`paste_masks` followed by ``> mask_thr``, computed only where a mask can be on.

    Bilinear weights are non-negative and sum to one, so a full-size pixel can exceed
    ``mask_thr`` only if one of the low-res cells it reads does; each mask is therefore resized
    only over the rows/columns its low-res support reaches, as two small matmuls with the
    composed resize matrices. Same pixels as the reference up to float rounding at exactly
    ``mask_thr``.

    Args:
        mask_probs: float[N, h, w] soft masks at the mask-feature size; binary: bool[N, h, w]
            (``mask_probs > mask_thr``).
        input_size, image_size, original_size: as :func:`paste_masks`.

    Returns:
        ``(bool[N, H0, W0] masks, float32[N, 4] xyxy boxes enclosing their pixels)``; an empty
        mask has a zero box.
    """
    count, height, width = mask_probs.shape
    (ay, y_first_out, y_last_out, y_first_in, y_last_in), (ax, x_first_out, x_last_out, x_first_in, x_last_in) = (
        _paste_geometry((height, width), input_size, image_size, original_size))
    out = torch.zeros((count,) + tuple(original_size), dtype=torch.bool, device=mask_probs.device)
    boxes = torch.zeros((count, 4), dtype=torch.float32)
    if count == 0:
        return out, boxes.to(mask_probs.device)
    rows_on, cols_on = any_along(binary, 2).cpu(), any_along(binary, 1).cpu()
    big = max(original_size) + max(height, width) + 1
    # Output extent of every mask: the union of what its low-res rows/columns reach.
    y0s = torch.where(rows_on, y_first_out[None], big).amin(1)
    y1s = torch.where(rows_on, y_last_out[None], -1).amax(1)
    x0s = torch.where(cols_on, x_first_out[None], big).amin(1)
    x1s = torch.where(cols_on, x_last_out[None], -1).amax(1)
    valid = (y1s >= y0s) & (x1s >= x0s)  # False where the support lies only in the padding
    probs = mask_probs.float()
    # plain ints for the loop: indexing with tensor scalars costs more than the small matmuls
    y0l, y1l, x0l, x1l = y0s.tolist(), y1s.tolist(), x0s.tolist(), x1s.tolist()
    yfi, yli, xfi, xli = y_first_in.tolist(), y_last_in.tolist(), x_first_in.tolist(), x_last_in.tolist()
    for i in valid.nonzero().flatten().tolist():
        y0, y1, x0, x1 = y0l[i], y1l[i], x0l[i], x1l[i]
        r0, r1, c0, c1 = yfi[y0], yli[y1], xfi[x0], xli[x1]
        crop = ay[y0 : y1 + 1, r0 : r1 + 1] @ probs[i, r0 : r1 + 1, c0 : c1 + 1] @ ax[x0 : x1 + 1, c0 : c1 + 1].t()
        out[i, y0 : y1 + 1, x0 : x1 + 1] = crop > mask_thr
    # the boxes of all masks at once: first and last row / column with a pixel on
    top, bottom = extent(any_along(out, 2))
    left, right = extent(any_along(out, 1))
    present = bottom >= 0
    boxes[present] = torch.stack([left, top, right + 1, bottom + 1], 1)[present].float().cpu()
    return out, boxes.to(mask_probs.device)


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
    paste: str = "full",
    score_floor: float = 0.0,
) -> List[Dict[str, Tensor]]:
    """:func:`predict_image` for every image of a batch of raw network outputs (logits)."""
    cate_scores = [point_nms(lvl.float().sigmoid()) for lvl in cate_logits]
    kernels = [lvl.float() for lvl in kernels]
    mask_feats = mask_feats.float()
    return [
        predict_image(
            [lvl[b] for lvl in cate_scores], [lvl[b] for lvl in kernels], mask_feats[b],
            strides=strides, input_size=input_size, image_size=tuple(image_sizes[b]),
            original_size=tuple(original_sizes[b]), cfg=cfg, paste=paste, score_floor=score_floor,
        )
        for b in range(len(image_sizes))
    ]
