"""Labelme json: one file per image with ``shapes`` (polygon, rectangle, circle), ``imagePath`` and optional
embedded ``imageData``.

- ``polygon`` -> mask + box; ``circle`` (centre, point on the rim) -> disk mask + box;
  ``rectangle`` (two corners) -> box only (no mask: it is a box label).
- Shapes sharing a ``group_id`` and a label form one instance (Labelme's convention for objects split by
  an occluder); their masks are merged and the box covers all parts.
- ``point``, ``line``, ``linestrip`` shapes do not describe an object's extent and are skipped
  (counted in ``dataset.warnings``); any other shape type raises :class:`AnnotationError`.
- The image is ``imagePath`` relative to the json (or ``image_root``); when that file is missing the
  embedded ``imageData`` is decoded instead.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from pomona.data.formats._common import (
    RecordLoader,
    as_int,
    as_numbers,
    build_dataset,
    check_box,
    check_points,
    expect,
    finish_record,
    image_size,
    polygons_box,
    read_json,
    resolve_categories,
    safe_relpath,
)
from pomona.data.limits import Limits, check_pixels, inside_root, is_regular_file, resolve_limits
from pomona.data.sample import AnnotatedDataset
from pomona.errors import AnnotationError, EmptyDatasetError, SizeMismatchError

__all__ = ["read_labelme"]

_SKIPPED_SHAPES = ("point", "line", "linestrip", "points")


def read_labelme(
    path: Union[str, os.PathLike],
    *,
    image_root: Optional[Union[str, os.PathLike]] = None,
    box_to_mask: Optional[str] = None,
    categories: Optional[Sequence[str]] = None,
    limits: Union[None, Limits, Dict[str, Any]] = None,
    allow_outside_root: Optional[bool] = None,
) -> AnnotatedDataset:
    """Read one Labelme json or every Labelme json in a folder (sorted by name).

    ``imagePath`` must stay inside the dataset root (``image_root`` or the json's folder, or the folder
    above it, where Labelme's ``../images/x.jpg`` points) unless ``allow_outside_root``; the declared
    ``imageWidth`` x ``imageHeight`` must be within ``max_image_pixels`` and agree with the image's
    header when the image file is there (:mod:`pomona.data.limits`)."""
    lim = resolve_limits(limits, allow_outside_root=allow_outside_root)
    path = Path(path)
    loader = RecordLoader(path, box_to_mask, lim)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() == ".json")
        parsed = []
        for p in files:
            data = read_json(p, limits=lim)
            if isinstance(data, dict) and "shapes" in data:
                parsed.append(_parse_file(p, data, image_root, lim))
        if not parsed:
            raise EmptyDatasetError("no Labelme json files (with 'shapes') in the folder", path)
    else:
        parsed = [_parse_file(path, read_json(path, limits=lim), image_root, lim)]
    found = sorted({inst["label"] for _, insts, _ in parsed for inst in insts})
    names = resolve_categories(found, categories, path)
    records, skipped = [], 0
    for image_id, (record, instances, n_skipped) in enumerate(parsed, start=1):
        record["image_id"] = image_id
        skipped += n_skipped
        boxes, labels, attrs, segs = [], [], [], []
        for inst in instances:
            box = check_box(inst["box"], record["width"], record["height"], inst["what"], record["annotation_file"])
            if box is None:
                skipped += 1
                continue
            boxes.append(box)
            labels.append(names.index(inst["label"]))
            attrs.append(inst["attributes"])
            segs.append(inst["segmentation"])
        records.append(finish_record(record, boxes, labels, attrs, segs))
    warnings = [f"{skipped} shape(s) without area (points, lines, degenerate) skipped"] if skipped else []
    return build_dataset(names, records, loader, path, "labelme", warnings)


def _parse_file(json_path: Path, data: Any, image_root: Any, lim: Limits) -> Tuple[dict, List[dict], int]:
    data = expect(data, dict, "Labelme file", json_path)
    shapes = expect(data.get("shapes"), list, "'shapes'", json_path)
    image_path_value = data.get("imagePath")
    if not isinstance(image_path_value, str) or not image_path_value or "\0" in image_path_value:
        if not data.get("imageData"):
            raise AnnotationError("Labelme file has neither imagePath nor imageData", json_path)
        image_path_value = json_path.stem + ".png"
    base = Path(image_root) if image_root is not None else json_path.parent
    # Labelme on Windows writes backslashes.
    image_path = base / Path(image_path_value.replace("\\", "/"))
    image_path = inside_root(image_path, [base, json_path.parent.parent], f"imagePath {image_path_value!r}",
                             json_path, limits=lim)
    image_exists = is_regular_file(image_path, AnnotationError, what="imagePath", source=json_path)
    declared = not (data.get("imageWidth") is None and data.get("imageHeight") is None)
    if declared:
        width = as_int(data.get("imageWidth"), "imageWidth", json_path)
        height = as_int(data.get("imageHeight"), "imageHeight", json_path)
        if width <= 0 or height <= 0:
            raise AnnotationError(f"image size {width}x{height}", json_path)
        check_pixels(width, height, json_path, AnnotationError, what="declared image (imageWidth x imageHeight)",
                     limits=lim)
        if image_exists:
            actual = image_size(image_path, lim)
            if actual != (width, height):
                raise SizeMismatchError(
                    f"imageWidth x imageHeight is {width}x{height} but the image {image_path.name} is "
                    f"{actual[0]}x{actual[1]}",
                    json_path,
                )
    elif image_exists:
        width, height = image_size(image_path, lim)
    else:
        raise AnnotationError("Labelme file without imageWidth / imageHeight and without its image file", json_path)
    record: Dict[str, Any] = {
        "file_name": safe_relpath(image_path, base), "image_path": image_path, "width": width, "height": height,
        "annotation_file": json_path, "meta": {"annotation_file": os.fspath(json_path)},
    }
    if data.get("imageData"):
        record["embedded_image"] = json_path
    parts, skipped = [], 0
    for k, shape in enumerate(shapes):
        part = _parse_shape(shape, k, width, height, json_path)
        if part is None:
            skipped += 1
        else:
            parts.append(part)
    return record, _group(parts), skipped


def _parse_shape(shape: Any, k: int, width: int, height: int, json_path: Path) -> Optional[dict]:
    shape = expect(shape, dict, f"shape #{k}", json_path)
    label = shape.get("label")
    if not isinstance(label, str) or not label:
        raise AnnotationError(f"shape #{k} has no label", json_path)
    kind = shape.get("shape_type") or "polygon"
    what = f"shape #{k} ({label}, {kind})"
    if kind in _SKIPPED_SHAPES:
        return None
    raw = expect(shape.get("points"), list, f"{what} points", json_path)
    pts = np.array([as_numbers(p, f"{what} point", json_path, 2) for p in raw], np.float64).reshape(-1, 2)
    if kind == "polygon":
        if len(pts) < 3:
            raise AnnotationError(f"{what} has {len(pts)} points (a polygon needs 3)", json_path)
        pts = check_points(pts, width, height, what, json_path)
        seg = {"polygons": [pts.reshape(-1).tolist()]}
        box = polygons_box(seg["polygons"])
    elif kind == "rectangle":
        if len(pts) != 2:
            raise AnnotationError(f"{what} has {len(pts)} points (a rectangle needs 2)", json_path)
        (xa, ya), (xb, yb) = pts
        box, seg = np.array([min(xa, xb), min(ya, yb), max(xa, xb), max(ya, yb)]), None
    elif kind == "circle":
        if len(pts) != 2:
            raise AnnotationError(f"{what} has {len(pts)} points (a circle needs centre and rim)", json_path)
        (cx, cy), (px, py) = pts
        r = float(np.hypot(px - cx, py - cy))
        box = np.array([cx - r, cy - r, cx + r, cy + r])
        check_box(box, width, height, what, json_path)
        seg = {"circle": (float(cx), float(cy), r)}
    else:
        raise AnnotationError(f"{what}: unsupported shape type {kind!r}", json_path)
    group_id = shape.get("group_id")
    if group_id is not None and (isinstance(group_id, bool) or not isinstance(group_id, (int, str))):
        raise AnnotationError(f"{what} group_id must be an integer", json_path)
    attributes: Dict[str, Any] = {"shape_type": kind}
    if group_id is not None:
        attributes["group_id"] = group_id
    if isinstance(shape.get("flags"), dict) and shape["flags"]:
        attributes["flags"] = dict(shape["flags"])
    if isinstance(shape.get("description"), str) and shape["description"]:
        attributes["description"] = shape["description"]
    return {"label": label, "box": [float(v) for v in box], "segmentation": seg, "attributes": attributes,
            "what": what}


def _group(parts: List[dict]) -> List[dict]:
    """Merge shapes with the same (label, group_id) into one instance; ungrouped shapes stay single."""
    merged: Dict[Tuple[str, Any], dict] = {}
    out: List[dict] = []
    for part in parts:
        gid = part["attributes"].get("group_id")
        if gid is None:
            out.append(part)
            continue
        key = (part["label"], gid)
        if key not in merged:
            merged[key] = dict(part, parts=[part])
            out.append(merged[key])
        else:
            merged[key]["parts"].append(part)
    for inst in out:
        parts_of = inst.pop("parts", None)
        if not parts_of or len(parts_of) == 1:
            continue
        boxes = np.array([p["box"] for p in parts_of])
        inst["box"] = [boxes[:, 0].min(), boxes[:, 1].min(), boxes[:, 2].max(), boxes[:, 3].max()]
        segs = [p["segmentation"] for p in parts_of]
        if all(s is not None and "polygons" in s for s in segs):
            inst["segmentation"] = {"polygons": [poly for s in segs for poly in s["polygons"]]}
        elif all(s is not None for s in segs):
            inst["segmentation"] = {"union": segs}
        else:
            inst["segmentation"] = None  # a rectangle in the group: the instance is a box label
        inst["attributes"] = dict(inst["attributes"], shape_type="+".join(p["attributes"]["shape_type"] for p in parts_of))
    return out
