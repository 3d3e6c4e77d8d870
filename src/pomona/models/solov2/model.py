"""SOLOv2 composed of injected parts, following torchvision's detection contract."""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import torch.nn as nn
from torch import Tensor
from torchvision.models.detection.transform import GeneralizedRCNNTransform

from pomona.errors import ModelError
from pomona.models.backbones import Backbone
from pomona.models.solov2.head import SOLOv2Head, head_strides
from pomona.models.solov2.losses import solov2_losses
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
        cate_logits, kernels = self.head(list(levels.values()))
        return cate_logits, kernels, mask_feats


class SOLOv2(nn.Module):
    """SOLOv2 (Wang et al. 2020) with optional Att-Blocks (the segmentation paper).

    Args:
        network: :class:`SOLOv2Network` (backbone, neck, mask-feature branch, head).
        transform: normalise / resize / pad (torchvision's ``GeneralizedRCNNTransform``).
        scale_ranges: per level (lower, upper) of sqrt(box area) in resized-image pixels.
        pos_scale: centre-region scale for positive cells.
        test_cfg: inference thresholds.
        dice_weight, focal_weight, focal_alpha, focal_gamma: loss settings.

    ``forward(images: list[Tensor[3, H, W]] in 0..1, targets=None)``: losses ``loss_ins`` and
    ``loss_cate`` in training, else one dict per image (boxes, labels 1-based, scores, masks
    float32[N, 1, H, W]) at the original image size.
    """

    def __init__(
        self,
        network: SOLOv2Network,
        transform: GeneralizedRCNNTransform,
        *,
        scale_ranges: Sequence[Tuple[float, float]] = DEFAULT_SCALE_RANGES,
        pos_scale: float = 0.2,
        test_cfg: Optional[PostprocessConfig] = None,
        dice_weight: float = 3.0,
        focal_weight: float = 1.0,
        focal_alpha: float = 0.25,
        focal_gamma: float = 2.0,
    ):
        super().__init__()
        self.network = network
        self.transform = transform
        if len(scale_ranges) != len(network.head.num_grids):
            raise ModelError(f"{len(scale_ranges)} scale ranges for {len(network.head.num_grids)} grids")
        self.scale_ranges = tuple(tuple(r) for r in scale_ranges)
        self.pos_scale = pos_scale
        self.test_cfg = test_cfg or PostprocessConfig()
        self.loss_cfg = dict(dice_weight=dice_weight, focal_weight=focal_weight, focal_alpha=focal_alpha,
                             focal_gamma=focal_gamma)
        self.strides = head_strides([spec.stride for spec in network.neck.output_shape().values()])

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
                targets, num_grids=self.network.head.num_grids, scale_ranges=self.scale_ranges,
                input_size=input_size, pos_scale=self.pos_scale, num_classes=self.num_classes,
            )
            return solov2_losses(cate_logits, kernels, mask_feats, level_targets, targets, input_size,
                                 num_classes=self.num_classes, **self.loss_cfg)
        return predict_batch(
            cate_logits, kernels, mask_feats, strides=self.strides, input_size=input_size,
            image_sizes=image_list.image_sizes, original_sizes=original_sizes, cfg=self.test_cfg,
        )

    def _check_inputs(self, images, targets) -> None:
        if not isinstance(images, (list, tuple)) or not images:
            raise ModelError("SOLOv2 expects a non-empty list of image tensors [3, H, W]")
        for img in images:
            if not isinstance(img, Tensor) or img.dim() != 3 or img.shape[0] != 3:
                raise ModelError(f"SOLOv2 expects image tensors [3, H, W], got {getattr(img, 'shape', type(img))}")
        if self.training:
            if targets is None or len(targets) != len(images):
                raise ModelError("training SOLOv2 needs one target dict per image")
            for target in targets:
                missing = {"boxes", "labels", "masks"} - set(target)
                if missing:
                    raise ModelError(f"SOLOv2 targets need boxes, labels and masks; missing {sorted(missing)}")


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
        **kwargs: :class:`SOLOv2` options (scale_ranges, pos_scale, test_cfg, loss weights).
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
        num_groups=num_groups, position_prior=position_prior,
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
