"""YOLACT's traceable network: FPN P3-P7, the shared prediction head, the protonet, the semantic head."""

from __future__ import annotations

import math
from collections import OrderedDict
from typing import List, Mapping, NamedTuple, Sequence, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor
from torchvision.ops.feature_pyramid_network import FeaturePyramidNetwork, LastLevelP6P7

from pomona.errors import ModelError
from pomona.models.backbones import Backbone, FeatureSpec

__all__ = ["YOLACTNeck", "YOLACTHead", "ProtoNet", "YOLACTNetwork", "NetworkOutputs"]


class NetworkOutputs(NamedTuple):
    """What :class:`YOLACTNetwork` returns; anchors ``A`` are ordered level, row, column, anchor shape."""

    cls_logits: Tensor  #: [B, A, C + 1] softmax logits, background first
    box_deltas: Tensor  #: [B, A, 4] encoded against the anchors (BoxCoder weights 10, 10, 5, 5)
    coefficients: Tensor  #: [B, A, K] mask coefficients in (-1, 1) (tanh)
    prototypes: Tensor  #: [B, K, H/4, W/4] prototype masks (ReLU), from P3
    semantic_logits: Tensor  #: [B, C, H/8, W/8] the training-only semantic segmentation on P3


class YOLACTNeck(nn.Module):
    """torchvision's FPN on C3-C5 plus P6 and P7 by stride-2 3x3 convs, P6 taken from C5.

    P6 from C5 (torchvision's ``LastLevelP6P7(C5 channels, ...)``, mmdetection's
    ``add_extra_convs="on_input"``) is the configuration whose parameter count the segmentation
    paper's Table 2 gives (34.73M); the original YOLACT code takes P6 from P5 (30.60M: a 256- instead of a
    2048-channel input to the P6 conv). torchvision upsamples the top-down path with nearest
    neighbours (YOLACT: bilinear) and puts a ReLU between P6 and P7 (mmdetection: none).

    Args:
        input_shape: the backbone's ``output_shape()``; its last three entries are used (C3-C5).
        out_channels: FPN width (256).

    ``forward(feats) -> OrderedDict{"p3": ..., "p7": ...}``.
    """

    def __init__(self, input_shape: Mapping[str, FeatureSpec], out_channels: int = 256):
        super().__init__()
        if len(input_shape) < 3:
            raise ModelError(f"YOLACT needs three backbone levels (C3-C5), the backbone gives {list(input_shape)}")
        used = list(input_shape.items())[-3:]
        self.in_features = [name for name, _ in used]
        strides = [spec.stride for _, spec in used]
        self.level_names = [f"p{int(math.log2(s))}" for s in strides]
        self.fpn = FeaturePyramidNetwork([spec.channels for _, spec in used], out_channels,
                                         extra_blocks=LastLevelP6P7(used[-1][1].channels, out_channels))
        strides += [2 * strides[-1], 4 * strides[-1]]
        self._output_shape = OrderedDict((f"p{int(math.log2(s))}", FeatureSpec(out_channels, s)) for s in strides)
        self.num_extra = 2

    def output_shape(self) -> "OrderedDict[str, FeatureSpec]":
        return OrderedDict(self._output_shape)

    def grid_sizes(self, input_size: Tuple[int, int]) -> List[Tuple[int, int]]:
        """(h, w) of every level for a padded input ``input_size`` (a multiple of the C5 stride):
        the backbone levels divide it exactly, each stride-2 conv (kernel 3, padding 1) halves rounding up."""
        height, width = (int(v) for v in input_size)
        specs = list(self._output_shape.values())
        sizes = [(height // s.stride, width // s.stride) for s in specs[: -self.num_extra]]
        for _ in range(self.num_extra):
            sizes.append((-(-sizes[-1][0] // 2), -(-sizes[-1][1] // 2)))
        return sizes

    def forward(self, feats: Mapping[str, Tensor]) -> "OrderedDict[str, Tensor]":
        out = self.fpn(OrderedDict((name, feats[key]) for name, key in zip(self.level_names, self.in_features)))
        return OrderedDict(zip(self._output_shape, out.values()))


class YOLACTHead(nn.Module):
    """The prediction head shared by all levels: a 3x3 conv + ReLU, then three 3x3 convs giving,
    per anchor, ``C + 1`` class logits, 4 box deltas and ``K`` tanh mask coefficients.

    ``forward(levels: list of [B, in_channels, h_i, w_i]) -> (cls [B, A, C + 1], box [B, A, 4], coef [B, A, K])``
    with ``A = sum_i h_i w_i num_anchors``.
    """

    def __init__(self, in_channels: int, num_classes: int, num_anchors: int, num_prototypes: int,
                 feat_channels: int = 256, num_convs: int = 1):
        super().__init__()
        self.num_classes, self.num_anchors, self.num_prototypes = num_classes, num_anchors, num_prototypes
        layers: List[nn.Module] = []
        for index in range(num_convs):
            layers += [nn.Conv2d(in_channels if index == 0 else feat_channels, feat_channels, 3, padding=1),
                       nn.ReLU(inplace=True)]
        self.tower = nn.Sequential(*layers)
        channels = feat_channels if num_convs else in_channels
        self.cls_out = nn.Conv2d(channels, num_anchors * (num_classes + 1), 3, padding=1)
        self.box_out = nn.Conv2d(channels, num_anchors * 4, 3, padding=1)
        self.coef_out = nn.Conv2d(channels, num_anchors * num_prototypes, 3, padding=1)
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.xavier_uniform_(module.weight)
                nn.init.zeros_(module.bias)

    @staticmethod
    def _flatten(x: Tensor, per_anchor: int) -> Tensor:
        """[B, A_l * k, h, w] -> [B, h * w * A_l, k] (row, column, anchor order, as the anchors)."""
        return x.permute(0, 2, 3, 1).reshape(x.shape[0], -1, per_anchor)

    def forward(self, levels: Sequence[Tensor]) -> Tuple[Tensor, Tensor, Tensor]:
        cls, box, coef = [], [], []
        for level in levels:
            x = self.tower(level)
            cls.append(self._flatten(self.cls_out(x), self.num_classes + 1))
            box.append(self._flatten(self.box_out(x), 4))
            coef.append(self._flatten(self.coef_out(x), self.num_prototypes))
        return torch.cat(cls, 1), torch.cat(box, 1), torch.tanh(torch.cat(coef, 1))


class ProtoNet(nn.Module):
    """YOLACT's protonet on P3: ``convs_before`` 3x3 convs + ReLU, 2x bilinear upsampling,
    ``convs_after`` 3x3 convs + ReLU, a 1x1 conv to ``num_prototypes`` channels, ReLU.

    ``[B, in_channels, h, w] -> [B, K, 2h, 2w]`` (stride 4 from P3's 8).
    """

    def __init__(self, in_channels: int, channels: int = 256, num_prototypes: int = 32, convs_before: int = 3,
                 convs_after: int = 1):
        super().__init__()

        def convs(n: int, first_in: int) -> nn.Sequential:
            layers: List[nn.Module] = []
            for index in range(n):
                layers += [nn.Conv2d(first_in if index == 0 else channels, channels, 3, padding=1),
                           nn.ReLU(inplace=True)]
            return nn.Sequential(*layers)

        self.before = convs(convs_before, in_channels)
        self.after = convs(convs_after, channels if convs_before else in_channels)
        last_in = channels if (convs_before or convs_after) else in_channels
        self.out = nn.Conv2d(last_in, num_prototypes, 1)
        self.num_prototypes = num_prototypes

    def forward(self, x: Tensor) -> Tensor:
        x = self.before(x)
        x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
        return F.relu(self.out(self.after(x)))


class YOLACTNetwork(nn.Module):
    """The traceable part of YOLACT: normalised padded images ``[B, 3, H, W]`` (H, W multiples of
    the backbone's size divisibility) -> :class:`NetworkOutputs`. No data-dependent control flow,
    so it exports to ONNX at a fixed input size; anchors depend only on that size.
    """

    def __init__(self, backbone: Backbone, neck: YOLACTNeck, head: YOLACTHead, protonet: ProtoNet,
                 semantic_head: nn.Conv2d):
        super().__init__()
        self.backbone = backbone
        self.neck = neck
        self.head = head
        self.protonet = protonet
        self.semantic_head = semantic_head
        self.proto_level = next(iter(neck.output_shape()))  # P3

    @property
    def size_divisibility(self) -> int:
        return self.backbone.size_divisibility

    @property
    def proto_stride(self) -> int:
        return self.neck.output_shape()[self.proto_level].stride // 2

    def forward(self, images: Tensor) -> NetworkOutputs:
        levels = self.neck(self.backbone(images))
        cls_logits, box_deltas, coefficients = self.head(list(levels.values()))
        p3 = levels[self.proto_level]
        return NetworkOutputs(cls_logits, box_deltas, coefficients, self.protonet(p3), self.semantic_head(p3))
