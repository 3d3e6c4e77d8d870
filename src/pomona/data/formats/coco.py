"""COCO instances json: reader (polygons, RLE, boxes only, optional depth + intrinsics) and writer (RLE masks).

Schema read and written (a superset of COCO's)::

    {
      "info": {..., "pomona": {"masks_derived": "ellipse" | null}},       # optional
      "images": [{"id": int, "file_name": str, "width": int, "height": int,
                  "depth_file": str,        # optional, relative to the image root
                  "depth_unit": "mm",       # optional: "m", "mm", "cm", "0.1mm", "um"
                  "depth_scale": float,     # optional: metres per stored count (overrides depth_unit)
                  "intrinsics": {...}}],    # optional, pomona.camera.Intrinsics.to_dict()
      "annotations": [{"id": int, "image_id": int, "category_id": int,
                       "bbox": [x, y, w, h],                  # pixels, top-left + size
                       "segmentation": polygons | RLE | [],   # [] or absent = box only
                       "area": float, "iscrowd": 0 | 1,
                       ...}],                                 # any other keys = instance attributes
      "categories": [{"id": int, "name": str, "supercategory": str}]
    }

``file_name`` and ``depth_file`` must lie inside the dataset root: the image root or the folder above the
json's folder (``annotations/x.json`` may name ``../images/a.png``); absolute paths and ``..`` paths leading
elsewhere need ``allow_outside_root=True`` (see :mod:`pomona.data.limits`, which also bounds pixels,
instances, mask memory and file sizes).

``info.pomona.masks_derived`` names how masks were derived from boxes (``"ellipse"``); a file without it
whose annotations carry ``mask_derived: true`` reads as ``masks_derived = "from_boxes"``.

Reading maps category ids to 0-based label indices in the order of increasing id
(``dataset.category_ids[label]`` gives the COCO id back). Keys of an annotation other than
``id, image_id, category_id, bbox, segmentation`` are kept in ``Instances.attributes`` (``iscrowd``,
``area`` and anything a generator stored, such as ``center_3d``); writing copies them back.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional, Sequence, Union

import cv2
import numpy as np
from pycocotools import mask as mask_utils

from pomona.data.formats._common import (
    RecordLoader,
    as_int,
    as_number,
    as_numbers,
    build_dataset,
    check_box,
    check_points,
    check_rle,
    decode_rle,
    expect,
    finish_record,
    image_size,
    make_intrinsics,
    polygons_box,
    read_json,
    safe_relpath,
)
from pomona.data.limits import Limits, check_classes, check_pixels, inside_root, is_regular_file, resolve_limits
from pomona.data.sample import AnnotatedDataset, Sample
from pomona.errors import AnnotationError, DataError, EmptyDatasetError
from pomona.ops.masks import mask_to_rle
from pomona.utils.io import atomic_open, atomic_write_bytes

__all__ = ["read_coco", "write_coco", "looks_like_coco", "decode_attribute_mask"]

_STANDARD_KEYS = ("id", "image_id", "category_id", "bbox", "segmentation")

#: ``masks_derived`` when annotations say ``mask_derived`` but the file does not name the method.
DERIVED_UNKNOWN = "from_boxes"


def looks_like_coco(data: Any) -> bool:
    return isinstance(data, dict) and "images" in data and ("annotations" in data or "categories" in data)


def single_coco_json(folder: Path, limits: Optional[Limits] = None) -> Path:
    """The one COCO json in ``folder`` (for ``load_dataset(folder)`` on a COCO folder)."""
    found = []
    for p in sorted(folder.glob("*.json")):
        try:
            if looks_like_coco(read_json(p, limits=limits)):
                found.append(p)
        except AnnotationError:
            continue
    if len(found) != 1:
        raise DataError(f"expected one COCO json in the folder, found {len(found)}", folder)
    return found[0]


def read_coco(
    json_path: Union[str, os.PathLike],
    *,
    image_root: Optional[Union[str, os.PathLike]] = None,
    box_to_mask: Optional[str] = None,
    categories: Optional[Sequence[str]] = None,
    limits: Union[None, Limits, Dict[str, Any]] = None,
    allow_outside_root: Optional[bool] = None,
) -> AnnotatedDataset:
    """Read a COCO instances json into an :class:`AnnotatedDataset` (images decoded lazily).

    Args:
        json_path: the annotation file.
        image_root: folder the ``file_name`` entries are relative to; by default the first of the
            json's folder, ``<json folder>/images`` and ``<json folder>/../images`` that holds the first image.
        box_to_mask: ``"ellipse"`` to derive masks for box-only annotations.
        categories: the category names the dataset must use (COCO names must be among them; the
            labels then index this list).
        limits: :class:`~pomona.data.limits.Limits` or a dict of changes (default: those in force).
        allow_outside_root: accept ``file_name`` / ``depth_file`` paths outside the dataset root
            (absolute, or ``..`` past the image root and the folder above the json's folder).
    Raises:
        AnnotationError: malformed json, unknown category or image id, boxes/polygons outside the image,
            a path outside the dataset root, a size or count over the limits.
        EmptyDatasetError: no images.
    """
    lim = resolve_limits(limits, allow_outside_root=allow_outside_root)
    path = Path(json_path)
    if path.is_dir():
        path = single_coco_json(path, lim)
    loader = RecordLoader(path, box_to_mask, lim)  # validates box_to_mask first
    data = read_json(path, limits=lim)
    if not looks_like_coco(data):
        raise AnnotationError("not a COCO instances file (needs 'images' and 'annotations')", path)
    images = expect(data["images"], list, "'images'", path)
    anns = expect(data.get("annotations", []), list, "'annotations'", path)
    cat_ids, names = _read_categories(data.get("categories", []), path)
    check_classes(len(names), path, AnnotationError, limits=lim)
    dataset_categories = _map_categories(names, categories, path)
    label_of = {cid: dataset_categories.index(name) for cid, name in zip(cat_ids, names)}
    if not images:
        raise EmptyDatasetError("the COCO file lists no images", path)
    root = _image_root(path, image_root, images)
    records = _read_images(images, root, path, lim)
    by_id = {r["image_id"]: r for r in records}
    per_image: Dict[int, list] = {r["image_id"]: [] for r in records}
    for k, ann in enumerate(anns):
        ann = expect(ann, dict, f"annotation #{k}", path)
        image_id = ann.get("image_id")
        if isinstance(image_id, bool) or not isinstance(image_id, (int, float)) or image_id not in by_id:
            raise AnnotationError(f"annotation {ann.get('id', '#' + str(k))} refers to unknown image {image_id!r}", path)
        per_image[image_id].append(ann)
    dropped = 0
    for record in records:
        dropped += _fill_instances(record, per_image[record["image_id"]], label_of, path)
    warnings = [f"{dropped} annotation(s) with zero-area boxes skipped"] if dropped else []
    category_ids = [_coco_id_for(i, name, cat_ids, names) for i, name in enumerate(dataset_categories)]
    dataset = build_dataset(dataset_categories, records, loader, path, "coco", warnings, category_ids)
    info = data.get("info")
    if not dataset.masks_derived:
        derived = info["pomona"].get("masks_derived") if isinstance(info, dict) and isinstance(
            info.get("pomona"), dict) else None
        if not isinstance(derived, str) and any(
            a.get("mask_derived") is True for r in records for a in r["attributes"]
        ):
            derived = DERIVED_UNKNOWN
        dataset.masks_derived = derived if isinstance(derived, str) else None
    return dataset


def _coco_id_for(index: int, name: str, cat_ids: List[int], names: List[str]) -> int:
    return cat_ids[names.index(name)] if name in names else max(cat_ids + [0]) + 1 + index


def _read_categories(cats: Any, path: Path):
    cats = expect(cats, list, "'categories'", path)
    pairs = []
    for k, cat in enumerate(cats):
        cat = expect(cat, dict, f"category #{k}", path)
        cid = as_int(cat.get("id"), f"category #{k} id", path)
        name = cat.get("name")
        if not isinstance(name, str) or not name:
            raise AnnotationError(f"category {cid} has no name", path)
        pairs.append((cid, name))
    pairs.sort()
    ids = [cid for cid, _ in pairs]
    if len(set(ids)) != len(ids):
        raise AnnotationError("duplicate category ids", path)
    return ids, [name for _, name in pairs]


def _map_categories(names: List[str], categories: Optional[Sequence[str]], path: Path) -> List[str]:
    if categories is None:
        if len(set(names)) != len(names):
            raise AnnotationError("duplicate category names", path)
        return names
    categories = list(categories)
    for name in names:
        if name not in categories:
            raise AnnotationError(f"unknown category {name!r}; expected one of {categories}", path)
    return categories


def _image_root(path: Path, image_root: Any, images: list) -> Path:
    if image_root is not None:
        return Path(image_root)
    first = images[0].get("file_name") if isinstance(images[0], dict) else None
    candidates = [path.parent, path.parent / "images", path.parent.parent / "images"]
    if isinstance(first, str):
        for root in candidates:
            if is_regular_file(root / first, AnnotationError, what="image 0 file_name", source=path):
                return root
    return path.parent


def dataset_roots(annotation_file: Path, image_root: Path) -> List[Path]:
    """Where paths written in an annotation file may point by default: the image root and the
    folder above the annotation file's folder (see :mod:`pomona.data.limits`)."""
    return [Path(image_root), Path(annotation_file).parent.parent]


def _read_images(images: list, root: Path, path: Path, lim: Limits) -> List[Dict[str, Any]]:
    records, seen = [], set()
    roots = dataset_roots(path, root)
    for k, im in enumerate(images):
        im = expect(im, dict, f"image #{k}", path)
        image_id = as_int(im.get("id"), f"image #{k} id", path)
        if image_id in seen:
            raise AnnotationError(f"duplicate image id {image_id}", path)
        seen.add(image_id)
        file_name = im.get("file_name")
        if not isinstance(file_name, str) or not file_name or "\0" in file_name:
            raise AnnotationError(f"image {image_id} has no file_name", path)
        image_path = inside_root(root / file_name, roots, f"image {image_id} file_name {file_name!r}", path,
                                 limits=lim)
        if im.get("width") is None and im.get("height") is None:
            width, height = image_size(image_path, lim)  # some tools omit the size: read the header
        else:
            width = as_int(im.get("width"), f"image {image_id} width", path)
            height = as_int(im.get("height"), f"image {image_id} height", path)
        if width <= 0 or height <= 0:
            raise AnnotationError(f"image {image_id} has size {width}x{height}", path)
        check_pixels(width, height, path, AnnotationError, what=f"image {image_id}", limits=lim)
        record = {
            "file_name": file_name, "image_path": image_path, "width": width, "height": height,
            "image_id": image_id, "annotation_file": path, "meta": {},
        }
        _read_depth_keys(im, record, root, path, roots, lim)
        records.append(record)
    return records


def _read_depth_keys(im: dict, record: dict, root: Path, path: Path, roots: List[Path], lim: Limits) -> None:
    depth_file = im.get("depth_file")
    if depth_file is not None:
        if not isinstance(depth_file, str) or not depth_file or "\0" in depth_file:
            raise AnnotationError(f"image {record['image_id']} depth_file must be a path", path)
        record["depth_path"] = inside_root(root / depth_file, roots,
                                           f"image {record['image_id']} depth_file {depth_file!r}", path, limits=lim)
        record["depth_file"] = depth_file
        record["meta"]["depth_file"] = depth_file
    if im.get("depth_scale") is not None:
        scale = as_number(im["depth_scale"], f"image {record['image_id']} depth_scale", path)
        if scale <= 0:
            raise AnnotationError(f"image {record['image_id']} depth_scale must be positive", path)
        record["depth_scale"] = scale
    if im.get("depth_unit") is not None:
        if not isinstance(im["depth_unit"], str):
            raise AnnotationError(f"image {record['image_id']} depth_unit must be a string", path)
        record["depth_unit"] = im["depth_unit"]
    if im.get("intrinsics") is not None:
        intr = make_intrinsics(im["intrinsics"], path)  # validate now, build again per sample
        record["intrinsics"] = intr.to_dict()


def _fill_instances(record: dict, anns: List[dict], label_of: Dict[int, int], path: Path) -> int:
    boxes, labels, attrs, segs = [], [], [], []
    width, height = record["width"], record["height"]
    dropped = 0
    for ann in anns:
        what = f"annotation {ann.get('id', '?')} (image {record['image_id']})"
        cid = ann.get("category_id")
        if isinstance(cid, bool) or not isinstance(cid, (int, float)) or cid not in label_of:
            raise AnnotationError(f"{what} has unknown category id {cid!r}", path)
        seg = _read_segmentation(ann.get("segmentation"), width, height, what, path)
        if ann.get("bbox") is not None:
            x, y, w, h = as_numbers(ann["bbox"], f"{what} bbox", path, 4)
            box = (x, y, x + w, y + h)
        elif seg is not None:
            box = _segmentation_box(seg, height, width)
        else:
            raise AnnotationError(f"{what} has neither bbox nor segmentation", path)
        clipped = check_box(box, width, height, f"{what} bbox", path)
        if clipped is None:
            dropped += 1
            continue
        boxes.append(clipped)
        labels.append(label_of[cid])
        attrs.append({k: v for k, v in ann.items() if k not in _STANDARD_KEYS})
        segs.append(seg)
    finish_record(record, boxes, labels, attrs, segs)
    return dropped


def _read_segmentation(seg: Any, width: int, height: int, what: str, path: Path) -> Optional[dict]:
    if seg is None or (isinstance(seg, list) and not seg):
        return None
    if isinstance(seg, dict):
        return {"rle": check_rle(seg, height, width, f"{what} RLE", path)}
    if isinstance(seg, list):
        polygons = []
        for poly in seg:
            coords = as_numbers(poly, f"{what} polygon", path)
            if len(coords) < 6 or len(coords) % 2:
                raise AnnotationError(f"{what} has a polygon with {len(coords)} numbers (need an even count >= 6)", path)
            pts = check_points(np.asarray(coords).reshape(-1, 2), width, height, f"{what} polygon", path)
            polygons.append(pts.reshape(-1).tolist())
        return {"polygons": polygons}
    raise AnnotationError(f"{what} segmentation must be polygons or RLE, got {type(seg).__name__}", path)


def _segmentation_box(seg: dict, height: int, width: int):
    if "polygons" in seg:
        return tuple(polygons_box(seg["polygons"]))
    rle = seg["rle"]
    if isinstance(rle["counts"], list):
        rle = mask_utils.frPyObjects(rle, height, width)
    else:
        rle = {"size": rle["size"], "counts": rle["counts"].encode("ascii")}
    x, y, w, h = mask_utils.toBbox(rle)
    return (x, y, x + w, y + h)


def decode_attribute_mask(value: Any, height: int, width: int, source: Any = None) -> np.ndarray:
    """A mask stored in an instance attribute (RLE dict as :func:`write_coco` writes ``bool[H, W]``
    attributes, e.g. a synthetic apple's ``amodal_mask``; or already an array) -> ``bool[H, W]``.

    Raises :class:`AnnotationError` when it is neither a valid RLE of that size nor such an array.
    """
    if isinstance(value, np.ndarray):
        if value.shape != (height, width):
            raise AnnotationError(f"mask attribute has shape {value.shape}, expected {(height, width)}", source)
        return value.astype(bool)
    return decode_rle(value, height, width, source)


# ============================================================================ writer
def write_coco(
    samples: Union[AnnotatedDataset, Iterable[Sample]],
    json_path: Union[str, os.PathLike],
    *,
    categories: Sequence[str],
    image_dir: Optional[Union[str, os.PathLike]] = None,
    write_images: bool = False,
    masks_derived: Optional[str] = None,
    info: Optional[Dict[str, Any]] = None,
) -> Dict[str, int]:
    """Write samples as a COCO instances json (schema in this module's docstring), atomically.

    - images: ``id`` = ``sample.image_id`` (renumbered 1..N when missing or repeated), ``file_name``,
      ``width``, ``height``; ``depth_file`` / ``depth_unit`` / ``depth_scale`` from ``sample.meta`` when
      present, ``intrinsics`` from ``sample.intrinsics`` (else ``sample.meta["intrinsics"]``).
    - annotations: ``bbox`` xywh from the xyxy box, ``category_id = label + 1`` (or the dataset's
      ``category_ids``), ``segmentation`` = compressed RLE of the mask (``[]`` when there is none),
      ``area`` = mask pixels (box area without mask), ``iscrowd`` (default 0), then every JSON-serialisable
      entry of the instance's ``attributes`` (numpy scalars/arrays become numbers/lists, ``bool[H, W]``
      arrays become RLE dicts; entries that cannot be serialised are left out; an integer outside int64
      raises :class:`~pomona.errors.DataError` naming the attribute).
    - ``info.pomona.masks_derived`` says when the masks were derived from boxes.

    Args:
        samples: an :class:`AnnotatedDataset` (box-only datasets are written from their records without
            decoding any image) or any iterable of :class:`Sample`.
        json_path: output file.
        categories: class names, index = label.
        image_dir: with ``write_images``: where images (and depth) are written (default: the json's folder).
            Without: when given, ``file_name`` / ``depth_file`` are rewritten relative to this folder from the
            samples' known image paths (``sample.meta["image_path"]``), so the json can be read from there
            (images more than one folder above the json's folder then need ``allow_outside_root=True`` to
            be read back, see :mod:`pomona.data.limits`); otherwise each sample's ``file_name`` is written
            as it is.
        write_images: also write each sample's image (PNG/JPEG by ``file_name``) and depth (16-bit mm PNG).
        masks_derived: recorded in ``info``; default: ``samples.masks_derived`` for a dataset, else
            ``"from_boxes"`` when any instance has ``attributes["mask_derived"]``.
        info: extra JSON-ready entries for the file's ``info`` (generator name, seed, ...).
    Returns:
        ``{"images": n, "annotations": m}``.
    """
    json_path = Path(json_path)
    relative_to = Path(image_dir) if image_dir is not None and not write_images else None
    image_dir = Path(image_dir) if image_dir is not None else json_path.parent
    if masks_derived is None:
        masks_derived = getattr(samples, "masks_derived", None)
    cat_ids = list(getattr(samples, "category_ids", None) or range(1, len(categories) + 1))
    if len(cat_ids) != len(categories):
        cat_ids = list(range(1, len(categories) + 1))
    images, annotations, used_ids = [], [], set()
    for index, sample in enumerate(_iter_for_writing(samples, write_images)):
        image_id = int(sample.image_id) if sample.image_id and int(sample.image_id) not in used_ids else None
        if image_id is None:
            image_id = max(used_ids | {index}) + 1
        used_ids.add(image_id)
        entry = _image_entry(sample, image_id, image_dir if write_images else None, relative_to)
        images.append(entry)
        for i in range(len(sample.instances)):
            annotations.append(_annotation(sample, i, image_id, len(annotations) + 1, cat_ids, categories, json_path))
    if masks_derived is None and any(a.get("mask_derived") is True for a in annotations):
        masks_derived = DERIVED_UNKNOWN
    file_info = {"description": "written by pomona"}
    try:
        file_info.update(to_jsonable(dict(info)) if info else {})
    except _IntegerTooLarge as exc:
        raise DataError(f"info holds the integer {exc.args[0]}, outside int64", json_path) from None
    file_info["pomona"] = dict(file_info.get("pomona") or {}, masks_derived=masks_derived)
    document = {
        "info": file_info,
        "images": images,
        "annotations": annotations,
        "categories": [{"id": cid, "name": name, "supercategory": ""} for cid, name in zip(cat_ids, categories)],
    }
    with atomic_open(json_path, "w") as fh:
        json.dump(document, fh, separators=(",", ":"))
    return {"images": len(images), "annotations": len(annotations)}


class _RecordSample:
    """A stand-in for a Sample built from a record (no image decoded), for box-only or derived masks."""

    def __init__(self, record: dict, instances):
        self.instances = instances
        self.image_id = int(record["image_id"])
        self.file_name = record["file_name"]
        self.height, self.width = record["height"], record["width"]
        self.intrinsics = None
        self.depth = None
        meta = dict(record.get("meta", {}))
        if record.get("intrinsics") is not None:
            meta["intrinsics"] = record["intrinsics"]
        for key in ("depth_scale", "depth_unit"):
            if record.get(key) is not None:
                meta[key] = record[key]
        meta["image_path"] = os.fspath(record["image_path"])
        if record.get("depth_path"):
            meta["depth_path"] = os.fspath(record["depth_path"])
        self.meta = meta


def _iter_for_writing(samples, write_images: bool):
    loader = getattr(samples, "_loader", None)
    if isinstance(samples, AnnotatedDataset) and isinstance(loader, RecordLoader) and not write_images:
        for record in samples.records:
            yield _RecordSample(record, loader.load_instances(record))
    else:
        yield from samples


def _image_entry(sample, image_id: int, image_dir: Optional[Path], relative_to: Optional[Path]) -> dict:
    meta = getattr(sample, "meta", None) or {}
    file_name = sample.file_name or f"{image_id:06d}.png"
    if relative_to is not None and meta.get("image_path"):
        file_name = safe_relpath(Path(meta["image_path"]).resolve(), relative_to.resolve())
    entry: Dict[str, Any] = {"id": image_id, "file_name": file_name, "width": int(sample.width),
                             "height": int(sample.height)}
    if meta.get("depth_file"):
        entry["depth_file"] = str(meta["depth_file"])
        if relative_to is not None and meta.get("depth_path"):
            entry["depth_file"] = safe_relpath(Path(meta["depth_path"]).resolve(), relative_to.resolve())
        for key in ("depth_unit", "depth_scale"):
            if meta.get(key) is not None:
                entry[key] = meta[key]
    if image_dir is not None:
        file_name = _inside(file_name)
        entry["file_name"] = file_name
        _write_unless_source(image_dir / file_name, meta.get("image_path"), _write_image, sample.image)
        if sample.depth is not None:
            depth_file = _inside(entry.get("depth_file") or str(Path(file_name).with_suffix("")) + "_depth_mm.png")
            _write_unless_source(image_dir / depth_file, meta.get("depth_path"), _write_depth_mm, sample.depth)
            entry.update(depth_file=depth_file, depth_unit="mm")
            entry.pop("depth_scale", None)
    if getattr(sample, "intrinsics", None) is not None:
        entry["intrinsics"] = sample.intrinsics.to_dict()
    elif isinstance(meta.get("intrinsics"), dict):
        entry["intrinsics"] = dict(meta["intrinsics"])
    return entry


def _annotation(sample, i: int, image_id: int, ann_id: int, cat_ids, categories, json_path: Path) -> dict:
    inst = sample.instances
    label = int(inst.labels[i])
    if not 0 <= label < len(categories):
        raise DataError(f"image {image_id} has label {label} but only {len(categories)} categories", json_path)
    x1, y1, x2, y2 = (float(v) for v in inst.boxes[i])
    ann: Dict[str, Any] = {"id": ann_id, "image_id": image_id, "category_id": int(cat_ids[label]),
                           "bbox": [x1, y1, x2 - x1, y2 - y1]}
    attrs = inst.attributes[i] if i < len(inst.attributes) else {}
    if inst.masks is not None and not attrs.get("mask_missing"):
        rle = mask_to_rle(inst.masks[i])
        ann["segmentation"] = rle
        ann["area"] = float(mask_utils.area({"size": rle["size"], "counts": rle["counts"].encode("ascii")}))
    else:
        ann["segmentation"] = []
        ann["area"] = (x2 - x1) * (y2 - y1)
    ann["iscrowd"] = 0
    for key, value in attrs.items():
        if key in _STANDARD_KEYS or key in ("area", "mask_missing"):
            continue
        try:
            converted = to_jsonable(value)
        except _IntegerTooLarge as exc:
            raise DataError(
                f"image {image_id} annotation {ann_id} attribute {str(key)!r} holds the integer {exc.args[0]}, "
                "outside int64 (what COCO tools read); store it as a string or a float",
                json_path,
            ) from None
        if converted is not _SKIP:
            ann[key] = converted
    return ann


_SKIP = object()
_INT64 = (-(2**63), 2**63 - 1)


class _IntegerTooLarge(ValueError):
    pass


def _short_int(value: int) -> str:
    digits = len(str(abs(value))) if value.bit_length() < 10_000 else None
    if digits is not None and digits <= 30:
        return str(value)
    return f"of {digits} digits" if digits is not None else f"of {value.bit_length()} bits"


def to_jsonable(value: Any) -> Any:
    """Attribute value -> JSON-ready value (``bool[H, W]`` -> RLE), or ``_SKIP`` when it has no JSON form.

    Integers must fit int64 (else ``_IntegerTooLarge``, reported by the writer with the attribute's name);
    NaN and infinite floats become ``None``."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, int):
        if not _INT64[0] <= value <= _INT64[1]:
            raise _IntegerTooLarge(_short_int(value))
        return int(value)
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, np.generic):
        return to_jsonable(value.item())
    if isinstance(value, np.ndarray):
        if value.dtype == bool and value.ndim == 2:
            return mask_to_rle(value)
        if value.dtype.kind in "biuf":
            return [to_jsonable(v) for v in value.tolist()] if value.ndim else to_jsonable(value.item())
        return _SKIP
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            c = to_jsonable(v)
            if c is not _SKIP:
                out[str(k)] = c
        return out
    if isinstance(value, (list, tuple)):
        items = [to_jsonable(v) for v in value]
        return _SKIP if any(v is _SKIP for v in items) else items
    if hasattr(value, "to_dict"):
        return to_jsonable(value.to_dict())
    return _SKIP


def _inside(relative: str) -> str:
    """A path that stays inside the output folder: absolute or ``..`` paths keep only their file name."""
    path = Path(relative)
    return path.name if path.is_absolute() or ".." in path.parts else path.as_posix()


def _write_unless_source(target: Path, source: Optional[str], write, data) -> None:
    """Write ``data`` to ``target`` unless ``target`` is the very file the sample was read from
    (writing the images into the dataset's own folder must never re-encode the originals)."""
    if source and target.exists() and Path(source).exists() and os.path.samefile(target, source):
        return
    write(target, data)


def _write_image(path: Path, rgb: np.ndarray) -> None:
    ext = path.suffix.lower() if path.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff") else ".png"
    ok, buf = cv2.imencode(ext, cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2BGR))
    if not ok:
        raise DataError("cannot encode image", path)
    atomic_write_bytes(path, buf.tobytes())


def _write_depth_mm(path: Path, depth: np.ndarray) -> None:
    mm = np.clip(np.round(np.asarray(depth, np.float64) * 1000.0), 0, 65535).astype(np.uint16)
    ok, buf = cv2.imencode(".png", mm)
    if not ok:
        raise DataError("cannot encode depth", path)
    atomic_write_bytes(path, buf.tobytes())
