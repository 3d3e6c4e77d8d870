"""Named SOLOv2 builders (registered with :func:`pomona.models.register_model`).

Every builder takes ``num_classes`` (foreground categories, default 1), ``weights_path`` (a local
state dict for the backbone; None = random init), ``backbone_kwargs`` (a dict for the backbone
builder) and any :func:`build_solov2` option as keywords.
"""

from __future__ import annotations

from typing import Optional

from pomona.errors import ModelError
from pomona.models.backbones import build_backbone
from pomona.models.registry import register_model
from pomona.models.solov2.model import SOLOv2, build_solov2

__all__ = [
    "solov2_r50",
    "solov2_effv2s",
    "solov2_effv2s_att",
    "solov2_effv2s_att_mask",
    "solov2_effv2s_att_kernel",
    "solov2_r18_lite",
    "solov2_mbv3_att",
    "solov2_tiny",
    "solov2_edge_p34",
    "solov2_edge_p34_att",
    "solov2_edge_p345",
    "solov2_edge_p34_slim",
    "EDGE_SCALE_RANGES",
]

# CPU variants: narrower heads, fewer stacked convs, a smaller input.
_LITE = dict(fpn_channels=128, mask_feat_channels=64, mask_out_channels=128, head_channels=128, head_convs=2,
             min_size=480, max_size=640)
CPU_HEAD_DEFAULTS = _LITE  # public name for other families' CPU variants (e.g. EfficientNet-Lite)


def _build(backbone_name: str, *, num_classes: int, weights_path, backbone_kwargs: Optional[dict] = None,
           defaults: Optional[dict] = None, **kwargs) -> SOLOv2:
    """``backbone_kwargs`` go to the backbone builder (e.g. ``norm_eval``, ``frozen_stages``)."""
    options = dict(defaults or {})
    options.update(kwargs)
    backbone = build_backbone(backbone_name, weights_path=weights_path, **(backbone_kwargs or {}))
    return build_solov2(backbone, num_classes=num_classes, **options)


@register_model("solov2_r50")
def solov2_r50(*, num_classes: int = 1, weights_path=None, **kwargs) -> SOLOv2:
    """SOLOv2-R50 (the paper's baseline, 46.23M params with one class)."""
    return _build("resnet50", num_classes=num_classes, weights_path=weights_path, **kwargs)


@register_model("solov2_effv2s")
def solov2_effv2s(*, num_classes: int = 1, weights_path=None, **kwargs) -> SOLOv2:
    """SOLOv2 with an EfficientNetV2-S backbone (ablation row "+EfficientNetV2")."""
    return _build("efficientnet_v2_s", num_classes=num_classes, weights_path=weights_path, **kwargs)


@register_model("solov2_effv2s_att")
def solov2_effv2s_att(*, num_classes: int = 1, weights_path=None, **kwargs) -> SOLOv2:
    """The paper's improved SOLOv2: EfficientNetV2-S + Att-Blocks in both branches."""
    kwargs.setdefault("attention", "both")
    return _build("efficientnet_v2_s", num_classes=num_classes, weights_path=weights_path, **kwargs)


@register_model("solov2_effv2s_att_mask")
def solov2_effv2s_att_mask(*, num_classes: int = 1, weights_path=None, **kwargs) -> SOLOv2:
    """Ablation row: EfficientNetV2-S + Att-Blocks in the mask-feature branch only."""
    kwargs.setdefault("attention", "mask_feature")
    return _build("efficientnet_v2_s", num_classes=num_classes, weights_path=weights_path, **kwargs)


@register_model("solov2_effv2s_att_kernel")
def solov2_effv2s_att_kernel(*, num_classes: int = 1, weights_path=None, **kwargs) -> SOLOv2:
    """Ablation row: EfficientNetV2-S + Att-Blocks in the kernel branch only."""
    kwargs.setdefault("attention", "kernel")
    return _build("efficientnet_v2_s", num_classes=num_classes, weights_path=weights_path, **kwargs)


@register_model("solov2_r18_lite")
def solov2_r18_lite(*, num_classes: int = 1, weights_path=None, **kwargs) -> SOLOv2:
    """CPU variant: ResNet-18, 128-channel FPN and heads with 2 convs, 480/640 input."""
    return _build("resnet18", num_classes=num_classes, weights_path=weights_path, defaults=_LITE, **kwargs)


@register_model("solov2_mbv3_att")
def solov2_mbv3_att(*, num_classes: int = 1, weights_path=None, **kwargs) -> SOLOv2:
    """CPU variant with the paper's Att-Blocks in both branches on MobileNetV3-Large."""
    kwargs.setdefault("attention", "both")
    return _build("mobilenet_v3_large", num_classes=num_classes, weights_path=weights_path, defaults=_LITE,
                  **kwargs)


@register_model("solov2_tiny")
def solov2_tiny(*, num_classes: int = 1, weights_path=None, **kwargs) -> SOLOv2:
    """For tests and smoke runs only: a ~0.2M-param SOLOv2 (tiny trunk, 32 channels, grids 12..4, 128 px)."""
    defaults = dict(fpn_channels=32, mask_feat_channels=32, mask_out_channels=32, head_channels=32, head_convs=2,
                    num_groups=8, num_grids=(12, 10, 8, 6, 4), mask_attention_kernel=15, min_size=128, max_size=128)
    return _build("tiny_convnet", num_classes=num_classes, weights_path=weights_path, defaults=defaults, **kwargs)


# ----------------------------------------------------------------------------- edge SOLOv2 (CPUs)
#: Scale ranges that split the AppleBBCH81 training boxes into equal shares per head level at the
#: edge builders' default 640x480 input (``pomona.ops.levels.derive_scale_ranges`` of their
#: ``sqrt(w h)``: 23.5 / 44.3 / 64.2 px at the 5th / 50th / 95th percentile).
EDGE_SCALE_RANGES = {
    2: ((1.0, 55.4), (35.5, 2048.0)),
    3: ((1.0, 48.6), (31.1, 62.2), (39.8, 2048.0)),
}


def _build_edge(default_levels, *, num_classes: int, weights_path, pretrained: Optional[bool],
                backbone_kwargs: Optional[dict], **kwargs) -> SOLOv2:
    from pomona.models.solov2.edge import build_solov2_edge

    head_levels = tuple(kwargs.pop("head_levels", default_levels))
    if "scale_ranges" not in kwargs:
        if len(head_levels) not in EDGE_SCALE_RANGES:
            raise ModelError(f"no default scale ranges for {len(head_levels)} head levels; give scale_ranges "
                             "(one per level, or 'auto' in a training config)")
        kwargs["scale_ranges"] = EDGE_SCALE_RANGES[len(head_levels)]
    backbone = build_backbone("efficientnet_lite0", weights_path=weights_path, pretrained=pretrained,
                              **(backbone_kwargs or {}))
    return build_solov2_edge(backbone, num_classes=num_classes, head_levels=head_levels, **kwargs)


@register_model("solov2_edge_p34")
def solov2_edge_p34(*, num_classes: int = 1, weights_path=None, pretrained: Optional[bool] = None,
                    backbone_kwargs: Optional[dict] = None, **kwargs) -> SOLOv2:
    """pomona's edge SOLOv2 for CPUs: Lite0, a narrow FPN, one shared head on P3 + P4, no resampling ops.

    EfficientNet-Lite0 (C2-C5), a 96-channel BatchNorm FPN on C3-C5.

    3,590,881 parameters with one class (2,958,848 of them in the backbone).
    The head runs on the P3 and P4 maps themselves (one grid cell per feature pixel: 80x60 + 40x30
    cells at 640x480), with two 96-channel 3x3 convs shared by both levels and a BatchNorm per level;
    64-channel mask features at 1/4 by a pixel shuffle of P3 plus a C2 lateral
    (:mod:`pomona.models.solov2.edge`). Scale ranges from AppleBBCH81's training boxes at 640x480
    (:data:`EDGE_SCALE_RANGES`). ``weights_path`` is a backbone state dict; ``pretrained`` (None: the
    ``pomona[pretrained]`` ImageNet weights when installed) and ``backbone_kwargs`` go to the
    EfficientNet-Lite backbone; ``**kwargs`` to :func:`~pomona.models.solov2.edge.build_solov2_edge`.
    """
    return _build_edge(("p3", "p4"), num_classes=num_classes, weights_path=weights_path, pretrained=pretrained,
                       backbone_kwargs=backbone_kwargs, **kwargs)


@register_model("solov2_edge_p34_att")
def solov2_edge_p34_att(*, num_classes: int = 1, weights_path=None, pretrained: Optional[bool] = None,
                        backbone_kwargs: Optional[dict] = None, **kwargs) -> SOLOv2:
    """As solov2_edge_p34 with the paper's Att-Blocks in the head's tower and the mask branch.

    3,591,844 parameters with one class: 963 more, in the strip attentions.
    """
    kwargs.setdefault("attention", "both")
    return _build_edge(("p3", "p4"), num_classes=num_classes, weights_path=weights_path, pretrained=pretrained,
                       backbone_kwargs=backbone_kwargs, **kwargs)


@register_model("solov2_edge_p345")
def solov2_edge_p345(*, num_classes: int = 1, weights_path=None, pretrained: Optional[bool] = None,
                     backbone_kwargs: Optional[dict] = None, **kwargs) -> SOLOv2:
    """As solov2_edge_p34 with a third head level, P5 (stride 32), for larger fruit or close-ups.

    3,591,265 parameters with one class: 384 more, in the head's BatchNorms for P5.
    """
    return _build_edge(("p3", "p4", "p5"), num_classes=num_classes, weights_path=weights_path,
                       pretrained=pretrained, backbone_kwargs=backbone_kwargs, **kwargs)


@register_model("solov2_edge_p34_slim")
def solov2_edge_p34_slim(*, num_classes: int = 1, weights_path=None, pretrained: Optional[bool] = None,
                         backbone_kwargs: Optional[dict] = None, **kwargs) -> SOLOv2:
    """pomona's default edge design: solov2_edge_p34 with a 64-channel head tower and a 1x1 last mask conv.

    Chosen as the default at equal training budget (``benchmarks/README.md``, "The edge designs at
    equal budget"): AppleBBCH81 val box AP50 84.5 after 3 epochs, against YOLOv8n-seg's 65.0 and
    solov2_lite0_att's 86.4 on the same images, in 21.6 training minutes against its 44.1 (both
    shared the cores with other jobs: upper bounds).
    Recipe: ``configs/applebbch81_solov2_edge_slim.yaml``.

    3,464,833 parameters with one class: 126,048 fewer. 8.07 GFLOP at 640x480 (solov2_edge_p34:
    10.44; YOLOv8n-seg: 8.51), 2.15 at 320x256 (2.78): the two costs after the backbone's 4.46 --
    the head's tower on the 80x60 P3 grid (head 2.69 -> 1.57 GFLOP) and the mask branch's 3x3
    64 -> 64 conv at 1/4 scale (branch 2.17 -> 0.92) -- made cheaper (``head_channels=64``;
    ``mask_out_kernel=1``: the 1x1 conv to E that SOLOv2's mask-feature branch ends in).
    """
    kwargs.setdefault("head_channels", 64)
    kwargs.setdefault("mask_out_kernel", 1)
    return _build_edge(("p3", "p4"), num_classes=num_classes, weights_path=weights_path, pretrained=pretrained,
                       backbone_kwargs=backbone_kwargs, **kwargs)
