"""Instance label PNGs: one integer id per instance, 0 = background (as MinneApple ships its masks).

Layouts (a folder):

- ``images/<stem>.<ext>`` + ``masks/<stem>.png`` (MinneApple); optional ``masks/<stem>.json`` per image or
  a ``categories.json`` in the folder giving the label -> category mapping;
- ``<prefix>_instances.png`` beside ``<prefix>_color.<ext>`` (or ``<prefix>.<ext>``), with an optional
  ``<prefix>_instances.json`` (the Azure Kinect orchard frame's layout).

A mapping json is ``{"labels": {"1": "apple", "2": "leaf"}}`` or ``{"1": "apple", ...}``. Values that are tag
ids (digits) or ``BALL_nnn`` are read as in the VOC reader (apple with ``attributes["tag"]``, reference
sphere). Without a mapping every instance is ``categories[0]`` when ``categories`` is given, else
``"apple"``. Ids present in the image but absent from a given mapping raise :class:`AnnotationError`.

8/16-bit single-channel PNGs hold ids directly; colour-coded PNGs get ids by colour (see
:func:`~pomona.data.formats._common.read_label_image`). Boxes are computed from the label images when
the dataset is opened (one decode per label image); masks are decoded again per sample.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from pomona.data.formats._common import (
    IMAGE_EXTENSIONS,
    RecordLoader,
    _short,
    build_dataset,
    check_box,
    finish_record,
    find_image,
    read_json,
    read_label_image,
    resolve_categories,
    safe_relpath,
)
from pomona.data.formats.voc import tag_category
from pomona.data.limits import Limits, check_instances, get_limits, resolve_limits
from pomona.data.sample import AnnotatedDataset
from pomona.errors import AnnotationError, DataError, EmptyDatasetError

__all__ = ["read_label_png", "label_image_boxes"]

DEFAULT_CATEGORY = "apple"


def read_label_png(
    path: Union[str, os.PathLike],
    *,
    image_root: Optional[Union[str, os.PathLike]] = None,
    box_to_mask: Optional[str] = None,
    categories: Optional[Sequence[str]] = None,
    limits: Union[None, Limits, Dict[str, Any]] = None,
    allow_outside_root: Optional[bool] = None,
) -> AnnotatedDataset:
    """Read a folder of instance label PNGs and their images (layouts in the module docstring).

    A label image with more distinct ids than ``max_instances`` (or whose masks would pass
    ``max_mask_pixels``) is refused when the dataset is opened, before any mask is made
    (:mod:`pomona.data.limits`). Paths come from the folder listing; ``allow_outside_root`` is
    accepted for a uniform signature."""
    lim = resolve_limits(limits, allow_outside_root=allow_outside_root)
    path = Path(path)
    loader = RecordLoader(path, box_to_mask, lim)  # masks are always present; box_to_mask changes nothing
    if not path.is_dir():
        raise DataError("a label-PNG dataset is a folder (images/ + masks/, or *_instances.png files)", path)
    pairs = _pairs(path, Path(image_root) if image_root is not None else None)
    if not pairs:
        raise EmptyDatasetError("no label PNGs found (masks/*.png or *_instances.png)", path)
    shared_map = _read_mapping(path / "categories.json", lim) if (path / "categories.json").is_file() else None
    parsed = []
    for label_png, image_path, mapping_file in pairs:
        mapping = _read_mapping(mapping_file, lim) if mapping_file is not None else shared_map
        boxes = label_image_boxes(read_label_image(label_png, lim), label_png, lim)
        parsed.append((label_png, image_path, mapping, boxes))
    default = categories[0] if categories else DEFAULT_CATEGORY
    found = sorted({_category(v, mapping, default, lp)[0] for lp, _, mapping, (ids, _, _) in parsed for v in ids})
    names = resolve_categories(found or [default], categories, path)
    records = []
    base = Path(image_root) if image_root is not None else path
    for image_id, (label_png, image_path, mapping, (ids, boxes_all, shape)) in enumerate(parsed, start=1):
        height, width = shape
        record: Dict[str, Any] = {
            "file_name": safe_relpath(image_path, base), "image_path": image_path, "width": width,
            "height": height, "image_id": image_id, "annotation_file": label_png,
            "meta": {"annotation_file": os.fspath(label_png)},
        }
        boxes, labels, attrs, segs = [], [], [], []
        for value, box in zip(ids, boxes_all):
            category, extra = _category(value, mapping, default, label_png)
            boxes.append(check_box(box, width, height, f"label {value}", label_png))
            labels.append(names.index(category))
            attrs.append(dict(extra, label_value=int(value)))
            segs.append({"label_png": os.fspath(label_png), "value": int(value)})
        records.append(finish_record(record, boxes, labels, attrs, segs))
    return build_dataset(names, records, loader, path, "label_png")


def label_image_boxes(labels: np.ndarray, source: Any = None,
                      limits: Optional[Limits] = None) -> Tuple[np.ndarray, np.ndarray, Tuple[int, int]]:
    """``int[H, W]`` ids -> ``(ids int64[K], boxes float32[K, 4] xyxy pixel edges, (H, W))`` for ids > 0.

    More ids than ``max_instances`` (or masks over ``max_mask_pixels``) raise :class:`AnnotationError`
    naming ``source`` before the boxes are computed."""
    ys, xs = np.nonzero(labels > 0)
    values = labels[ys, xs]
    if not len(values):
        return np.zeros(0, np.int64), np.zeros((0, 4), np.float32), labels.shape
    order = np.argsort(values, kind="stable")
    values, ys, xs = values[order], ys[order], xs[order]
    ids, starts = np.unique(values, return_index=True)
    check_instances(len(ids), labels.shape[0], labels.shape[1], source, AnnotationError,
                    limits=limits or get_limits())
    boxes = np.stack(
        [np.minimum.reduceat(xs, starts), np.minimum.reduceat(ys, starts),
         np.maximum.reduceat(xs, starts) + 1, np.maximum.reduceat(ys, starts) + 1], axis=1,
    ).astype(np.float32)
    return ids.astype(np.int64), boxes, labels.shape


def _pairs(folder: Path, image_root: Optional[Path]) -> List[Tuple[Path, Path, Optional[Path]]]:
    """``(label png, image path, mapping json or None)`` for every label image in ``folder``."""
    pairs = []
    if (folder / "masks").is_dir():
        image_dir = image_root or folder / "images"
        for label_png in sorted((folder / "masks").glob("*.png")):
            candidates = [image_dir / (label_png.stem + ext) for ext in IMAGE_EXTENSIONS]
            image = find_image(candidates) or candidates[0]
            mapping = label_png.with_suffix(".json")
            pairs.append((label_png, image, mapping if mapping.is_file() else None))
        return pairs
    for label_png in sorted(folder.glob("*_instances.png")):
        prefix = label_png.name[: -len("_instances.png")]
        image_dir = image_root or folder
        candidates = [image_dir / (prefix + suffix + ext) for suffix in ("_color", "") for ext in IMAGE_EXTENSIONS]
        image = find_image(candidates) or candidates[0]
        mapping = folder / f"{prefix}_instances.json"
        pairs.append((label_png, image, mapping if mapping.is_file() else None))
    return pairs


def _read_mapping(json_path: Path, lim: Optional[Limits] = None) -> Dict[int, str]:
    data = read_json(json_path, "label mapping", lim)
    if isinstance(data, dict) and isinstance(data.get("labels"), dict):
        data = data["labels"]
    if not isinstance(data, dict):
        raise AnnotationError("label mapping must be a JSON object {label: category}", json_path)
    mapping = {}
    for key, value in data.items():
        if key in ("note", "description"):
            continue
        try:
            label = int(key) if len(key) < 30 else None
        except ValueError:
            label = None
        if label is None:
            raise AnnotationError(f"label mapping key {_short(key)} is not an integer label", json_path)
        if not isinstance(value, (str, int)) or isinstance(value, bool):
            raise AnnotationError(f"label {label} maps to {value!r}, expected a category name", json_path)
        mapping[label] = str(value)
    return mapping


def _category(value: int, mapping: Optional[Dict[int, str]], default: str, label_png: Path):
    if mapping is None:
        return default, {}
    if int(value) not in mapping:
        raise AnnotationError(f"label {int(value)} is not in the label -> category mapping", label_png)
    return tag_category(mapping[int(value)])
