"""Backbones: torchvision trunks exposed as named multi-scale features.

The contract every backbone follows (detectron2-like, so heads size themselves)::

    backbone = build_backbone("resnet50", weights_path=None)
    feats = backbone(images)            # OrderedDict{"c2": Tensor[B, C2, H/4, W/4], ..., "c5": ...}
    backbone.output_shape()             # {"c2": FeatureSpec(channels=256, stride=4), ...}
    backbone.pixel_mean, backbone.pixel_std   # the input normalisation that goes with the weights

Feature names are ``c2``..``c5`` (stride ``2**i`` for ``ci``), ordered from fine to coarse.
Channels and strides are measured by one dry run at construction, so no number is written
twice. Images go in normalised with ``pixel_mean``/``pixel_std`` (0..1 input scale).

Weights: torchvision models are always built with ``weights=None`` (nothing is downloaded);
``weights_path`` names a local state dict of the full torchvision classification model (its
classifier keys may be present or absent), loaded with ``torch.load(weights_only=True)``.
Without it the trunk is randomly initialised and one warning line says so.

New backbones register with :func:`register_backbone` and usually wrap a sequential trunk in
:class:`StagedBackbone`.
"""

from __future__ import annotations

import logging
import os
from collections import OrderedDict
from typing import Callable, Dict, List, Mapping, NamedTuple, Optional, Sequence, Tuple, Union

import torch
import torch.nn as nn
import torchvision
from torch import Tensor

from pomona.errors import CheckpointError, ModelError
from pomona.utils.io import torch_load_refusal

__all__ = [
    "FeatureSpec",
    "Backbone",
    "StagedBackbone",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "register_backbone",
    "build_backbone",
    "list_backbones",
    "load_state_dict_file",
    "tiny_convnet",
]

logger = logging.getLogger("pomona.models")

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

PathLike = Union[str, "os.PathLike[str]"]


class FeatureSpec(NamedTuple):
    """Shape of one named feature map: channels and stride relative to the input image."""

    channels: int
    stride: int


class Backbone(nn.Module):
    """Base class: ``forward(x: Tensor[B,3,H,W]) -> OrderedDict[str, Tensor[B,C,H/s,W/s]]``.

    Subclasses set ``_output_shape`` (an ordered ``{name: FeatureSpec}``), ``pixel_mean`` and
    ``pixel_std``. ``norm_eval=True`` keeps every BatchNorm in eval mode during training (small
    detection batches make batch statistics useless; affine parameters still train).
    """

    pixel_mean: Tuple[float, float, float] = IMAGENET_MEAN
    pixel_std: Tuple[float, float, float] = IMAGENET_STD

    def __init__(self, norm_eval: bool = True):
        super().__init__()
        self.norm_eval = norm_eval
        self._output_shape: "OrderedDict[str, FeatureSpec]" = OrderedDict()

    def output_shape(self) -> "OrderedDict[str, FeatureSpec]":
        """``{name: FeatureSpec(channels, stride)}`` from fine to coarse."""
        return OrderedDict(self._output_shape)

    @property
    def feature_info(self) -> "OrderedDict[str, FeatureSpec]":
        return self.output_shape()

    @property
    def out_features(self) -> List[str]:
        return list(self._output_shape)

    @property
    def out_channels(self) -> List[int]:
        return [spec.channels for spec in self._output_shape.values()]

    @property
    def size_divisibility(self) -> int:
        """Inputs padded to a multiple of this keep every level aligned."""
        return max(spec.stride for spec in self._output_shape.values())

    def train(self, mode: bool = True) -> "Backbone":
        super().train(mode)
        if mode and self.norm_eval:
            for module in self.modules():
                if isinstance(module, nn.modules.batchnorm._BatchNorm):
                    module.eval()
        return self

    def _measure_output_shape(self, probe_size: int = 64) -> "OrderedDict[str, FeatureSpec]":
        """One dry run on a zero image gives channels and strides of every named output."""
        was_training = self.training
        self.eval()
        with torch.no_grad():
            feats = self.forward(torch.zeros(1, 3, probe_size, probe_size))
        self.train(was_training)
        shape = OrderedDict()
        for name, feat in feats.items():
            shape[name] = FeatureSpec(channels=int(feat.shape[1]), stride=probe_size // int(feat.shape[-1]))
        return shape


class StagedBackbone(Backbone):
    """A sequential trunk whose outputs after chosen children are returned by name.

    Args:
        trunk: an ``nn.Sequential`` (e.g. torchvision ``efficientnet_v2_s().features``).
        return_after: ``{feature_name: index of the child after which it is taken}``.
        pixel_mean, pixel_std: normalisation the trunk's weights expect (0..1 input scale).
    """

    def __init__(
        self,
        trunk: nn.Sequential,
        return_after: Mapping[str, int],
        *,
        pixel_mean: Sequence[float] = IMAGENET_MEAN,
        pixel_std: Sequence[float] = IMAGENET_STD,
        norm_eval: bool = True,
    ):
        super().__init__(norm_eval=norm_eval)
        last = max(return_after.values())
        if last >= len(trunk):
            raise ModelError(f"return_after index {last} is beyond the trunk's {len(trunk)} children")
        # Children after the last returned one are dropped: they would cost parameters for nothing.
        self.body = nn.Sequential(*list(trunk.children())[: last + 1])
        self._return_at = {index: name for name, index in return_after.items()}
        self.pixel_mean = tuple(float(v) for v in pixel_mean)
        self.pixel_std = tuple(float(v) for v in pixel_std)
        self._output_shape = self._measure_output_shape()

    def forward(self, x: Tensor) -> "OrderedDict[str, Tensor]":
        out: "OrderedDict[str, Tensor]" = OrderedDict()
        for index, block in enumerate(self.body):
            x = block(x)
            if index in self._return_at:
                out[self._return_at[index]] = x
        return out


# ----------------------------------------------------------------------------- weights


def load_state_dict_file(path: PathLike) -> Dict[str, Tensor]:
    """Read a state dict from ``path`` with ``torch.load(weights_only=True)``.

    Accepts a bare state dict or a checkpoint dict holding one under ``state_dict``/``model``.
    Raises :class:`CheckpointError` naming the file when it is missing or not a state dict.
    """
    if not os.path.isfile(path):
        raise CheckpointError("weights file does not exist", path)
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle/zip errors of every kind
        raise CheckpointError(f"cannot read weights ({type(exc).__name__}: {torch_load_refusal(exc)})", path) from None
    for key in ("state_dict", "model"):
        if isinstance(obj, dict) and isinstance(obj.get(key), dict):
            obj = obj[key]
    if not isinstance(obj, dict) or not all(isinstance(v, Tensor) for v in obj.values()):
        raise CheckpointError("file does not hold a state dict of tensors", path)
    return obj


def _load_into(model: nn.Module, path: Optional[PathLike], name: str, ignore_prefixes: Sequence[str]) -> None:
    """Load ``path`` into ``model`` (strict except ``ignore_prefixes``), or warn once about random init."""
    if path is None:
        logger.warning("backbone %s: no weights_path given, using random initialisation", name)
        return
    state = load_state_dict_file(path)
    state = {k: v for k, v in state.items() if not k.startswith(tuple(ignore_prefixes))}
    own = model.state_dict()
    missing = [k for k in own if k not in state and not k.startswith(tuple(ignore_prefixes))]
    unexpected = [k for k in state if k not in own]
    if missing or unexpected:
        raise CheckpointError(
            f"weights do not fit backbone {name}: {len(missing)} missing keys (e.g. {missing[:3]}), "
            f"{len(unexpected)} unexpected keys (e.g. {unexpected[:3]})",
            path,
        )
    bad = [k for k in state if state[k].shape != own[k].shape]
    if bad:
        raise CheckpointError(f"weights do not fit backbone {name}: wrong shapes for {bad[:3]}", path)
    model.load_state_dict(state, strict=False)
    logger.info("backbone %s: loaded weights from %s", name, os.fspath(path))


# ----------------------------------------------------------------------------- registry

_BACKBONES: Dict[str, Callable[..., Backbone]] = {}


def register_backbone(name: str) -> Callable[[Callable[..., Backbone]], Callable[..., Backbone]]:
    def decorator(fn: Callable[..., Backbone]) -> Callable[..., Backbone]:
        if name in _BACKBONES and _BACKBONES[name] is not fn:
            raise ModelError(f"backbone name {name!r} is registered twice")
        _BACKBONES[name] = fn
        return fn

    return decorator


# Modules elsewhere that register backbones (they import this one), imported on first lookup.
_BACKBONE_MODULES = ("pomona.models.efficientnet_lite",)


def _load_backbone_modules() -> None:
    import importlib

    for module in _BACKBONE_MODULES:
        importlib.import_module(module)


def list_backbones() -> List[str]:
    _load_backbone_modules()
    return sorted(_BACKBONES)


def build_backbone(name: str, *, weights_path: Optional[PathLike] = None, **kwargs) -> Backbone:
    """Build the backbone registered as ``name``.

    Args:
        name: e.g. ``"resnet50"``, ``"resnet18"``, ``"efficientnet_v2_s"``, ``"mobilenet_v3_large"``.
        weights_path: local state dict of the torchvision model; ``None`` = random init.
        **kwargs: builder options, e.g. ``norm_eval``, ``frozen_stages``.
    """
    _load_backbone_modules()
    if name not in _BACKBONES:
        raise ModelError(f"unknown backbone {name!r}; known backbones: {', '.join(list_backbones())}")
    return _BACKBONES[name](weights_path=weights_path, **kwargs)


def _freeze(modules: Sequence[nn.Module]) -> None:
    for module in modules:
        for param in module.parameters():
            param.requires_grad_(False)


def _resnet(arch: str, weights_path, norm_eval: bool, frozen_stages: int) -> StagedBackbone:
    net = getattr(torchvision.models, arch)(weights=None)
    _load_into(net, weights_path, arch, ignore_prefixes=("fc.",))
    stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool)
    trunk = nn.Sequential(stem, net.layer1, net.layer2, net.layer3, net.layer4)
    backbone = StagedBackbone(trunk, {"c2": 1, "c3": 2, "c4": 3, "c5": 4}, norm_eval=norm_eval)
    # frozen_stages=1 (mmdetection's SOLOv2 default) freezes the stem and layer1; params still count.
    _freeze(list(backbone.body)[: frozen_stages + 1] if frozen_stages >= 0 else [])
    return backbone


@register_backbone("resnet50")
def resnet50(*, weights_path=None, norm_eval: bool = True, frozen_stages: int = 1) -> StagedBackbone:
    """ResNet-50 C2..C5 (256/512/1024/2048 channels, strides 4..32), regular BatchNorm."""
    return _resnet("resnet50", weights_path, norm_eval, frozen_stages)


@register_backbone("resnet18")
def resnet18(*, weights_path=None, norm_eval: bool = True, frozen_stages: int = -1) -> StagedBackbone:
    """ResNet-18 C2..C5 (64/128/256/512 channels) for CPU variants."""
    return _resnet("resnet18", weights_path, norm_eval, frozen_stages)


@register_backbone("efficientnet_v2_s")
def efficientnet_v2_s(
    *, weights_path=None, norm_eval: bool = True, stochastic_depth_prob: float = 0.0
) -> StagedBackbone:
    """torchvision EfficientNetV2-S ``features`` (all 20.18M params): C2..C5 = 48/64/160/1280 channels.

    C5 is taken after the final 1x1 conv (``features[7]``, 1280 channels) so the whole ``features``
    module is used, as the paper's parameter budget implies.
    """
    net = torchvision.models.efficientnet_v2_s(weights=None, stochastic_depth_prob=stochastic_depth_prob)
    _load_into(net, weights_path, "efficientnet_v2_s", ignore_prefixes=("classifier.",))
    return StagedBackbone(net.features, {"c2": 2, "c3": 3, "c4": 5, "c5": 7}, norm_eval=norm_eval)


@register_backbone("mobilenet_v3_large")
def mobilenet_v3_large(*, weights_path=None, norm_eval: bool = True) -> StagedBackbone:
    """torchvision MobileNetV3-Large ``features``: C2..C5 = 24/40/112/960 channels."""
    net = torchvision.models.mobilenet_v3_large(weights=None)
    _load_into(net, weights_path, "mobilenet_v3_large", ignore_prefixes=("classifier.",))
    return StagedBackbone(net.features, {"c2": 3, "c3": 6, "c4": 12, "c5": 16}, norm_eval=norm_eval)


@register_backbone("tiny_convnet")
def tiny_convnet(*, weights_path=None, norm_eval: bool = False, widths: Sequence[int] = (16, 32, 48, 64, 96)) -> StagedBackbone:
    """Five stages of (stride-2 3x3 conv, 3x3 conv), ~0.3M params, for tests and smoke runs only."""
    layers: List[nn.Module] = []
    in_ch = 3
    for width in widths:
        layers.append(nn.Sequential(
            nn.Conv2d(in_ch, width, 3, 2, 1, bias=False), nn.BatchNorm2d(width), nn.ReLU(inplace=True),
            nn.Conv2d(width, width, 3, 1, 1, bias=False), nn.BatchNorm2d(width), nn.ReLU(inplace=True),
        ))
        in_ch = width
    trunk = nn.Sequential(*layers)
    _load_into(trunk, weights_path, "tiny_convnet", ignore_prefixes=())
    return StagedBackbone(trunk, {"c2": 1, "c3": 2, "c4": 3, "c5": 4}, norm_eval=norm_eval)
