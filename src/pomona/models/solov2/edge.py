"""pomona's edge SOLOv2 for CPUs: SOLOv2's principles in fewer, larger ops that fold at export.

What stays SOLOv2 (Wang et al. 2020): every cell of a location grid predicts a category score and a
dynamic 1x1 mask kernel; masks are ``sigmoid(kernel * mask features)``; training uses SOLOv2's
targets and losses (:mod:`.targets`, :mod:`.losses`), inference its maskness and Matrix NMS
(:mod:`.postprocess`). The paper's Att-Block stays an option (``attention``).

What changes, and why (from the profile of ``solov2_lite0_att`` on CPUs: a head of five grids and
~100 small ops that costs the same at any input size, bilinear upsampling and GroupNorm on 1/4-scale
maps that are slow in bf16, and memory-bound depthwise convs):

* **Neck**: torchvision's FPN on C3..C5 only (no P2, no pooled P6), narrow (``fpn_channels``), with
  BatchNorm after every conv, which :func:`pomona.inference.fuse_conv_bn` and the ONNX runtimes
  fold into the convs. Its top-down path upsamples by nearest neighbour.
* **Grids**: the head runs on the FPN maps themselves -- a grid cell is a feature pixel of the
  level (``H/s x W/s`` cells, stride ``s``), so no level is resampled to an ``S x S`` grid and a cell
  keeps its size in pixels at any input size (the head's cost follows the input size, as the
  backbone's does). ``num_grids`` are the grid sides at a ``grid_reference`` x ``grid_reference``
  input, as for :class:`~.head.SOLOv2Head` with a ``grid_reference``. Which levels the head uses is
  chosen for fruit sizes: apples of AppleBBCH81 have ``sqrt(w h)`` 23-64 px (5th-95th percentile)
  at a 640x480 input and 12-32 px at 320x240, i.e. 1.5 to 8 cells at stride 8 and 0.75 to 4 at
  stride 16: levels P3 + P4 cover both sizes; P5 (stride 32) only serves larger fruit or close-ups.
  The default scale ranges split the AppleBBCH81 training boxes into equal shares per level at the
  default 640x480 input (:func:`pomona.ops.levels.derive_scale_ranges`, which ``pomona data info``
  reports as "levels auto"); train at another input size with ``scale_ranges: auto``.
* **Head**: one tower for kernels and categories (SOLOv2 has two), its convs shared across levels
  with a BatchNorm per level (levels differ in statistics; each level's BatchNorm folds into its own
  copy of the conv at export), ReLU, then a 3x3 kernel and a 3x3 category output conv.
* **Mask features**: at 1/4 of the input, from P3 (which carries P4 and P5 through the FPN's
  top-down path) and C2: a 3x3 conv on P3 + coordinates at 1/8, a 1x1 conv to 4x the channels and
  a pixel shuffle to 1/4 (no bilinear upsampling), a 1x1 lateral from C2 added, a 3x3 conv (or a
  1x1 conv to E as in SOLOv2's branch, ``mask_out_kernel=1``: the 3x3 64 -> 64 conv at 1/4 is 1.42
  of the branch's 2.17 GFLOP at 640x480). Every norm is a BatchNorm that folds away (no GroupNorm on
  large maps).
* **Cost** at 640x480 (``solov2_edge_p34``, 10.44 GFLOP): backbone 4.46, neck 1.13, mask branch
  2.17, head 2.69. ``solov2_edge_p34_slim`` (``head_channels=64``, ``mask_out_kernel=1``) brings the
  head to 1.57 and the branch to 0.92: 8.07 GFLOP, under YOLOv8n-seg's 8.51.

Parts: :class:`EdgeFPN`, :class:`EdgeMaskBranch`, :class:`EdgeSOLOv2Head`, :class:`EdgeSOLOv2Network`
(the traceable part, same outputs as :class:`~.model.SOLOv2Network`), composed by
:func:`build_solov2_edge` into a :class:`~.model.SOLOv2` (same training, inference and export).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from typing import List, Mapping, Optional, Sequence, Tuple

import torch
import torch.nn as nn
from torch import Tensor
from torchvision.models.detection.transform import GeneralizedRCNNTransform
from torchvision.ops import Conv2dNormActivation, FeaturePyramidNetwork

from pomona.errors import ModelError
from pomona.models.attention import StripSpatialAttention
from pomona.models.backbones import Backbone, FeatureSpec
from pomona.models.solov2.head import grid_shapes, init_head_weights
from pomona.models.solov2.losses import PRIOR_TERMS
from pomona.models.solov2.model import ATTENTION_PLACES, SOLOv2
from pomona.models.solov2.neck import coordinate_channels

__all__ = ["EdgeFPN", "EdgeMaskBranch", "EdgeSOLOv2Head", "EdgeSOLOv2Network", "build_solov2_edge",
           "conv_bn_relu"]


def conv_bn_relu(in_channels: int, out_channels: int, kernel_size: int = 3, *, relu: bool = True) -> nn.Sequential:
    """Conv (no bias) -> BatchNorm [-> ReLU] as one ``nn.Sequential`` (torchvision's
    ``Conv2dNormActivation``), the layout :func:`pomona.inference.fuse_conv_bn` and
    :func:`pomona.inference.fusion.fuse_conv_activation` fold into one conv."""
    return Conv2dNormActivation(in_channels, out_channels, kernel_size, norm_layer=nn.BatchNorm2d,
                                activation_layer=nn.ReLU if relu else None)


class EdgeFPN(nn.Module):
    """torchvision's FPN with BatchNorm over the backbone levels it is given (no extra level).

    Args:
        input_shape: the backbone levels to use, fine to coarse (e.g. ``c3..c5``).
        out_channels: FPN width.

    ``forward(feats) -> OrderedDict{"p3": ..., "p5": ...}``, named ``p{log2(stride)}``.
    """

    def __init__(self, input_shape: Mapping[str, FeatureSpec], out_channels: int = 96):
        super().__init__()
        self.in_features = list(input_shape)
        self.fpn = FeaturePyramidNetwork([spec.channels for spec in input_shape.values()], out_channels,
                                         norm_layer=nn.BatchNorm2d)
        self._output_shape = OrderedDict(
            (f"p{int(math.log2(spec.stride))}", FeatureSpec(out_channels, spec.stride)) for spec in input_shape.values()
        )

    def output_shape(self) -> "OrderedDict[str, FeatureSpec]":
        return OrderedDict(self._output_shape)

    def forward(self, feats: Mapping[str, Tensor]) -> "OrderedDict[str, Tensor]":
        outs = self.fpn(OrderedDict((name, feats[name]) for name in self.in_features))
        return OrderedDict(zip(self._output_shape, outs.values()))


class EdgeMaskBranch(nn.Module):
    """Mask features at twice the resolution of ``level`` (1/4 from P3), without resampling ops.

    ``level`` + 2 coordinate channels -> 3x3 conv-BN-ReLU [-> Att-Block's strip attention] -> 1x1
    conv-BN-ReLU to 4x channels -> pixel shuffle (2x) -> + 1x1 conv-BN of ``skip`` -> ReLU -> 3x3
    (or 1x1, ``out_kernel``) conv-BN-ReLU to ``out_channels`` (E, the dynamic-kernel length).

    Args:
        in_channels: channels of the level (FPN width); skip_channels: of the skip feature (C2).
        feat_channels: width of the branch; out_channels: E.
        out_kernel: kernel size of the last conv, 3 or 1. At 1/4 of the input a 3x3 64 -> 64 conv is
            most of the branch's cost (1.42 of its 2.17 GFLOP at 640x480); 1 ends the branch in a 1x1
            conv to E as SOLOv2's mask-feature branch does (9x cheaper; the 3x3 convs before it at
            1/8 and the pixel shuffle still give each pixel spatial context).
        attention: gate the 1/8-scale features with the paper's strip attention.
        attention_kernel_size, attention_mid_channels: its K and squeezed channels.

    Shape: ``forward([B, F, H/8, W/8], [B, S, H/4, W/4]) -> [B, E, H/4, W/4]``.
    """

    def __init__(self, in_channels: int, skip_channels: int, *, feat_channels: int = 64, out_channels: int = 64,
                 out_kernel: int = 3, attention: bool = False, attention_kernel_size: int = 31,
                 attention_mid_channels: int = 1):
        super().__init__()
        if out_kernel not in (1, 3):
            raise ModelError(f"the mask branch's last conv must be 3x3 or 1x1 (out_kernel 3 or 1), got {out_kernel!r}")
        self.out_channels = out_channels
        self.reduce = conv_bn_relu(in_channels + 2, feat_channels, 3)
        self.attention = (StripSpatialAttention(feat_channels, attention_kernel_size, attention_mid_channels)
                          if attention else nn.Identity())
        self.expand = conv_bn_relu(feat_channels, 4 * feat_channels, 1)
        self.shuffle = nn.PixelShuffle(2)
        self.skip = conv_bn_relu(skip_channels, feat_channels, 1, relu=False)
        self.act = nn.ReLU(inplace=True)
        self.out = conv_bn_relu(feat_channels, out_channels, out_kernel)

    def forward(self, level: Tensor, skip: Tensor) -> Tensor:
        x = self.attention(self.reduce(torch.cat([level, coordinate_channels(level)], 1)))
        x = self.shuffle(self.expand(x))
        height, width = skip.shape[-2:]
        if tuple(x.shape[-2:]) != (height, width):  # odd sizes: 2 * ceil(n / 8) can exceed ceil(n / 4)
            x = x[..., :height, :width]
        return self.out(self.act(x + self.skip(skip)))


class EdgeSOLOv2Head(nn.Module):
    """One tower for SOLOv2's kernels and categories, shared by the levels, on their native grids.

    Each level's map (``H/s x W/s``: one grid cell per feature pixel) + 2 coordinate channels goes
    through ``num_convs`` 3x3 convs (weights shared by the levels, a BatchNorm per level, ReLU; with
    ``attention`` each is an Att-Block: the paper's strip attention after it), then a 3x3 conv to
    the E-long kernels (+6 with the position prior) and a 3x3 conv to C category logits.

    Args:
        in_channels: FPN width.
        num_classes: foreground categories (sigmoid outputs).
        kernel_channels: E (= mask-feature channels).
        strides: the strides of the levels it is given.
        grid_reference: input side at which ``num_grids`` (``grid_reference / stride``) hold.
        feat_channels: tower width; num_convs: tower depth.
        attention, attention_kernel_size, attention_mid_channels: Att-Blocks in the tower (K
            default: ``2 * max(num_grids) - 1``, the whole axis at the reference input).
        prior_prob: initial foreground probability of the category output.
        position_prior: 6 more kernel entries per cell for the quadratic position prior (see
            :class:`~.head.SOLOv2Head`).

    ``forward(level feats, input_size) -> (cate_logits: list [B, C, H/s, W/s], kernels: list [B, E, H/s, W/s])``.
    """

    def __init__(self, in_channels: int, num_classes: int, kernel_channels: int, strides: Sequence[int], *,
                 grid_reference: int = 640, feat_channels: int = 96, num_convs: int = 2, attention: bool = False,
                 attention_kernel_size: Optional[int] = None, attention_mid_channels: int = 1,
                 prior_prob: float = 0.01, position_prior: bool = False):
        super().__init__()
        if num_classes < 1:
            raise ModelError(f"num_classes must be at least 1, got {num_classes}")
        if num_convs < 1:
            raise ModelError(f"the edge head needs at least one tower conv, got num_convs={num_convs}")
        if int(grid_reference) < 1 or any(int(grid_reference) % int(s) for s in strides):
            raise ModelError(f"grid_reference must be a multiple of every level stride {list(strides)}, "
                             f"got {grid_reference}")
        self.num_classes = num_classes
        self.strides = tuple(int(s) for s in strides)
        self.grid_reference = int(grid_reference)
        self.num_grids = tuple(self.grid_reference // s for s in self.strides)
        k = attention_kernel_size if attention_kernel_size is not None else 2 * max(self.num_grids) - 1
        convs = [nn.Conv2d(in_channels + 2 if i == 0 else feat_channels, feat_channels, 3, padding=1, bias=False)
                 for i in range(num_convs)]
        gates = [StripSpatialAttention(feat_channels, k, attention_mid_channels) if attention else None
                 for _ in range(num_convs)]
        towers = []
        for _ in self.strides:
            blocks: List[nn.Module] = []
            for conv, gate in zip(convs, gates):
                blocks.append(nn.Sequential(conv, nn.BatchNorm2d(feat_channels), nn.ReLU(inplace=True)))
                if gate is not None:
                    blocks.append(gate)
            towers.append(nn.Sequential(*blocks))
        self.towers = nn.ModuleList(towers)
        self.position_prior = bool(position_prior)
        self.kernel_out = nn.Conv2d(feat_channels, kernel_channels + (PRIOR_TERMS if position_prior else 0), 3,
                                    padding=1)
        self.cate_out = nn.Conv2d(feat_channels, num_classes, 3, padding=1)
        init_head_weights(convs + [self.kernel_out, self.cate_out], self.cate_out, self.kernel_out,
                          prior_prob=prior_prob, position_prior=self.position_prior)

    def grid_shapes(self, input_size: Optional[Tuple[int, int]] = None) -> List[Tuple[int, int]]:
        """(rows, cols) of every level's grid for a padded input of ``input_size`` (H, W)."""
        return grid_shapes(self.num_grids, self.grid_reference, input_size)

    def forward(self, feats: Sequence[Tensor], input_size: Optional[Tuple[int, int]] = None
                ) -> Tuple[List[Tensor], List[Tensor]]:
        if len(feats) != len(self.towers):
            raise ModelError(f"the head has {len(self.towers)} levels but got {len(feats)}")
        cate_logits, kernels = [], []
        grids = self.grid_shapes(input_size) if input_size is not None else [tuple(x.shape[-2:]) for x in feats]
        for x, tower, grid in zip(feats, self.towers, grids):
            if tuple(x.shape[-2:]) != tuple(grid):
                raise ModelError(f"a level of {tuple(x.shape[-2:])} cells does not match its grid {tuple(grid)}; "
                                 "inputs must be padded to a multiple of the backbone's size divisibility")
            x = tower(torch.cat([x, coordinate_channels(x)], 1))
            kernels.append(self.kernel_out(x))
            cate_logits.append(self.cate_out(x))
        return cate_logits, kernels


class EdgeSOLOv2Network(nn.Module):
    """The traceable part of the edge SOLOv2: normalised padded images ``[B, 3, H, W]`` ->
    ``(cate_logits: list [B, C, H/s, W/s], kernels: list [B, E, H/s, W/s], mask_feats [B, E, H/4, W/4])``,
    the outputs of :class:`~.model.SOLOv2Network`.

    Args:
        backbone: gives ``skip_feature`` and the levels ``neck`` reads.
        neck: :class:`EdgeFPN`; mask_branch: :class:`EdgeMaskBranch`; head: :class:`EdgeSOLOv2Head`.
        head_levels: the neck levels the head runs on, fine to coarse.
        mask_level: the neck level the mask branch starts from; skip_feature: the backbone level
            it adds at twice that resolution.
    """

    def __init__(self, backbone: Backbone, neck: EdgeFPN, mask_branch: EdgeMaskBranch, head: EdgeSOLOv2Head, *,
                 head_levels: Sequence[str], mask_level: str = "p3", skip_feature: str = "c2"):
        super().__init__()
        self.backbone = backbone
        self.neck = neck
        self.mask_branch = mask_branch
        self.head = head
        self.head_levels = list(head_levels)
        self.mask_level = mask_level
        self.skip_feature = skip_feature

    def forward(self, images: Tensor):
        feats = self.backbone(images)
        levels = self.neck(feats)
        mask_feats = self.mask_branch(levels[self.mask_level], feats[self.skip_feature])
        cate_logits, kernels = self.head([levels[name] for name in self.head_levels], tuple(images.shape[-2:]))
        return cate_logits, kernels, mask_feats


def build_solov2_edge(
    backbone: Backbone,
    *,
    num_classes: int = 1,
    head_levels: Sequence[str] = ("p3", "p4"),
    attention: str = "none",
    fpn_channels: int = 96,
    head_channels: int = 96,
    head_convs: int = 2,
    mask_feat_channels: int = 64,
    mask_out_channels: int = 64,
    mask_out_kernel: int = 3,
    grid_reference: int = 640,
    mask_attention_kernel: int = 31,
    kernel_attention_kernel: Optional[int] = None,
    attention_mid_channels: int = 1,
    position_prior: bool = False,
    min_size=480,
    max_size: int = 640,
    image_mean: Optional[Sequence[float]] = None,
    image_std: Optional[Sequence[float]] = None,
    **kwargs,
) -> SOLOv2:
    """Compose the edge SOLOv2 around ``backbone`` (which must give ``c2..c5``).

    Args:
        head_levels: FPN levels (of ``p3``, ``p4``, ``p5``) the head runs on, fine to coarse.
        attention: where the paper's Att-Blocks go: ``none``, ``mask_feature``, ``kernel`` (the
            head's tower), ``both``.
        fpn_channels, head_channels, head_convs, mask_feat_channels, mask_out_channels: widths and
            depth (``mask_out_channels`` is E, the dynamic-kernel length).
        mask_out_kernel: kernel size (3 or 1) of the mask branch's last conv (:class:`EdgeMaskBranch`).
        grid_reference: the input side at which ``num_grids`` are reported (grids follow the input).
        min_size, max_size: the transform's resize (default: a 640x480 frame at its size).
        **kwargs: :class:`~.model.SOLOv2` options (``scale_ranges`` -- one per head level --,
            ``pos_scale``, ``test_cfg``, loss settings).
    """
    if attention not in ATTENTION_PLACES:
        raise ModelError(f"attention must be one of {', '.join(ATTENTION_PLACES)}, got {attention!r}")
    shape = backbone.output_shape()
    missing = {"c2", "c3", "c4", "c5"} - set(shape)
    if missing:
        raise ModelError(f"the edge SOLOv2 needs backbone levels c2..c5; missing {sorted(missing)}")
    neck = EdgeFPN(OrderedDict((name, shape[name]) for name in ("c3", "c4", "c5")), fpn_channels)
    levels = neck.output_shape()
    unknown = [name for name in head_levels if name not in levels]
    if unknown or not head_levels or len(set(head_levels)) != len(head_levels):
        raise ModelError(f"head_levels must be distinct levels of {', '.join(levels)}, got {list(head_levels)}")
    head_levels = sorted(head_levels, key=lambda name: levels[name].stride)
    mask_branch = EdgeMaskBranch(
        fpn_channels, shape["c2"].channels, feat_channels=mask_feat_channels, out_channels=mask_out_channels,
        out_kernel=mask_out_kernel, attention=attention in ("mask_feature", "both"),
        attention_kernel_size=mask_attention_kernel, attention_mid_channels=attention_mid_channels,
    )
    head = EdgeSOLOv2Head(
        fpn_channels, num_classes, mask_out_channels, [levels[name].stride for name in head_levels],
        grid_reference=grid_reference, feat_channels=head_channels, num_convs=head_convs,
        attention=attention in ("kernel", "both"), attention_kernel_size=kernel_attention_kernel,
        attention_mid_channels=attention_mid_channels, position_prior=position_prior,
    )
    transform = GeneralizedRCNNTransform(
        min_size, max_size,
        list(image_mean if image_mean is not None else backbone.pixel_mean),
        list(image_std if image_std is not None else backbone.pixel_std),
        size_divisible=backbone.size_divisibility,
    )
    network = EdgeSOLOv2Network(backbone, neck, mask_branch, head, head_levels=head_levels)
    return SOLOv2(network, transform, **kwargs)
