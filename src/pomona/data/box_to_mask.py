"""Masks derived from boxes, so mask models can train on box-only labels (``--box-to-mask ellipse``).

Apples are round, so the ellipse inscribed in a box is a fair stand-in for the fruit's visible
mask. Derived masks are always marked: ``attributes["mask_derived"] = True`` per instance and
``dataset.masks_derived = "ellipse"``, and ``pomona data info`` / ``convert`` say so.
"""

from __future__ import annotations

import dataclasses

from pomona.data.sample import Instances
from pomona.errors import DataError
from pomona.ops.masks import ellipse_masks_from_boxes

__all__ = ["BOX_TO_MASK_METHODS", "derive_masks", "ellipse_masks_from_boxes"]

BOX_TO_MASK_METHODS = ("ellipse",)


def derive_masks(instances: Instances, height: int, width: int, method: str = "ellipse") -> Instances:
    """Instances with masks made from their boxes (existing masks are kept).

    Args:
        instances: boxes ``float32[N, 4]`` xyxy; ``masks`` may be ``None``.
        height, width: image size.
        method: ``"ellipse"`` (the ellipse inscribed in the box).
    Returns:
        new :class:`Instances` with ``masks`` ``bool[N, H, W]``; derived ones have ``attributes["mask_derived"] = True``.
    """
    if method not in BOX_TO_MASK_METHODS:
        raise DataError(f"unknown box-to-mask method {method!r}; expected one of {BOX_TO_MASK_METHODS}")
    if instances.masks is not None:
        return instances
    masks = ellipse_masks_from_boxes(instances.boxes, height, width)
    attributes = [dict(a, mask_derived=True) for a in instances.attributes]
    return dataclasses.replace(instances, masks=masks, attributes=attributes)
