"""Dataset formats: read COCO, Labelme, Pascal VOC, YOLO and instance label PNGs; write COCO.

One line loads any of them::

    from pomona.data.formats import load_dataset, write_coco
    ds = load_dataset("../shared/data/applebbch81/val.json")            # format detected
    ds = load_dataset("labels/", box_to_mask="ellipse")                 # box labels -> ellipse masks
    write_coco(ds, "out.json", categories=ds.categories)

Every reader returns an :class:`~pomona.data.sample.AnnotatedDataset` whose ``records`` hold sizes,
boxes and labels (images and masks are decoded lazily), plus ``dataset.format``, ``dataset.warnings``
and ``dataset.category_ids`` (the source's category id of each label, for COCO round trips).

Conventions shared by all readers:

- boxes are ``x1 y1 x2 y2`` in pixel-edge coordinates (a box covering pixels 0..9 is ``0, 0, 10, 10``);
- coordinates overshooting the image by at most :data:`CLIP_TOLERANCE_PX` pixels are clipped silently,
  further out raises :class:`~pomona.errors.AnnotationError`; boxes left with zero area are skipped
  and counted in ``dataset.warnings``;
- ``has_masks`` is true only when every instance has a mask (or ``box_to_mask`` fills the gaps). In a
  dataset where only some instances have masks, samples carry masks with the missing ones empty and
  ``attributes["mask_missing"] = True`` (``write_coco`` writes those as box-only again);
- a missing image raises :class:`~pomona.errors.ImageReadError` naming it when its sample is loaded;
- every reader enforces the resource limits of :mod:`pomona.data.limits` (pixels and instances per
  image, mask memory, categories, file sizes, regular files only, paths inside the dataset root),
  each overridable per call (``limits=``, ``allow_outside_root=``), per process or by environment variable.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence, Union

from pomona.data.formats._common import CLIP_TOLERANCE_PX, read_label_image
from pomona.data.formats.coco import decode_attribute_mask, read_coco, write_coco
from pomona.data.formats.detect import FORMATS, detect_format
from pomona.data.formats.label_png import read_label_png
from pomona.data.formats.labelme import read_labelme
from pomona.data.formats.voc import read_voc
from pomona.data.formats.yolo import read_yolo
from pomona.data.limits import Limits, resolve_limits
from pomona.data.sample import AnnotatedDataset
from pomona.errors import DataError

__all__ = [
    "load_dataset",
    "write_coco",
    "detect_format",
    "FORMATS",
    "CLIP_TOLERANCE_PX",
    "read_coco",
    "decode_attribute_mask",
    "read_labelme",
    "read_voc",
    "read_yolo",
    "read_label_png",
    "read_label_image",
]


_ALIASES = {"label-png": "label_png", "labelpng": "label_png", "png": "label_png", "pascal_voc": "voc",
            "pascal-voc": "voc", "ultralytics": "yolo"}


def load_dataset(
    path: Union[str, os.PathLike],
    fmt: Optional[str] = None,
    *,
    image_root: Optional[Union[str, os.PathLike]] = None,
    box_to_mask: Optional[str] = None,
    categories: Optional[Sequence[str]] = None,
    split: Optional[str] = None,
    limits: Union[None, Limits, Mapping[str, Any]] = None,
    allow_outside_root: Optional[bool] = None,
) -> AnnotatedDataset:
    """Load an annotated dataset in any supported format.

    Args:
        path: a COCO ``.json``; a Labelme ``.json`` or folder of them; a VOC ``.xml`` or folder of them
            (or a VOC tree with ``Annotations/``); a YOLO data ``.yaml`` or a folder with ``labels/``;
            a label-PNG folder (``images/`` + ``masks/``, or ``*_instances.png`` beside colour images).
        fmt: one of :data:`FORMATS`; detected from ``path`` when ``None``.
        image_root: folder the images are found in, when it is not the format's usual place.
        box_to_mask: ``"ellipse"``: give box-only instances the inscribed ellipse as mask; the dataset's
            ``masks_derived`` is then ``"ellipse"`` and each such instance has ``attributes["mask_derived"]``.
        categories: class names to use (labels index this list); names not in it raise
            :class:`~pomona.errors.AnnotationError` (unknown category).
        split: for YOLO data yaml: ``"train"`` (default), ``"val"`` or ``"test"``.
        limits: resource limits for reading (a :class:`~pomona.data.limits.Limits` or a dict of changes,
            e.g. ``{"max_instances": 50_000}``); default: those in force (:mod:`pomona.data.limits`:
            defaults, ``POMONA_MAX_*`` environment variables, ``set_limits``). The dataset keeps them
            for decoding its samples.
        allow_outside_root: accept image / depth paths written in the annotations that lie outside the
            dataset root (absolute or ``..`` paths); only for files you trust.
    Returns:
        :class:`~pomona.data.sample.AnnotatedDataset`.
    """
    path = Path(path)
    lim = resolve_limits(limits, allow_outside_root=allow_outside_root)
    fmt = _ALIASES.get(fmt.lower(), fmt.lower()) if fmt else detect_format(path, lim)
    if fmt not in FORMATS:
        raise DataError(f"unknown dataset format {fmt!r}; expected one of {list(FORMATS)}", path)
    kwargs = dict(image_root=image_root, box_to_mask=box_to_mask, categories=categories, limits=lim)
    if fmt == "yolo":
        kwargs["split"] = split
    return FORMATS[fmt](path, **kwargs)
