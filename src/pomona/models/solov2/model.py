"""SOLOv2 composed of injected parts, following torchvision's detection contract."""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import torch
import torch.nn as nn
from torch import Tensor
from torchvision.models.detection.transform import GeneralizedRCNNTransform

from pomona.errors import ModelError
from pomona.models.backbones import Backbone
from pomona.models.solov2.head import SOLOv2Head, head_strides
from pomona.models.solov2.losses import MASK_LOSSES, color_similarity, downsampled_lab, solov2_losses
from pomona.models.solov2.neck import FPNNeck, MaskFeatureBranch
from pomona.models.solov2.postprocess import PostprocessConfig, predict_batch
from pomona.models.solov2.targets import build_targets

__all__ = ["SOLOv2", "SOLOv2Network", "build_solov2", "ATTENTION_PLACES", "DEFAULT_GRIDS", "DEFAULT_SCALE_RANGES"]

DEFAULT_GRIDS = (40, 36, 24, 16, 12)
DEFAULT_SCALE_RANGES = ((1, 96), (48, 192), (96, 384), (192, 768), (384, 2048))
ATTENTION_PLACES = ("none", "mask_feature", "kernel", "both")

NetworkOutputs = Tuple[List[Tensor], List[Tensor], Tensor]


class SOLOv2Network(nn.Module):
    """The traceable part: normalised padded images ``[B, 3, H, W]`` ->
    ``(cate_logits: list [B, C, S_i, S_i], kernels: list [B, E, S_i, S_i], mask_feats [B, E, H/4, W/4])``.

    No data-dependent control flow, so it exports to ONNX at a fixed input size.
    """

    def __init__(self, backbone: Backbone, neck: FPNNeck, mask_branch: MaskFeatureBranch, head: SOLOv2Head):
        super().__init__()
        self.backbone = backbone
        self.neck = neck
        self.mask_branch = mask_branch
        self.head = head
        self.mask_levels = list(mask_branch.in_features)

    def forward(self, images: Tensor) -> NetworkOutputs:
        levels = self.neck(self.backbone(images))
        mask_feats = self.mask_branch([levels[name] for name in self.mask_levels])
        cate_logits, kernels = self.head(list(levels.values()), tuple(images.shape[-2:]))
        return cate_logits, kernels, mask_feats


class SOLOv2(nn.Module):
    """SOLOv2 (Wang et al. 2020) with optional Att-Blocks (the segmentation paper).

    Args:
        network: :class:`SOLOv2Network` (backbone, neck, mask-feature branch, head).
        transform: normalise / resize / pad (torchvision's ``GeneralizedRCNNTransform``).
        scale_ranges: per level (lower, upper) of sqrt(box area) in resized-image pixels.
        pos_scale: centre-region scale for positive cells.
        test_cfg: inference thresholds: a :class:`PostprocessConfig` or a mapping of its fields (so a
            config file can set them in ``model.kwargs.test_cfg``, e.g. ``{max_per_img: 200}``).
        dice_weight, focal_weight, focal_alpha, focal_gamma: loss settings.
        mask_loss: ``"dice"`` (SOLOv2) or ``"boxinst"``: instances whose target says
            ``mask_derived`` (a mask made from the box, e.g. an inscribed ellipse) train with
            BoxInst's projection and pairwise colour-affinity terms instead of Dice against that
            mask (:func:`~pomona.models.solov2.losses.solov2_losses`); the others keep Dice.
        boxinst_projection_weight, boxinst_pairwise_weight: weights of the two BoxInst terms (both
            also times ``dice_weight``, like the Dice they replace).
        boxinst_theta, boxinst_tau, boxinst_dilation: colour similarity
            ``exp(-||lab_i - lab_j|| / theta)`` of a pixel and its 8 neighbours at ``dilation`` on
            the mask-feature grid; pairs below ``tau`` are left out.
        boxinst_derived_dice_weight: keep this fraction of the Dice against the derived mask beside
            BoxInst's terms (0: BoxInst alone); the derived shape then anchors the extent while the
            colour term shapes the outline.
        boxinst_warmup_iters: the pairwise term ramps in linearly over this many training
            iterations (BoxInst: 10k); the model counts its training forwards in the buffer
            ``boxinst_iter`` (in the state dict, so a resumed run continues the ramp).

    ``forward(images: list[Tensor[3, H, W]] in 0..1, targets=None)``: losses ``loss_ins`` and
    ``loss_cate`` (with ``boxinst`` also ``loss_box_proj`` and ``loss_box_pair``) in training,
    else one dict per image (boxes, labels 1-based, scores, masks float32[N, 1, H, W]) at the
    original image size.
    """

    def __init__(
        self,
        network: SOLOv2Network,
        transform: GeneralizedRCNNTransform,
        *,
        scale_ranges: Sequence[Tuple[float, float]] = DEFAULT_SCALE_RANGES,
        pos_scale: float = 0.2,
        test_cfg: Optional[Union[PostprocessConfig, Mapping[str, Any]]] = None,
        dice_weight: float = 3.0,
        focal_weight: float = 1.0,
        focal_alpha: float = 0.25,
        focal_gamma: float = 2.0,
        mask_loss: str = "dice",
        boxinst_projection_weight: float = 1.0,
        boxinst_pairwise_weight: float = 1.0,
        boxinst_theta: float = 2.0,
        boxinst_tau: float = 0.3,
        boxinst_dilation: int = 2,
        boxinst_warmup_iters: int = 500,
        boxinst_derived_dice_weight: float = 0.0,
    ):
        super().__init__()
        self.network = network
        self.transform = transform
        if len(scale_ranges) != len(network.head.num_grids):
            raise ModelError(f"{len(scale_ranges)} scale ranges for {len(network.head.num_grids)} grids")
        self.scale_ranges = tuple(tuple(r) for r in scale_ranges)
        self.pos_scale = pos_scale
        if isinstance(test_cfg, Mapping):
            fields = {f.name for f in dataclasses.fields(PostprocessConfig)}
            unknown = sorted(set(test_cfg) - fields)
            if unknown:
                raise ModelError(f"unknown test_cfg keys {unknown}; known: {', '.join(sorted(fields))}")
            test_cfg = PostprocessConfig(**dict(test_cfg))
        self.test_cfg = test_cfg or PostprocessConfig()
        self.loss_cfg = dict(dice_weight=dice_weight, focal_weight=focal_weight, focal_alpha=focal_alpha,
                             focal_gamma=focal_gamma)
        _check_mask_loss(mask_loss, boxinst_projection_weight, boxinst_pairwise_weight, boxinst_theta,
                         boxinst_tau, boxinst_dilation, boxinst_warmup_iters)
        if not 0.0 <= float(boxinst_derived_dice_weight):
            raise ModelError(f"boxinst_derived_dice_weight must be >= 0, got {boxinst_derived_dice_weight}")
        self.mask_loss = mask_loss
        if mask_loss == "boxinst":
            self.loss_cfg.update(mask_loss=mask_loss, boxinst_projection_weight=float(boxinst_projection_weight),
                                 boxinst_pairwise_weight=float(boxinst_pairwise_weight),
                                 boxinst_tau=float(boxinst_tau), boxinst_dilation=int(boxinst_dilation),
                                 boxinst_derived_dice_weight=float(boxinst_derived_dice_weight))
            self.boxinst_theta = float(boxinst_theta)
            self.boxinst_warmup_iters = int(boxinst_warmup_iters)
            # Only this loss has the buffer: state dicts of Dice models stay as they were.
            self.register_buffer("boxinst_iter", torch.zeros((), dtype=torch.int64))
        # A head that runs on its levels unresized (the edge head) says its strides itself.
        head_own = getattr(network.head, "strides", None)
        self.strides = (list(head_own) if head_own is not None
                        else head_strides([spec.stride for spec in network.neck.output_shape().values()]))

    @property
    def num_classes(self) -> int:
        return self.network.head.num_classes

    def forward(self, images: List[Tensor], targets: Optional[List[Dict[str, Tensor]]] = None):
        self._check_inputs(images, targets)
        original_sizes = [tuple(img.shape[-2:]) for img in images]
        image_list, targets = self.transform(images, targets)
        input_size = tuple(image_list.tensors.shape[-2:])
        cate_logits, kernels, mask_feats = self.network(image_list.tensors)
        if self.training:
            level_targets = build_targets(
                targets, num_grids=self.network.head.grid_shapes(input_size), scale_ranges=self.scale_ranges,
                input_size=input_size, pos_scale=self.pos_scale, num_classes=self.num_classes,
            )
            extra = self._boxinst_inputs(image_list, targets, mask_feats) if self.mask_loss == "boxinst" else {}
            return solov2_losses(cate_logits, kernels, mask_feats, level_targets, targets, input_size,
                                 num_classes=self.num_classes, strides=self.strides, **self.loss_cfg, **extra)
        return predict_batch(
            cate_logits, kernels, mask_feats, strides=self.strides, input_size=input_size,
            image_sizes=image_list.image_sizes, original_sizes=original_sizes, cfg=self.test_cfg,
        )

    def _boxinst_inputs(self, image_list, targets, mask_feats: Tensor) -> dict:
        """Counts this training iteration; the pairwise warm-up factor and, when a target has a
        derived mask, the colour similarity of the input at the mask-feature size."""
        with torch.no_grad():
            self.boxinst_iter += 1
            warmup = self.boxinst_warmup_iters
            factor = (self.boxinst_iter.float() / warmup).clamp(max=1.0) if warmup > 0 else 1.0
            similarity = None
            if any(bool(t["mask_derived"].any()) for t in targets if "mask_derived" in t):
                lab, valid = downsampled_lab(image_list.tensors, image_list.image_sizes, self.transform.image_mean,
                                             self.transform.image_std, tuple(mask_feats.shape[-2:]))
                similarity = color_similarity(lab, valid, dilation=self.loss_cfg["boxinst_dilation"],
                                              theta=self.boxinst_theta)
        return {"color_similarity": similarity, "pairwise_factor": factor}

    def _check_inputs(self, images, targets) -> None:
        if not isinstance(images, (list, tuple)) or not images:
            raise ModelError("SOLOv2 expects a non-empty list of image tensors [3, H, W]")
        for img in images:
            if not isinstance(img, Tensor) or img.dim() != 3 or img.shape[0] != 3:
                raise ModelError(f"SOLOv2 expects image tensors [3, H, W], got {getattr(img, 'shape', type(img))}")
        from pomona.models.input_size import check_images_fit

        check_images_fit(images, self.transform, training=self.training)
        if self.training:
            if targets is None or len(targets) != len(images):
                raise ModelError("training SOLOv2 needs one target dict per image")
            for target in targets:
                missing = {"boxes", "labels", "masks"} - set(target)
                if missing:
                    raise ModelError(f"SOLOv2 targets need boxes, labels and masks; missing {sorted(missing)}")
                derived = target.get("mask_derived")
                if derived is not None and (not isinstance(derived, Tensor) or derived.numel() != len(target["boxes"])):
                    raise ModelError(f"target mask_derived must be a bool tensor with one entry per box "
                                     f"({len(target['boxes'])}), got {getattr(derived, 'shape', type(derived))}")


def _check_mask_loss(mask_loss, projection_weight, pairwise_weight, theta, tau, dilation, warmup_iters) -> None:
    if mask_loss not in MASK_LOSSES:
        raise ModelError(f"mask_loss must be one of {', '.join(MASK_LOSSES)}, got {mask_loss!r}")
    numbers = dict(boxinst_projection_weight=projection_weight, boxinst_pairwise_weight=pairwise_weight,
                   boxinst_theta=theta, boxinst_tau=tau, boxinst_dilation=dilation,
                   boxinst_warmup_iters=warmup_iters)
    for name, value in numbers.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ModelError(f"{name} must be a number, got {value!r}")
    if projection_weight < 0 or pairwise_weight < 0:
        raise ModelError(f"boxinst weights must be >= 0, got projection {projection_weight}, "
                         f"pairwise {pairwise_weight}")
    if not theta > 0:
        raise ModelError(f"boxinst_theta must be > 0, got {theta}")
    if not 0 < tau <= 1:
        raise ModelError(f"boxinst_tau must be in (0, 1] (it thresholds a colour similarity), got {tau}")
    if int(dilation) != dilation or dilation < 1:
        raise ModelError(f"boxinst_dilation must be a positive integer, got {dilation}")
    if int(warmup_iters) != warmup_iters or warmup_iters < 0:
        raise ModelError(f"boxinst_warmup_iters must be an integer >= 0, got {warmup_iters}")


def build_solov2(
    backbone: Backbone,
    *,
    num_classes: int = 1,
    attention: str = "none",
    fpn_channels: int = 256,
    mask_feat_channels: int = 128,
    mask_out_channels: int = 256,
    head_channels: int = 512,
    head_convs: int = 4,
    num_grids: Sequence[int] = DEFAULT_GRIDS,
    mask_attention_kernel: int = 31,
    kernel_attention_kernel: Optional[int] = None,
    attention_mid_channels: int = 1,
    num_groups: int = 32,
    position_prior: bool = False,
    grid_reference: Optional[int] = None,
    min_size=800,
    max_size: int = 1333,
    image_mean: Optional[Sequence[float]] = None,
    image_std: Optional[Sequence[float]] = None,
    **kwargs,
) -> SOLOv2:
    """Compose SOLOv2 around ``backbone``; every channel and stride comes from its contract.

    Args:
        attention: where the paper's Att-Blocks go: ``none``, ``mask_feature``, ``kernel``, ``both``.
        mask_attention_kernel: K of the strip attention in the mask-feature branch.
        kernel_attention_kernel: K in the kernel branch (None: 2 * max(num_grids) - 1, whole axis).
        min_size, max_size: resize (shorter side, cap on the longer side), int or tuple of ints
            for multi-scale training.
        image_mean, image_std: override the backbone's normalisation.
        position_prior: add the quadratic position prior to every dynamic mask (see
            :class:`~pomona.models.solov2.head.SOLOv2Head`); not part of SOLOv2 or the paper.
        grid_reference: None (SOLOv2: S x S grids at any input) or the input side at which
            ``num_grids`` hold, grids then following the input size (see the head).
        **kwargs: :class:`SOLOv2` options (scale_ranges, pos_scale, test_cfg, loss weights, mask_loss
            and the ``boxinst_*`` settings).
    """
    if attention not in ATTENTION_PLACES:
        raise ModelError(f"attention must be one of {', '.join(ATTENTION_PLACES)}, got {attention!r}")
    neck = FPNNeck(backbone.output_shape(), fpn_channels)
    levels = neck.output_shape()
    if len(num_grids) != len(levels):
        raise ModelError(f"{len(num_grids)} grids for {len(levels)} neck levels ({', '.join(levels)})")
    mask_levels = {name: spec for name, spec in list(levels.items())[:-1]}  # all but the pooled extra level
    mask_branch = MaskFeatureBranch(
        mask_levels, feat_channels=mask_feat_channels, out_channels=mask_out_channels,
        attention=attention in ("mask_feature", "both"), attention_kernel_size=mask_attention_kernel,
        attention_mid_channels=attention_mid_channels, num_groups=num_groups,
    )
    head = SOLOv2Head(
        fpn_channels, num_classes, mask_branch.out_channels, num_grids, feat_channels=head_channels,
        num_convs=head_convs, attention=attention in ("kernel", "both"),
        attention_kernel_size=kernel_attention_kernel, attention_mid_channels=attention_mid_channels,
        num_groups=num_groups, position_prior=position_prior, grid_reference=grid_reference,
    )
    for module in mask_branch.modules():
        if isinstance(module, nn.Conv2d):
            nn.init.normal_(module.weight, std=0.01)
    transform = GeneralizedRCNNTransform(
        min_size, max_size,
        list(image_mean if image_mean is not None else backbone.pixel_mean),
        list(image_std if image_std is not None else backbone.pixel_std),
        size_divisible=backbone.size_divisibility,
    )
    return SOLOv2(SOLOv2Network(backbone, neck, mask_branch, head), transform, **kwargs)
