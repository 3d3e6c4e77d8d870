"""Pascal VOC xml (``<bndbox>``) and the ``<bbox>`` variant of the Azure Kinect orchard tools.

Coordinates: standard VOC ``<bndbox>`` values are 1-based inclusive pixel indices, so
``xmin - 1, ymin - 1, xmax, ymax`` are the pixel-edge box (the convention of detectron2's VOC loader).
The ``<bbox>`` variant written by GRAP-UdL-AT's ak_video_analyser stores ``x, y, x + w, y + h``
(its csv twin holds ``x, y, w, h``) and is taken as is.

Object names that are tag ids (all digits, as in the orchard files) name an *apple* with that tag;
``BALL_060`` / ``BALL_120`` name *reference_sphere* objects of 60 / 120 mm diameter. The raw name is kept
in ``attributes["tag"]`` (and ``attributes["diameter_mm"]`` for spheres). Other names are categories.

Images: ``<filename>`` beside the xml, in ``../JPEGImages/`` or the ``image_root``; when absent, an image
with the xml's stem (or, for ``<stem>_boxes.xml``, ``<stem>_color.*``). A ``<stem>_depth_mm.png`` beside it
and an ``intrinsics.json`` in the folder give the sample depth (millimetres) and intrinsics.
"""

from __future__ import annotations

import os
import re
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

from pomona.data.formats._common import (
    IMAGE_EXTENSIONS,
    RecordLoader,
    as_int,
    as_number,
    build_dataset,
    check_box,
    finish_record,
    find_image,
    image_size,
    make_intrinsics,
    read_annotation_bytes,
    read_json,
    resolve_categories,
    safe_relpath,
)
from pomona.data.limits import Limits, check_pixels, get_limits, inside_root, resolve_limits
from pomona.data.sample import AnnotatedDataset
from pomona.errors import AnnotationError, EmptyDatasetError

__all__ = ["read_voc", "parse_voc_xml", "tag_category"]

_SPHERE = re.compile(r"^BALL_(\d+)$")


def tag_category(name: str) -> Tuple[str, Dict[str, Any]]:
    """Object name -> ``(category, extra attributes)`` (tag ids -> apple, BALL_nnn -> reference_sphere)."""
    if name.isdigit():
        return "apple", {"tag": name}
    match = _SPHERE.match(name)
    if match:
        return "reference_sphere", {"tag": name, "diameter_mm": float(match.group(1))}
    return name, {}


def read_voc(
    path: Union[str, os.PathLike],
    *,
    image_root: Optional[Union[str, os.PathLike]] = None,
    box_to_mask: Optional[str] = None,
    categories: Optional[Sequence[str]] = None,
    limits: Union[None, Limits, Dict[str, Any]] = None,
    allow_outside_root: Optional[bool] = None,
) -> AnnotatedDataset:
    """Read one VOC xml, a folder of them, or a VOC tree (``Annotations/`` + ``JPEGImages/``).

    Labels index the sorted category names found (or ``categories`` when given). Boxes only: masks
    come from ``box_to_mask``. A ``<filename>`` must stay inside the dataset root (``image_root`` or the
    folder above the xml's folder) unless ``allow_outside_root`` (:mod:`pomona.data.limits`).
    """
    lim = resolve_limits(limits, allow_outside_root=allow_outside_root)
    path = Path(path)
    loader = RecordLoader(path, box_to_mask, lim)
    if path.is_dir():
        folder = path / "Annotations" if (path / "Annotations").is_dir() else path
        xml_files = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".xml")
        if not xml_files:
            raise EmptyDatasetError("no .xml annotation files in the folder", path)
    else:
        xml_files = [path]
    parsed = [parse_voc_xml(p, image_root, lim) for p in xml_files]
    found = sorted({obj["category"] for _, objs in parsed for obj in objs})
    names = resolve_categories(found, categories, path)
    records, dropped = [], 0
    for image_id, (record, objects) in enumerate(parsed, start=1):
        record["image_id"] = image_id
        dropped += _fill(record, objects, names)
        records.append(record)
    warnings = [f"{dropped} object(s) with zero-area boxes skipped"] if dropped else []
    return build_dataset(names, records, loader, path, "voc", warnings)


def _fill(record: dict, objects: List[dict], names: List[str]) -> int:
    boxes, labels, attrs, dropped = [], [], [], 0
    for obj in objects:
        box = check_box(obj["box"], record["width"], record["height"], obj["what"], record["annotation_file"])
        if box is None:
            dropped += 1
            continue
        boxes.append(box)
        labels.append(names.index(obj["category"]))
        attrs.append(obj["attributes"])
    finish_record(record, boxes, labels, attrs, [None] * len(boxes))
    return dropped


def _parse_xml(xml_path: Path, lim: Optional[Limits] = None) -> ET.Element:
    data = read_annotation_bytes(xml_path, limits=lim)
    if b"<!ENTITY" in data:  # entity expansion is an attack vector and never used by VOC tools
        raise AnnotationError("xml with entity declarations is not accepted", xml_path)
    try:
        return ET.fromstring(data)
    except ET.ParseError as exc:
        line, col = getattr(exc, "position", (None, None))
        raise AnnotationError(f"malformed XML at line {line} column {col}: {exc}", xml_path) from None
    except (ValueError, RecursionError) as exc:
        raise AnnotationError(f"malformed XML ({exc})", xml_path) from None


def parse_voc_xml(xml_path: Path, image_root: Optional[Union[str, os.PathLike]] = None,
                  limits: Optional[Limits] = None) -> Tuple[dict, List[dict]]:
    """One xml -> ``(record without instances, objects)``; objects hold ``category, box, attributes, what``."""
    lim = limits or get_limits()
    xml_path = Path(xml_path)
    root = _parse_xml(xml_path, lim)
    if root.tag != "annotation" and root.tag != "annotations":
        raise AnnotationError(f"root element is <{root.tag}>, expected <annotation>", xml_path)
    image_path, file_name = _find_image_path(root, xml_path, image_root, lim)
    width, height = _size(root, xml_path, image_path, lim)
    record: Dict[str, Any] = {
        "file_name": file_name, "image_path": image_path, "width": width, "height": height,
        "annotation_file": xml_path, "meta": {"annotation_file": os.fspath(xml_path)},
    }
    _attach_depth(record, xml_path, lim)
    objects = []
    for k, obj in enumerate(root.iter("object")):
        objects.append(_parse_object(obj, k, xml_path))
    return record, objects


def _text(elem: Optional[ET.Element]) -> Optional[str]:
    return None if elem is None or elem.text is None else elem.text.strip()


def _parse_object(obj: ET.Element, k: int, xml_path: Path) -> dict:
    name = _text(obj.find("name"))
    if not name:
        raise AnnotationError(f"object #{k} has no <name>", xml_path)
    what = f"object #{k} ({name})"
    standard = obj.find("bndbox")
    box_elem = standard if standard is not None else obj.find("bbox")
    if box_elem is None:
        raise AnnotationError(f"{what} has neither <bndbox> nor <bbox>", xml_path)
    coords = []
    for key in ("xmin", "ymin", "xmax", "ymax"):
        value = _text(box_elem.find(key))
        if value is None:
            raise AnnotationError(f"{what} box lacks <{key}>", xml_path)
        coords.append(as_number(value, f"{what} <{key}>", xml_path))
    if standard is not None:  # 1-based inclusive -> pixel edges
        coords[0] -= 1.0
        coords[1] -= 1.0
    category, attributes = tag_category(name)
    for key in ("difficult", "truncated", "occluded"):
        value = _text(obj.find(key))
        if value is not None:
            attributes[key] = as_int(value, f"{what} <{key}>", xml_path)
    pose = _text(obj.find("pose"))
    if pose:
        attributes["pose"] = pose
    return {"category": category, "box": coords, "attributes": attributes, "what": what}


def _find_image_path(root: ET.Element, xml_path: Path, image_root: Any, lim: Limits) -> Tuple[Path, str]:
    folder = xml_path.parent
    bases = [Path(image_root)] if image_root is not None else []
    bases += [folder, folder.parent / "JPEGImages", folder.parent / "images"]
    declared = _text(root.find("filename"))
    if declared and "\0" in declared:
        raise AnnotationError("<filename> holds a NUL character", xml_path)
    allowed = bases[:1] + [folder.parent]
    candidates = [inside_root(base / declared, allowed, f"<filename> {declared!r}", xml_path, limits=lim)
                  for base in bases] if declared else []
    stems = [xml_path.stem]
    if xml_path.stem.endswith("_boxes"):
        prefix = xml_path.stem[: -len("_boxes")]
        stems = [prefix + "_color", prefix + "_C", prefix] + stems
    candidates += [base / (stem + ext) for base in bases for stem in stems for ext in IMAGE_EXTENSIONS]
    found = find_image(candidates, xml_path, "<filename> image")
    image_path = found or (candidates[0] if candidates else folder / (xml_path.stem + ".jpg"))
    base = image_root if image_root is not None else folder
    return image_path, safe_relpath(image_path, Path(base))


def _size(root: ET.Element, xml_path: Path, image_path: Path, lim: Limits) -> Tuple[int, int]:
    size = root.find("size")
    if size is not None and _text(size.find("width")) and _text(size.find("height")):
        width = as_int(_text(size.find("width")), "<size><width>", xml_path)
        height = as_int(_text(size.find("height")), "<size><height>", xml_path)
        if width <= 0 or height <= 0:
            raise AnnotationError(f"image size {width}x{height} in <size>", xml_path)
        check_pixels(width, height, xml_path, AnnotationError, what="<size>", limits=lim)
        return width, height
    return image_size(image_path, lim)  # no <size>: read the image header


def _attach_depth(record: dict, xml_path: Path, lim: Optional[Limits] = None) -> None:
    stem = Path(record["image_path"]).stem
    prefix = re.sub(r"_(color|C)$", "", stem)
    depth = find_image([record["image_path"].parent / f"{prefix}_depth_mm.png"], xml_path, "depth image")
    if depth is not None:
        record.update(depth_path=depth, depth_unit="mm", depth_file=depth.name)
        record["meta"]["depth_file"] = depth.name
        record["meta"]["depth_unit"] = "mm"
    intrinsics_file = xml_path.parent / "intrinsics.json"
    if intrinsics_file.is_file():
        intrinsics = make_intrinsics(read_json(intrinsics_file, "intrinsics file", lim), intrinsics_file)
        record["intrinsics"] = intrinsics.to_dict()  # its size is checked against the image at load
