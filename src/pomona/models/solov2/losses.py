"""SOLOv2 losses: Dice on the masks of positive cells, focal loss over all cells.

With ``mask_loss="boxinst"``, instances whose mask was derived from their box (``mask_derived``)
are trained with BoxInst's box-supervised terms instead of Dice against the derived mask (Tian et
al., "BoxInst: High-Performance Instance Segmentation with Box Annotations", CVPR 2021):

* projection: Dice between the max-projections of the soft mask and of the box onto x and onto y;
* pairwise: ``-log(p_i p_j + (1 - p_i)(1 - p_j))`` over pairs of a pixel in the box and one of its
  8 neighbours (3 x 3 at a dilation) whose LAB colours are alike,
  ``exp(-||lab_i - lab_j|| / theta) >= tau``.
"""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Union, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor
from torchvision.ops import sigmoid_focal_loss

from pomona.errors import ModelError
from pomona.models.solov2.targets import LevelTargets, mask_targets

__all__ = [
    "dice_loss", "solov2_losses", "dynamic_masks", "PRIOR_TERMS", "prior_monomials", "cell_centres", "prior_unit",
    "MASK_LOSSES", "rgb_to_lab", "downsampled_lab", "neighbour_offsets", "color_similarity", "box_masks",
    "projection_loss", "pairwise_loss",
]

#: Mask losses of :func:`solov2_losses`: Dice everywhere, or BoxInst's terms for box-derived masks.
MASK_LOSSES = ("dice", "boxinst")

# sRGB (D65) -> XYZ and the D65 white point, as in skimage.color.rgb2lab (which BoxInst calls).
_RGB_TO_XYZ = ((0.412453, 0.357580, 0.180423),
               (0.212671, 0.715160, 0.072169),
               (0.019334, 0.119193, 0.950227))
_D65_WHITE = (0.95047, 1.0, 1.08883)

#: Terms of the position prior: (1, dx, dy, dx^2, dy^2, dx dy), offsets from the predicting cell's centre in
#: units of the level's stride (the same number of input pixels whatever the input size or aspect ratio).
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
    """``[6, h * w]``: (1, u, v, u^2, v^2, u v) at the pixel centres of an ``h x w`` mask-feature map, with
    ``u, v`` in [-0.5, 0.5] across the padded input (centred, which halves the terms that cancel)."""
    u = (torch.arange(width, device=device, dtype=dtype) + 0.5) / width - 0.5
    v = (torch.arange(height, device=device, dtype=dtype) + 0.5) / height - 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    uu, vv = uu.reshape(-1), vv.reshape(-1)
    return torch.stack([torch.ones_like(uu), uu, vv, uu * uu, vv * vv, uu * vv])


def cell_centres(grid: Union[int, Tuple[int, int]], feat_size: Tuple[int, int], unit: float, device=None) -> Tensor:
    """``float[S*S, 4]``: where every cell of an S x S grid (row-major; ``grid`` may be (rows, cols))
    sits, for the position prior.

    The grid spans the padded input, the mask features (``feat_size`` = (h, w)) too. For a cell with
    centre ``(cx, cy)`` in mask-feature pixels and a length ``unit`` (mask-feature pixels; the level's
    stride), the offset of a pixel at ``u`` (:func:`prior_monomials`) is ``dx = s_x u - c_x`` with
    ``s_x = w / unit`` and ``c_x = cx / unit - s_x / 2`` (likewise for y). Returns ``(c_x, c_y, s_x, s_y)``.
    """
    height, width = feat_size
    rows, cols = (grid, grid) if isinstance(grid, int) else (int(grid[0]), int(grid[1]))
    idx = torch.arange(rows * cols, device=device)
    cx = ((idx % cols).float() + 0.5) / cols * width
    cy = ((idx // cols).float() + 0.5) / rows * height
    sx, sy = width / float(unit), height / float(unit)
    return torch.stack([cx / unit - sx / 2, cy / unit - sy / 2, torch.full_like(cx, sx), torch.full_like(cy, sy)], 1)


def prior_unit(stride: float, input_size: Tuple[int, int], feat_size: Tuple[int, int]) -> float:
    """A level's stride (input pixels) in mask-feature pixels: the prior's unit of length."""
    return float(stride) * feat_size[0] / float(input_size[0])


def _prior_to_monomials(coef: Tensor, centres: Tensor) -> Tensor:
    """Coefficients ``a [N, 6]`` of (1, dx, dy, dx^2, dy^2, dx dy) re-expressed over the monomials of
    :func:`prior_monomials` (``dx = s_x u - c_x``, ``dy = s_y v - c_y``; ``centres`` from
    :func:`cell_centres`): ``[N, 6]``."""
    a0, a1, a2, a3, a4, a5 = coef.unbind(1)
    cx, cy, sx, sy = centres.unbind(1)
    return torch.stack([
        a0 - a1 * cx - a2 * cy + a3 * cx * cx + a4 * cy * cy + a5 * cx * cy,
        sx * (a1 - 2 * a3 * cx - a5 * cy),
        sy * (a2 - 2 * a4 * cy - a5 * cx),
        sx * sx * a3,
        sy * sy * a4,
        sx * sy * a5,
    ], 1)


def dynamic_masks(kernels: Tensor, mask_feats: Tensor, centres: Optional[Tensor] = None) -> Tensor:
    """Mask logits from dynamic 1x1 kernels: ``[N, E] x [E, H, W] -> [N, H, W]`` (one matmul).

    With the position prior the kernels are ``[N, E + 6]``: their last 6 entries weigh a quadratic in
    the offset from the centre of the cell that predicted them, in units of the level's stride
    (``centres [N, 4]`` from :func:`cell_centres`) -- a per-instance ellipse-shaped logit that makes a
    mask local from the first iterations (round fruit), which the features then refine. The quadratic
    is always computed in fp32 (its expanded terms cancel; bf16 would lose them).
    """
    channels, height, width = mask_feats.shape
    if mask_feats.stride(0) == 1:  # channels last (an exported graph's output): no copy
        feats = mask_feats.permute(1, 2, 0).reshape(height * width, channels).T
    else:
        feats = mask_feats.reshape(channels, height * width)
    extra = kernels.shape[1] - channels
    if extra == 0:
        return (kernels @ feats).reshape(-1, height, width)
    if extra != PRIOR_TERMS or centres is None:
        raise ValueError(f"kernels have {kernels.shape[1]} entries for {channels} mask features"
                         + ("" if extra == PRIOR_TERMS else f" (the position prior needs exactly +{PRIOR_TERMS})")
                         + ("; the position prior needs the cell centres" if centres is None else ""))
    with torch.autocast(device_type=feats.device.type, enabled=False):
        coef = _prior_to_monomials(kernels[:, channels:].float(), centres.float())
        prior = coef @ prior_monomials(height, width, feats.device, torch.float32)
        if not torch.is_grad_enabled():  # inference: one fp32 [N, H, W] buffer, not three
            return prior.addmm_(kernels[:, :channels].float(), feats.float()).reshape(-1, height, width)
    logits = kernels[:, :channels] @ feats
    return (logits.float() + prior).reshape(-1, height, width)


def rgb_to_lab(rgb: Tensor) -> Tensor:
    """CIE L*a*b* (D65) of sRGB colours in 0..1: ``[..., 3, H, W] -> [..., 3, H, W]``, L in 0..100.

    skimage's ``rgb2lab`` formula (sRGB gamma, XYZ, cube root with the linear segment below 0.008856).
    """
    rgb = rgb.float().clamp(0.0, 1.0)
    linear = torch.where(rgb > 0.04045, ((rgb + 0.055) / 1.055) ** 2.4, rgb / 12.92)
    matrix = torch.tensor(_RGB_TO_XYZ, dtype=rgb.dtype, device=rgb.device)
    white = torch.tensor(_D65_WHITE, dtype=rgb.dtype, device=rgb.device)
    xyz = torch.einsum("ij,...jhw->...ihw", matrix, linear) / white[:, None, None]
    f = torch.where(xyz > 0.008856, xyz.clamp(min=1e-12) ** (1.0 / 3.0), 7.787 * xyz + 16.0 / 116.0)
    fx, fy, fz = f.unbind(-3)
    return torch.stack([116.0 * fy - 16.0, 500.0 * (fx - fy), 200.0 * (fy - fz)], -3)


def downsampled_lab(
    images: Tensor,
    image_sizes: Sequence[Tuple[int, int]],
    image_mean: Sequence[float],
    image_std: Sequence[float],
    out_size: Tuple[int, int],
) -> Tuple[Tensor, Tensor]:
    """LAB colours of a normalised padded batch at the mask-feature size.

    The batch is un-normalised (``x * std + mean``: the 0..1 input), average-pooled to ``out_size``
    (by the mask stride: 4) and converted with :func:`rgb_to_lab`.

    Args:
        images: float[B, 3, H, W], the transform's normalised padded batch.
        image_sizes: (h, w) of each image inside the padding.
        out_size: (H', W') of the mask features.

    Returns:
        ``(lab float[B, 3, H', W'], valid bool[B, H', W'])``; a pixel is valid where the centre of
        its pooling window lies inside the image (not in the padding).
    """
    mean = torch.as_tensor(list(image_mean), dtype=torch.float32, device=images.device)[:, None, None]
    std = torch.as_tensor(list(image_std), dtype=torch.float32, device=images.device)[:, None, None]
    rgb = images.float() * std + mean
    rgb = F.adaptive_avg_pool2d(rgb, tuple(out_size))  # = avg_pool2d by the stride: the padded size divides
    height, width = out_size
    stride_y, stride_x = images.shape[-2] / height, images.shape[-1] / width
    rows = (torch.arange(height, device=images.device) + 0.5) * stride_y
    cols = (torch.arange(width, device=images.device) + 0.5) * stride_x
    sizes = torch.as_tensor([list(s) for s in image_sizes], dtype=torch.float32, device=images.device)
    valid = (rows[None, :, None] < sizes[:, 0, None, None]) & (cols[None, None, :] < sizes[:, 1, None, None])
    return rgb_to_lab(rgb), valid


def neighbour_offsets(dilation: int) -> List[Tuple[int, int]]:
    """``(dy, dx)`` of the 8 neighbours in a 3 x 3 window at ``dilation``, row-major, centre left out."""
    return [(dy * dilation, dx * dilation) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)]


def _shift(x: Tensor, dy: int, dx: int) -> Tensor:
    """``out[..., y, x] = x[..., y + dy, x + dx]``, 0 where that lies outside the map."""
    height, width = x.shape[-2:]
    pad = max(abs(dy), abs(dx))
    padded = F.pad(x, (pad, pad, pad, pad))
    return padded[..., pad + dy:pad + dy + height, pad + dx:pad + dx + width]


def color_similarity(lab: Tensor, valid: Tensor, *, dilation: int = 2, theta: float = 2.0) -> Tensor:
    """``exp(-||lab_i - lab_j|| / theta)`` between every pixel ``i`` and each of its 8 neighbours ``j``.

    Shapes: ``lab [B, 3, H, W], valid bool[B, H, W] -> [B, 8, H, W]`` (neighbours in
    :func:`neighbour_offsets` order); 0 where ``i`` or ``j`` is not valid or ``j`` is off the map.
    """
    valid = valid.to(lab.dtype)
    sims = []
    for dy, dx in neighbour_offsets(dilation):
        distance = (lab - _shift(lab, dy, dx)).norm(dim=1)
        sims.append(torch.exp(-distance / theta) * valid * _shift(valid, dy, dx))
    return torch.stack(sims, 1)


def box_masks(boxes: Tensor, input_size: Tuple[int, int], out_size: Tuple[int, int]) -> Tensor:
    """float[N, H', W'] box masks at the mask-feature size from xyxy ``boxes`` in input pixels.

    A pixel is inside when its centre is (``x1 <= (j + 0.5) * stride < x2``, same in y); a box
    covers at least one pixel per axis (tiny boxes keep the pixel their edge rounds to).
    """
    height, width = out_size
    device = boxes.device
    if len(boxes) == 0:
        return torch.zeros((0, height, width), device=device)
    stride_y, stride_x = input_size[0] / height, input_size[1] / width

    def axis(lo: Tensor, hi: Tensor, stride: float, extent: int) -> Tensor:
        first = torch.ceil(lo / stride - 0.5).clamp(0, extent - 1)
        last = torch.maximum(torch.ceil(hi / stride - 0.5).clamp(max=extent), first + 1)  # exclusive
        idx = torch.arange(extent, device=device, dtype=boxes.dtype)
        return ((idx[None] >= first[:, None]) & (idx[None] < last[:, None])).float()  # [N, extent]

    boxes = boxes.float()
    rows = axis(boxes[:, 1], boxes[:, 3], stride_y, height)
    cols = axis(boxes[:, 0], boxes[:, 2], stride_x, width)
    return rows[:, :, None] * cols[:, None, :]


def _dice_on_probs(probs: Tensor, targets: Tensor, eps: float) -> Tensor:
    """BoxInst's ``1 - 2 sum(p t) / (sum(p^2) + sum(t^2) + eps)`` per row of ``[N, L]``."""
    inter = (probs * targets).sum(1)
    return 1 - 2 * inter / ((probs * probs).sum(1) + (targets * targets).sum(1) + eps)


def projection_loss(mask_logits: Tensor, boxes_mask: Tensor, eps: float = 1e-5) -> Tensor:
    """BoxInst's projection term: Dice of the max-projections onto x plus Dice of those onto y.

    Shapes: ``mask_logits [N, H, W], boxes_mask [N, H, W] (from :func:`box_masks`) -> [N]``.
    """
    probs = mask_logits.float().sigmoid()
    boxes_mask = boxes_mask.float()
    loss_x = _dice_on_probs(probs.amax(1), boxes_mask.amax(1), eps)  # onto x: max over rows -> [N, W]
    loss_y = _dice_on_probs(probs.amax(2), boxes_mask.amax(2), eps)
    return loss_x + loss_y


def pairwise_loss(
    mask_logits: Tensor,
    boxes_mask: Tensor,
    similarity: Tensor,
    image_index: Optional[Tensor] = None,
    *,
    dilation: int = 2,
    tau: float = 0.3,
) -> Tensor:
    """BoxInst's pairwise term per mask: ``-log(p_i p_j + (1 - p_i)(1 - p_j))`` averaged over the
    pairs of a pixel ``i`` inside the box and a neighbour ``j`` with ``similarity >= tau`` (so ``j``
    lies in the box dilated by ``dilation``); 0 for a mask without such pairs.

    Gathers only the pixels inside the boxes (memory grows with the box areas, not N x H x W).

    Args:
        mask_logits: [N, H, W].
        boxes_mask: [N, H, W], 1 inside the box (:func:`box_masks`); all 0 leaves a mask out.
        similarity: [B, 8, H, W] from :func:`color_similarity` at the same ``dilation``.
        image_index: int64[N], the image of each mask in ``similarity`` (default: all 0).

    Returns:
        float[N].
    """
    num, height, width = mask_logits.shape
    device = mask_logits.device
    if image_index is None:
        image_index = torch.zeros(num, dtype=torch.int64, device=device)
    inst, ys, xs = boxes_mask.bool().nonzero(as_tuple=True)  # the pixels i
    offsets = torch.tensor(neighbour_offsets(dilation), device=device)  # [8, 2]
    ny, nx = ys[:, None] + offsets[:, 0], xs[:, None] + offsets[:, 1]  # [P, 8]
    on_map = (ny >= 0) & (ny < height) & (nx >= 0) & (nx < width)
    ny, nx = ny.clamp(0, height - 1), nx.clamp(0, width - 1)
    channel = torch.arange(len(offsets), device=device)
    sim = similarity[image_index[inst][:, None], channel[None], ys[:, None], xs[:, None]]  # [P, 8]
    weight = ((sim >= tau) & on_map).float()
    logits = mask_logits.float()
    logit_i = logits[inst, ys, xs][:, None]
    logit_j = logits[inst[:, None], ny, nx]
    log_same = torch.logaddexp(F.logsigmoid(logit_i) + F.logsigmoid(logit_j),
                               F.logsigmoid(-logit_i) + F.logsigmoid(-logit_j))
    total = logits.new_zeros(num).index_add(0, inst, (-log_same * weight).sum(1))
    count = logits.new_zeros(num).index_add(0, inst, weight.sum(1))
    return total / count.clamp(min=1.0)


def solov2_losses(
    cate_logits: Sequence[Tensor],
    kernels: Sequence[Tensor],
    mask_feats: Tensor,
    level_targets: Sequence[LevelTargets],
    targets: Sequence[dict],
    input_size: tuple,
    *,
    num_classes: int,
    strides: Optional[Sequence[float]] = None,
    dice_weight: float = 3.0,
    focal_weight: float = 1.0,
    focal_alpha: float = 0.25,
    focal_gamma: float = 2.0,
    mask_loss: str = "dice",
    boxinst_projection_weight: float = 1.0,
    boxinst_pairwise_weight: float = 1.0,
    boxinst_tau: float = 0.3,
    boxinst_dilation: int = 2,
    boxinst_derived_dice_weight: float = 0.0,
    color_similarity: Optional[Tensor] = None,
    pairwise_factor: float | Tensor = 1.0,
) -> Dict[str, Tensor]:
    """``loss_ins`` (Dice, mean over positives, x3) and ``loss_cate`` (focal / (positives + 1)).

    With ``mask_loss="boxinst"`` the positives of instances with ``target["mask_derived"]`` take
    ``loss_box_proj`` (projection x ``boxinst_projection_weight``) and ``loss_box_pair`` (pairwise
    x ``boxinst_pairwise_weight`` x ``pairwise_factor``, the warm-up) instead of Dice; the others
    keep Dice in ``loss_ins``. Each term is summed over its positives and divided by the number of
    all positives, times ``dice_weight``: every positive weighs what its Dice would, and a batch
    without derived masks gives exactly the Dice loss.

    Args:
        cate_logits: per level [B, C, S, S].
        kernels: per level [B, E, S, S] ([B, E + 6, S, S] with the position prior).
        mask_feats: [B, E, H/4, W/4].
        level_targets: from :func:`~pomona.models.solov2.targets.build_targets`.
        targets: the (resized) per-image targets whose ``masks`` (and ``boxes``, ``mask_derived``
            bool[N]) the cells index.
        input_size: (H, W) of the padded batch.
        strides: the strides the heads see, per level (the position prior's unit; needed with it).
        color_similarity: [B, 8, H/4, W/4] from :func:`color_similarity` (needed by ``boxinst``
            when a positive has a derived mask).
        pairwise_factor: float or 0-dim tensor multiplying ``loss_box_pair``.
    """
    if mask_loss not in MASK_LOSSES:
        raise ModelError(f"mask_loss must be one of {', '.join(MASK_LOSSES)}, got {mask_loss!r}")
    boxinst = mask_loss == "boxinst"
    feat_size = tuple(mask_feats.shape[-2:])
    img_mask_targets = [mask_targets(t["masks"], input_size, feat_size) for t in targets]
    pred_masks: List[Tensor] = []
    true_masks: List[Tensor] = []
    pos_index: List[Tuple[int, Tensor]] = []  # (image, instance index) of each chunk of positives
    if strides is None:
        if any(k.shape[1] != mask_feats.shape[1] for k in kernels):
            raise ModelError("the position prior needs the level strides (solov2_losses(strides=...))")
        strides = [1.0] * len(kernels)  # unused without the prior
    for lvl_kernels, lvl_targets, stride in zip(kernels, level_targets, strides):
        centres = cell_centres(tuple(lvl_kernels.shape[-2:]), feat_size, prior_unit(stride, input_size, feat_size),
                               lvl_kernels.device)
        lvl_kernels = lvl_kernels.flatten(2).transpose(1, 2)  # [B, S*S, E (+ prior terms)]
        for img, (img_kernels, img_index) in enumerate(zip(lvl_kernels, lvl_targets.instance_index)):
            positive = img_index >= 0
            if not bool(positive.any()):
                continue
            pred_masks.append(dynamic_masks(img_kernels[positive], mask_feats[img], centres[positive]))
            true_masks.append(img_mask_targets[img][img_index[positive]])
            pos_index.append((img, img_index[positive]))
    num_pos = sum(len(m) for m in pred_masks)
    losses: Dict[str, Tensor] = {}
    if num_pos == 0:
        # Keeps every parameter in the graph (DDP) while contributing nothing.
        losses["loss_ins"] = mask_feats.sum() * 0.0 + sum(k.sum() for k in kernels) * 0.0
        if boxinst:
            losses["loss_box_proj"] = losses["loss_box_pair"] = mask_feats.sum() * 0.0
    elif not boxinst:
        losses["loss_ins"] = dice_loss(torch.cat(pred_masks), torch.cat(true_masks)).mean() * dice_weight
    else:
        losses.update(_boxinst_mask_losses(
            torch.cat(pred_masks), torch.cat(true_masks), pos_index, targets, input_size, feat_size,
            color_similarity, dice_weight=dice_weight, projection_weight=boxinst_projection_weight,
            pairwise_weight=boxinst_pairwise_weight, pairwise_factor=pairwise_factor, tau=boxinst_tau,
            dilation=boxinst_dilation, derived_dice_weight=boxinst_derived_dice_weight,
        ))

    flat_logits = torch.cat([lvl.permute(0, 2, 3, 1).reshape(-1, num_classes) for lvl in cate_logits])
    flat_labels = torch.cat([lvl.labels.reshape(-1) for lvl in level_targets])
    one_hot = F.one_hot(flat_labels, num_classes + 1)[:, :num_classes].to(flat_logits.dtype)
    loss_cate = sigmoid_focal_loss(flat_logits, one_hot, alpha=focal_alpha, gamma=focal_gamma, reduction="sum")
    losses["loss_cate"] = loss_cate / (num_pos + 1) * focal_weight
    return losses


def _boxinst_mask_losses(
    pred_masks: Tensor,
    true_masks: Tensor,
    pos_index: Sequence[Tuple[int, Tensor]],
    targets: Sequence[dict],
    input_size: Tuple[int, int],
    feat_size: Tuple[int, int],
    similarity: Optional[Tensor],
    *,
    dice_weight: float,
    projection_weight: float,
    pairwise_weight: float,
    pairwise_factor: float | Tensor,
    tau: float,
    dilation: int,
    derived_dice_weight: float = 0.0,
) -> Dict[str, Tensor]:
    """Dice for the positives with real masks, BoxInst's terms for those with derived ones (plus, with
    ``derived_dice_weight`` > 0, that fraction of the Dice against their derived mask):
    ``pred_masks`` logits and ``true_masks`` [P, H', W'] of all positives, in ``pos_index`` order."""
    num_pos = len(pred_masks)
    device = pred_masks.device
    derived_of = [_derived_flags(t, device) for t in targets]
    derived = torch.cat([derived_of[img][index] for img, index in pos_index])  # bool[P]
    image_index = torch.cat([torch.full_like(index, img) for img, index in pos_index])
    img_boxes = [box_masks(t["boxes"], input_size, feat_size) if bool(flags.any()) else None
                 for t, flags in zip(targets, derived_of)]
    zeros = pred_masks.new_zeros((1,) + tuple(feat_size))
    boxes = torch.cat([img_boxes[img][index] if img_boxes[img] is not None else zeros.expand(len(index), -1, -1)
                       for img, index in pos_index])
    boxes = boxes * derived[:, None, None]  # real masks: no box pixels, so no pairwise term
    weight = derived.float()
    dice = dice_loss(pred_masks, true_masks)
    projection = projection_loss(pred_masks, boxes)
    if bool(derived.any()):
        if similarity is None:
            raise ModelError("mask_loss='boxinst' needs the colour similarity of the images with derived masks")
        pairwise = pairwise_loss(pred_masks, boxes, similarity, image_index, dilation=dilation, tau=tau)
    else:
        pairwise = pred_masks.new_zeros(num_pos) + pred_masks.sum() * 0.0
    return {
        "loss_ins": (dice * (1.0 - weight + weight * derived_dice_weight)).sum() / num_pos * dice_weight,
        "loss_box_proj": (projection * weight).sum() / num_pos * dice_weight * projection_weight,
        "loss_box_pair": (pairwise * weight).sum() / num_pos * dice_weight * pairwise_weight * pairwise_factor,
    }


def _derived_flags(target: dict, device) -> Tensor:
    """bool[N]: which instances of a target have a mask derived from their box (all False if unsaid)."""
    flags = target.get("mask_derived")
    if flags is None:
        return torch.zeros(len(target["boxes"]), dtype=torch.bool, device=device)
    return flags.to(device=device, dtype=torch.bool).reshape(-1)
