"""The network input size as one setting: parse it, read it off a model, change it.

Every detector here resizes its input with torchvision's ``GeneralizedRCNNTransform``
(``model.transform``): the shorter image side goes to ``min_size`` unless the longer side would
then exceed ``max_size``. ``pomona train/val/predict/demo --input-size`` set both:

* ``640``: ``min_size = max_size = 640``, i.e. the longer side is at most 640 (a 640x480 frame
  runs at 640x480, a square tile at 640x640);
* ``WxH`` (``640x480``): ``min_size = min(W, H)``, ``max_size = max(W, H)``.

A checkpoint records the size its model was trained at (``input_size``, written by
:func:`pomona.engine.checkpoint.save_checkpoint`, and ``model_kwargs``); the model rebuilt from it
runs at that size unless :func:`set_input_size` changes it. The inference paths
(:func:`pomona.inference.prepare_inference`) copy the transform when they are built, so set the
size first (or on the prepared model, which has the same ``transform``).
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, Optional, Sequence, Tuple, Union

import torch.nn as nn

from pomona.errors import ConfigError, ModelError

__all__ = ["MIN_INPUT_SIZE", "MIN_RESIZED_SIDE", "resized_size", "check_image_fits", "check_images_fit",
           "parse_input_size", "find_transform", "input_size_of", "set_input_size",
           "describe_input_size"]

#: The coarsest backbone stride; a smaller input has no pixel left on the coarsest level.
MIN_INPUT_SIZE = 32
_KEYS = ("min_size", "max_size")
#: Each image side must keep at least this many pixels after the model's resize. The finest feature
#: map of every model here (SOLOv2's mask features, the R-CNN's P2 level) has 1/4 of the input's
#: resolution, so a thinner image has not one feature row (or column) of its own; torchvision's
#: resize fails outright where a side would round to 0 px (a 10000x10 image at input size 320).
MIN_RESIZED_SIDE = 4


def resized_size(height: int, width: int, min_size: int, max_size: int) -> Tuple[int, int]:
    """``(height, width)`` after torchvision's ``GeneralizedRCNNTransform`` resize: the shorter side
    to ``min_size`` unless the longer side would exceed ``max_size``, each side rounded down."""
    import math

    scale = min(float(min_size) / min(height, width), float(max_size) / max(height, width))
    return int(math.floor(height * scale)), int(math.floor(width * scale))


def check_image_fits(height: int, width: int, min_size: int, max_size: int, source: Any = None) -> None:
    """Raise a :class:`ModelError` (naming ``source``) for an image the model cannot take at the input
    size ``(min_size, max_size)``: no pixels, or a side under :data:`MIN_RESIZED_SIDE` px after the
    resize, i.e. an aspect ratio beyond ``max_size / MIN_RESIZED_SIDE`` (80:1 at input size 320)."""
    height, width = int(height), int(width)
    if height < 1 or width < 1:
        raise ModelError(f"the image is {width}x{height} px: it has no pixels", source)
    new_h, new_w = resized_size(height, width, min_size, max_size)
    if min(new_h, new_w) < MIN_RESIZED_SIDE:
        ratio = max(height, width) / min(height, width)
        raise ModelError(
            f"the image is {width}x{height} px (aspect ratio {ratio:.0f}:1); at the model's input size (shorter "
            f"side {min_size}, longer side at most {max_size}) it would shrink to {new_w}x{new_h} px, and the model "
            f"needs at least {MIN_RESIZED_SIDE} px a side (aspect ratio at most "
            f"{max_size / MIN_RESIZED_SIDE:.0f}:1 at this size): crop or split the image, or use a larger "
            "--input-size", source)


def check_images_fit(images: Sequence[Any], transform: Any, training: bool = False, source: Any = None) -> None:
    """:func:`check_image_fits` for each image tensor ``[..., H, W]`` at the sizes ``transform`` (a
    ``GeneralizedRCNNTransform``) resizes to: in eval mode its last ``min_size`` choice, in
    training its smallest one (any choice may be drawn)."""
    if transform is None or not hasattr(transform, "min_size") or getattr(transform, "fixed_size", None):
        return
    choices = transform.min_size if isinstance(transform.min_size, (list, tuple)) else (transform.min_size,)
    min_size = min(choices) if training else choices[-1]
    for img in images:
        height, width = (int(v) for v in img.shape[-2:])
        check_image_fits(height, width, min_size, transform.max_size, source)


def _positive(value: Any, text: Any, source: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"input size must be whole pixels, got {text!r} (e.g. 640 or 640x480)", source)
    if value < MIN_INPUT_SIZE:
        raise ConfigError(f"input size must be at least {MIN_INPUT_SIZE} px, got {text!r}", source)
    return value


def parse_input_size(text: Union[str, int], source: str = "--input-size") -> Tuple[int, int]:
    """``"640"`` -> ``(640, 640)``; ``"WxH"`` -> ``(min(W, H), max(W, H))``: ``(min_size, max_size)``.

    Raises:
        ConfigError: naming ``source``, for anything else (``0``, ``abc``, ``640x``, ``1x2x3``).
    """
    parts = str(text).strip().lower().split("x")
    if len(parts) not in (1, 2) or not all(p.strip().isdigit() for p in parts):
        raise ConfigError(f"input size must be N (shorter side N, longer side at most N) or WIDTHxHEIGHT, "
                          f"e.g. 640 or 640x480; got {str(text)!r}", source)
    sides = [_positive(int(p), text, source) for p in parts]
    return min(sides), max(sides)


def find_transform(model: Any) -> Optional[nn.Module]:
    """The resize transform of a model, a DDP wrapper or a prepared inference model, else None."""
    for holder in (model, getattr(model, "module", None), getattr(model, "model", None)):
        transform = getattr(holder, "transform", None)
        if transform is not None and hasattr(transform, "min_size") and hasattr(transform, "max_size"):
            return transform
    return None


def input_size_of(model: Any) -> Optional[Dict[str, Any]]:
    """``{"min_size", "max_size"}`` the model runs at in eval mode (None: it has no resize transform).

    A multi-scale model (``min_size`` a tuple) evaluates at the last choice; the choices are
    added as ``train_min_sizes``.
    """
    transform = find_transform(model)
    if transform is None:
        return None
    choices = transform.min_size if isinstance(transform.min_size, (list, tuple)) else (transform.min_size,)
    out: Dict[str, Any] = {"min_size": int(choices[-1]), "max_size": int(transform.max_size)}
    if len(choices) > 1:
        out["train_min_sizes"] = [int(v) for v in choices]
    return out


def set_input_size(model: nn.Module, min_size: Union[None, int, Sequence[int]] = None,
                   max_size: Optional[int] = None) -> nn.Module:
    """Make a built model resize to ``min_size`` / ``max_size`` (None keeps the model's own;
    ``min_size`` may be a sequence of multi-scale training choices).

    Changes the transform and the registry identity (``pomona_kwargs``) the model carries, so a
    checkpoint saved afterwards records the new size. Works on a model, its DDP wrapper and a
    model prepared by :func:`pomona.inference.prepare_inference`. Returns ``model``.

    Raises:
        ModelError: the model has no resize transform (``model.transform.min_size/max_size``).
    """
    transform = find_transform(model)
    if transform is None:
        name = getattr(model, "pomona_name", None) or type(model).__name__
        raise ModelError(f"model {name} has no resize transform (model.transform.min_size/max_size), "
                         "so its input size cannot be set")
    if min_size is not None:
        transform.min_size = tuple(int(v) for v in (min_size if isinstance(min_size, (list, tuple)) else (min_size,)))
    choices = tuple(transform.min_size)
    if max_size is not None:
        transform.max_size = int(max_size)
    recorded = {"min_size": choices[0] if len(choices) == 1 else list(choices), "max_size": int(transform.max_size)}
    for holder in (model, getattr(model, "module", None), getattr(model, "model", None)):
        if holder is not None and getattr(holder, "pomona_name", None) is not None:
            holder.pomona_kwargs = {**dict(getattr(holder, "pomona_kwargs", {}) or {}), **recorded}
    return model


def describe_input_size(size: Mapping[str, Any]) -> str:
    """One line: ``shorter side 96, longer side at most 128 (from the checkpoint)``."""
    text = f"shorter side {size['min_size']}, longer side at most {size['max_size']}"
    if size.get("train_min_sizes"):
        text += f" (trained multi-scale at {size['train_min_sizes']})"
    source = size.get("source")
    return text + (f" (from {source})" if source else "")
