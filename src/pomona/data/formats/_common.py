"""Pieces every format reader shares: safe parsing, image/depth reading, box checks, the lazy loader.

A reader turns an annotation file into a list of *records* (plain dicts, picklable, cheap) and a
:class:`RecordLoader` that decodes one record into a :class:`~pomona.data.sample.Sample`. A record holds:

- ``file_name`` (relative to the image root), ``image_path`` (absolute), ``width``, ``height``, ``image_id``;
- ``boxes`` ``float32[N, 4]`` xyxy, ``labels`` ``int64[N]``, ``attributes`` (one dict per instance);
- ``segmentations``: one entry per instance, ``None`` (box only) or a dict
  ``{"polygons": [[x0, y0, ...], ...]}`` / ``{"rle": {...}}`` / ``{"circle": (cx, cy, r)}`` /
  ``{"label_png": path, "value": int}`` / ``{"union": [entries]}`` (decoded lazily);
- optional ``depth_path``, ``depth_scale``, ``depth_unit``, ``intrinsics`` (dict), ``embedded_image``
  (the Labelme json holding ``imageData``), ``meta``.
"""

from __future__ import annotations

import base64
import json
import math
import os
import re
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import cv2
import numpy as np

from pomona.camera import Intrinsics
from pomona.data.limits import (
    Limits,
    check_classes,
    check_instances,
    check_pixels,
    check_regular_file,
    get_limits,
    is_regular_file,
    read_file,
)
from pomona.data.sample import AnnotatedDataset, Instances, Sample
from pomona.errors import (
    AnnotationError,
    CameraError,
    DataError,
    EmptyDatasetError,
    ImageReadError,
    PomonaError,
    SizeMismatchError,
    short_repr,
)
from pomona.ops.masks import (
    ellipse_masks_from_boxes,
    polygons_to_mask,
    rle_counts_total,
    rle_to_mask,
)

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")

#: Coordinates may overshoot the image by this many pixels (annotation tools round, and
#: float boxes such as AppleBBCH81's end at 640.0000000000001); they are clipped silently.
#: Anything further outside is an annotation mistake and raises :class:`AnnotationError`.
CLIP_TOLERANCE_PX = 2.0

BOX_TO_MASK_METHODS = ("ellipse",)


# ----------------------------------------------------------------------------- parsing
def read_annotation_bytes(path: Path, what: str = "annotation file", limits: Optional[Limits] = None) -> bytes:
    """A regular file within ``max_annotation_bytes``, else :class:`AnnotationError` naming it."""
    return read_file(path, AnnotationError, kind="annotation", what=what, limits=limits)


def read_json(path: Path, what: str = "annotation file", limits: Optional[Limits] = None) -> Any:
    """JSON file -> object; every failure is an :class:`AnnotationError` naming the file (and line/column)."""
    try:
        text = read_annotation_bytes(path, what, limits).decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise AnnotationError(f"{what} is not UTF-8 text (byte {exc.start})", path) from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise AnnotationError(f"malformed JSON at line {exc.lineno} column {exc.colno}: {exc.msg}", path) from None
    except RecursionError:
        raise AnnotationError("malformed JSON: nested too deeply", path) from None
    except ValueError as exc:  # e.g. an integer of more digits than Python converts (4300)
        raise AnnotationError(f"malformed JSON ({exc})", path) from None


def read_text(path: Path, what: str = "annotation file", limits: Optional[Limits] = None) -> str:
    try:
        return read_annotation_bytes(path, what, limits).decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise AnnotationError(f"{what} is not UTF-8 text (byte {exc.start})", path) from None


def as_number(value: Any, what: str, source: Any) -> float:
    """A finite float from JSON/XML/text, or an :class:`AnnotationError` saying which value is wrong."""
    if isinstance(value, bool):
        raise AnnotationError(f"{what} must be a number, got {value!r}", source)
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise AnnotationError(f"{what} must be a number, got {_short(value)}", source) from None
    except OverflowError:  # an integer too large for a float (a JSON / YAML 10**400)
        raise AnnotationError(f"{what} must be finite, got {_short(value)}", source) from None
    if not math.isfinite(number):
        raise AnnotationError(f"{what} must be finite, got {_short(value)}", source)
    return number


INT64_MAX = 2**63 - 1


def as_int(value: Any, what: str, source: Any) -> int:
    """An integer that fits int64 (what numpy, pycocotools and most COCO tools hold), from an int,
    an integral float or a decimal string (parsed exactly), else an :class:`AnnotationError`."""
    if isinstance(value, int) and not isinstance(value, bool):
        number = value
    elif isinstance(value, str) and len(value) < 100 and re.fullmatch(r"\s*[+-]?[0-9]+\s*", value):
        number = int(value)
    else:
        real = as_number(value, what, source)
        if real != int(real):
            raise AnnotationError(f"{what} must be an integer, got {_short(value)}", source)
        number = int(real)
    if not -INT64_MAX - 1 <= number <= INT64_MAX:
        raise AnnotationError(f"{what} must be an integer within int64 (|value| < 2**63), got {_short(value)}", source)
    return number


def as_numbers(value: Any, what: str, source: Any, length: Optional[int] = None) -> List[float]:
    if not isinstance(value, (list, tuple)):
        raise AnnotationError(f"{what} must be a list of numbers, got {_short(value)}", source)
    if length is not None and len(value) != length:
        raise AnnotationError(f"{what} must have {length} numbers, got {len(value)}", source)
    return [as_number(v, what, source) for v in value]


def expect(obj: Any, kind: type, what: str, source: Any) -> Any:
    if not isinstance(obj, kind):
        raise AnnotationError(f"{what} must be a {_kind_name(kind)}, got {_short(obj)}", source)
    return obj


def _kind_name(kind: type) -> str:
    return {dict: "JSON object", list: "list", str: "string"}.get(kind, kind.__name__)


def _short(value: Any, limit: int = 40) -> str:
    """A short ``repr`` for a message, bounded in length *and* time (see :func:`pomona.errors.short_repr`:
    an expanded YAML alias bomb or a 400-digit integer is never converted to text in full)."""
    return short_repr(value, limit)


# ----------------------------------------------------------------------------- geometry checks
def check_box(box: Sequence[float], width: int, height: int, what: str, source: Any) -> Optional[np.ndarray]:
    """Validate one xyxy box against the image; clip a small overshoot.

    Returns the clipped ``float32[4]`` box, or ``None`` when it has no area left (degenerate).
    Raises :class:`AnnotationError` when the box is inverted or lies more than
    :data:`CLIP_TOLERANCE_PX` outside the image.
    """
    x1, y1, x2, y2 = (float(v) for v in box)
    if x2 < x1 or y2 < y1:
        raise AnnotationError(f"{what} has negative width or height ({x1:g}, {y1:g}, {x2:g}, {y2:g})", source)
    tol = CLIP_TOLERANCE_PX
    if x1 < -tol or y1 < -tol or x2 > width + tol or y2 > height + tol:
        raise AnnotationError(
            f"{what} ({x1:g}, {y1:g}, {x2:g}, {y2:g}) lies outside the {width}x{height} image", source
        )
    clipped = np.array(
        [min(max(x1, 0.0), width), min(max(y1, 0.0), height), min(max(x2, 0.0), width), min(max(y2, 0.0), height)],
        np.float32,
    )
    if clipped[2] <= clipped[0] or clipped[3] <= clipped[1]:
        return None
    return clipped


def check_points(points: np.ndarray, width: int, height: int, what: str, source: Any) -> np.ndarray:
    """``float[K, 2]`` polygon points -> clipped copy; grossly outside -> :class:`AnnotationError`."""
    tol = CLIP_TOLERANCE_PX
    if len(points) and (
        points[:, 0].min() < -tol or points[:, 1].min() < -tol
        or points[:, 0].max() > width + tol or points[:, 1].max() > height + tol
    ):
        raise AnnotationError(f"{what} has points outside the {width}x{height} image", source)
    out = points.astype(np.float64).copy()
    np.clip(out[:, 0], 0, width, out=out[:, 0])
    np.clip(out[:, 1], 0, height, out=out[:, 1])
    return out


def polygons_box(polygons: Sequence[Sequence[float]]) -> np.ndarray:
    pts = np.concatenate([np.asarray(p, np.float64).reshape(-1, 2) for p in polygons])
    return np.array([pts[:, 0].min(), pts[:, 1].min(), pts[:, 0].max(), pts[:, 1].max()], np.float32)


def image_size(path: Path, limits: Optional[Limits] = None) -> tuple:
    """``(width, height)`` from the image header only (no decoding), within the limits
    (a regular file of at most ``max_image_bytes``, at most ``max_image_pixels``)."""
    from pomona.data._image_header import FORMAT_NAMES, HeaderError, header_size

    lim = limits or get_limits()
    check_regular_file(path, ImageReadError, kind="image", what="image file", limits=lim)
    try:
        with open(path, "rb") as fh:
            size = header_size(fh)
    except HeaderError as exc:
        raise ImageReadError(f"not a readable image ({exc})", path) from None
    except OSError as exc:
        raise ImageReadError(f"cannot read image file ({exc.strerror or exc})", path) from None
    if size is None:
        raise ImageReadError(f"not a readable image (unknown format; expected {FORMAT_NAMES})", path)
    check_pixels(size.width, size.height, path, ImageReadError, what="image", limits=lim)
    if size.width <= 0 or size.height <= 0:
        raise ImageReadError(f"image is empty ({size.width}x{size.height} pixels)", path)
    return size.width, size.height


def find_image(candidates: Sequence[Path], source: Any = None, what: str = "image file") -> Optional[Path]:
    """The first candidate that is a regular file, else ``None``; a candidate that cannot even be
    looked up (a name too long, a link loop, ...) raises :class:`AnnotationError` naming ``source``
    (the annotation file that named it) instead of an ``OSError``."""
    for path in candidates:
        if is_regular_file(path, AnnotationError, what=what, source=source):
            return path
    return None


# ----------------------------------------------------------------------------- pixels
def decode_image_bytes(data: bytes, source: Any, limits: Optional[Limits] = None) -> np.ndarray:
    """Encoded image bytes -> ``uint8[H, W, 3]`` RGB (header size checked before decoding)."""
    from pomona.data.io import decode_image

    bgr = decode_image(data, source, ImageReadError, cv2.IMREAD_COLOR, limits)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_image_rgb(path: Path, limits: Optional[Limits] = None) -> np.ndarray:
    """Image file -> ``uint8[H, W, 3]`` RGB; missing, truncated or unreadable -> :class:`ImageReadError` naming it."""
    from pomona.data.io import read_color

    return read_color(path, limits=limits)


def read_depth(path: Path, scale: Optional[float] = None, unit: Optional[str] = None,
               limits: Optional[Limits] = None) -> np.ndarray:
    """Depth image -> ``float32[H, W]`` metres (0 = no depth), via :func:`pomona.data.io.read_depth`.

    ``unit`` ``None`` means the storage's convention (millimetres for integer images).
    """
    from pomona.data.io import read_depth as io_read_depth

    return io_read_depth(path, scale=scale, unit=unit, limits=limits)


# ----------------------------------------------------------------------------- masks
def decode_segmentation(
    seg: Dict[str, Any], height: int, width: int, source: Any, cache: Optional[dict] = None,
    limits: Optional[Limits] = None,
) -> np.ndarray:
    """One record segmentation entry -> ``bool[H, W]`` (``cache`` keeps label images read for one sample)."""
    if "polygons" in seg:
        return polygons_to_mask(seg["polygons"], height, width)
    if "rle" in seg:
        return decode_rle(seg["rle"], height, width, source)
    if "circle" in seg:
        cx, cy, r = seg["circle"]
        # The inscribed ellipse of the circle's square is the disk of pixel centres within r
        # (cv2.circle draws the rim too, which inflates small disks by ~10%).
        return ellipse_masks_from_boxes(np.array([[cx - r, cy - r, cx + r, cy + r]]), height, width)[0]
    if "union" in seg:
        mask = np.zeros((height, width), bool)
        for part in seg["union"]:
            mask |= decode_segmentation(part, height, width, source, cache, limits)
        return mask
    if "label_png" in seg:
        cache = {} if cache is None else cache
        if seg["label_png"] not in cache:
            cache[seg["label_png"]] = read_label_image(Path(seg["label_png"]), limits)
        labels = cache[seg["label_png"]]
        if labels.shape != (height, width):
            raise SizeMismatchError(
                f"label image is {labels.shape[1]}x{labels.shape[0]} but the image is {width}x{height}",
                seg["label_png"],
            )
        return labels == seg["value"]
    raise AnnotationError(f"unknown segmentation entry {sorted(seg)}", source)


def check_rle(rle: Any, height: int, width: int, what: str, source: Any) -> Dict[str, Any]:
    """Validate a COCO RLE before pycocotools sees it (its decoder has no bounds checks)."""
    expect(rle, dict, what, source)
    size = rle.get("size")
    if not isinstance(size, (list, tuple)) or len(size) != 2:
        raise AnnotationError(f"{what} needs 'size': [height, width]", source)
    h, w = (as_int(v, f"{what} size", source) for v in size)
    if (h, w) != (height, width):
        raise AnnotationError(f"{what} is {w}x{h} but its image is {width}x{height}", source)
    counts = rle.get("counts")
    if not isinstance(counts, (str, list)):
        raise AnnotationError(f"{what} 'counts' must be a string or a list of integers", source)
    try:
        total = rle_counts_total(counts)
    except (ValueError, UnicodeEncodeError) as exc:
        raise AnnotationError(f"{what} has malformed counts ({exc})", source) from None
    if total != h * w:
        raise AnnotationError(f"{what} runs add up to {total} pixels, expected {h}x{w} = {h * w}", source)
    return {"size": [h, w], "counts": counts}


def decode_rle(rle: Dict[str, Any], height: int, width: int, source: Any) -> np.ndarray:
    rle = check_rle(rle, height, width, "RLE mask", source)
    return rle_to_mask(rle, height, width)


def read_label_image(path: Path, limits: Optional[Limits] = None) -> np.ndarray:
    """Instance label PNG -> ``int64[H, W]`` ids (0 = background).

    Single-channel 8/16/32-bit images give their values directly; colour-coded images (one colour per
    instance, black background) get ids 1..K in the order of their colours' first appearance
    (row-major), which is stable for a given file. The file, its header and a colour-coded image's
    number of colours are checked against the limits (:mod:`pomona.data.limits`) before the ids are made.
    """
    from pomona.data.io import decode_image

    lim = limits or get_limits()
    data = read_file(path, ImageReadError, kind="image", what="label image", limits=lim)
    raw = decode_image(data, path, ImageReadError, cv2.IMREAD_UNCHANGED, lim, what="label image")
    if raw.dtype.kind not in "ui":
        raise ImageReadError(f"label image must hold integers, got {raw.dtype}", path)
    if raw.ndim == 2:
        _check_label_count(raw, path, lim)
        return raw.astype(np.int64)
    channels = raw[..., :3]
    if (channels == channels[..., :1]).all():
        _check_label_count(channels[..., 0], path, lim)
        return channels[..., 0].astype(np.int64)
    flat = channels.reshape(-1, 3)
    if raw.dtype.itemsize <= 2:  # one integer code per colour
        bits = 8 * raw.dtype.itemsize
        wide = np.uint32 if bits == 8 else np.uint64
        codes = (flat[:, 0].astype(wide) << (2 * bits)) | (flat[:, 1].astype(wide) << bits) | flat[:, 2].astype(wide)
        uniq, first, inverse = np.unique(codes, return_index=True, return_inverse=True)
        nonzero = uniq != 0
    else:
        uniq, first, inverse = np.unique(flat, axis=0, return_index=True, return_inverse=True)
        nonzero = uniq.any(axis=1)
    check_instances(int(np.count_nonzero(nonzero)), 0, 0, path, AnnotationError, with_masks=False, limits=lim)
    order = np.argsort(first)
    order = order[nonzero[order]]  # colours other than black, by first appearance
    ids = np.zeros(len(uniq), np.int64)
    ids[order] = np.arange(1, len(order) + 1)
    return ids[inverse.reshape(-1)].reshape(channels.shape[:2])


def _check_label_count(ids: np.ndarray, path: Any, lim: Limits) -> None:
    """Distinct non-zero ids of a single-channel label image within ``max_instances``."""
    if ids.dtype.itemsize == 1 and lim.max_instances >= 255:
        return  # 8 bits cannot hold more
    if ids.dtype.itemsize <= 2 and ids.dtype.kind == "u":
        count = int(np.count_nonzero(np.bincount(ids.reshape(-1), minlength=1)[1:]))
    else:
        values = np.unique(ids)
        count = int(np.count_nonzero(values))
    check_instances(count, 0, 0, path, AnnotationError, with_masks=False, limits=lim)


# ----------------------------------------------------------------------------- loader
class RecordLoader:
    """``record -> Sample``; picklable, so datasets work with ``DataLoader(num_workers > 0)``.

    Args:
        source: the annotation file or folder (for messages).
        box_to_mask: ``"ellipse"`` to give box-only instances the ellipse inscribed in their box.
        limits: the :class:`~pomona.data.limits.Limits` samples are decoded with; by default those in
            force when the loader is made (kept, so that ``DataLoader`` workers use them too).
    """

    def __init__(self, source: Any, box_to_mask: Optional[str] = None, limits: Optional[Limits] = None):
        if box_to_mask is not None and box_to_mask not in BOX_TO_MASK_METHODS:
            raise DataError(f"unknown box-to-mask method {box_to_mask!r}; expected one of {BOX_TO_MASK_METHODS}")
        self.source = source
        self.box_to_mask = box_to_mask
        self.limits = limits if limits is not None else get_limits()

    @property
    def _limits(self) -> Limits:
        return getattr(self, "limits", None) or get_limits()  # loaders pickled before limits existed

    def __call__(self, record: Dict[str, Any]) -> Sample:
        image = self.load_image(record)
        height, width = image.shape[:2]
        if (width, height) != (record["width"], record["height"]):
            raise SizeMismatchError(
                f"image is {width}x{height} but the annotations say {record['width']}x{record['height']}",
                record["image_path"],
            )
        instances = self.load_instances(record)
        depth, intrinsics = self.load_depth(record)
        meta = dict(record.get("meta", {}))
        meta.setdefault("source", os.fspath(self.source) if self.source is not None else None)
        meta["image_path"] = os.fspath(record["image_path"])
        for key in ("depth_file", "depth_path"):
            if record.get(key):
                meta[key] = os.fspath(record[key])
        if record.get("intrinsics") is not None:
            meta["intrinsics"] = dict(record["intrinsics"])
        return Sample(
            image=image,
            instances=instances,
            depth=depth,
            intrinsics=intrinsics,
            image_id=int(record["image_id"]),
            file_name=record["file_name"],
            meta=meta,
        )

    def load_image(self, record: Dict[str, Any]) -> np.ndarray:
        path = Path(record["image_path"])
        if not path.exists():
            if record.get("embedded_image"):
                return self._embedded_image(Path(record["embedded_image"]), self._limits)
            listed = record.get("annotation_file", self.source)
            raise ImageReadError(f"image file not found (listed in {os.fspath(listed)})", path)
        return read_image_rgb(path, self._limits)  # refuses folders, devices, pipes and oversized files

    @staticmethod
    def _embedded_image(json_path: Path, limits: Optional[Limits] = None) -> np.ndarray:
        data = read_json(json_path, limits=limits)
        encoded = data.get("imageData") if isinstance(data, dict) else None
        if not isinstance(encoded, str):
            raise ImageReadError("image file not found and the json has no imageData", json_path)
        try:
            raw = base64.b64decode(encoded, validate=False)
        except (ValueError, TypeError) as exc:
            raise ImageReadError(f"imageData is not base64 ({exc})", json_path) from None
        return decode_image_bytes(raw, json_path, limits)

    def load_instances(self, record: Dict[str, Any]) -> Instances:
        """The record's instances with masks decoded (or derived), without reading the image."""
        height, width = record["height"], record["width"]
        boxes, labels = record["boxes"], record["labels"]
        attributes = [dict(a) for a in record["attributes"]]
        segs = record.get("segmentations") or [None] * len(boxes)
        have = [s is not None for s in segs]
        src = record.get("annotation_file", self.source)
        lim = self._limits
        check_pixels(width, height, src, AnnotationError, limits=lim)
        with_masks = bool(len(boxes)) and (self.box_to_mask is not None or any(have))
        check_instances(len(boxes), height, width, src, AnnotationError, with_masks=with_masks, limits=lim)
        cache: dict = {}
        if len(boxes) and all(have):
            masks = np.stack([decode_segmentation(s, height, width, src, cache, lim) for s in segs])
        elif len(boxes) and (self.box_to_mask or any(have)):
            # Some (or all) instances lack a mask: derive it, or (no box_to_mask) leave it empty and
            # say so in ``mask_missing`` so that writers keep them box-only.
            masks = np.zeros((len(boxes), height, width), bool)
            missing = [i for i, h in enumerate(have) if not h]
            if self.box_to_mask:
                masks[missing] = ellipse_masks_from_boxes(boxes[missing], height, width)
            for i, seg in enumerate(segs):
                if seg is not None:
                    masks[i] = decode_segmentation(seg, height, width, src, cache, lim)
            for i in missing:
                attributes[i]["mask_derived" if self.box_to_mask else "mask_missing"] = True
        elif not len(boxes) and (record.get("has_masks") or record.get("partial_masks") or self.box_to_mask):
            masks = np.zeros((0, height, width), bool)
        else:
            masks = None
        return Instances(boxes.copy(), labels.copy(), masks, attributes)

    def load_depth(self, record: Dict[str, Any]):
        depth = intrinsics = None
        if record.get("depth_path"):
            depth = read_depth(Path(record["depth_path"]), record.get("depth_scale"), record.get("depth_unit"),
                               self._limits)
            if depth.shape != (record["height"], record["width"]):
                raise SizeMismatchError(
                    f"depth is {depth.shape[1]}x{depth.shape[0]} but the image is "
                    f"{record['width']}x{record['height']}",
                    record["depth_path"],
                )
        if record.get("intrinsics") is not None:
            intrinsics = make_intrinsics(record["intrinsics"], record.get("annotation_file", self.source))
            if intrinsics.size != (record["width"], record["height"]):
                raise SizeMismatchError(
                    f"intrinsics are for {intrinsics.width}x{intrinsics.height} but the image is "
                    f"{record['width']}x{record['height']}",
                    record.get("annotation_file", self.source),
                )
        return depth, intrinsics


def make_intrinsics(data: Any, source: Any) -> Intrinsics:
    if not isinstance(data, dict):
        raise CameraError(f"intrinsics must be a JSON object, got {_short(data)}", source)
    try:
        return Intrinsics.from_dict(data, source=source)
    except PomonaError:
        raise
    except Exception as exc:  # from_dict may meet odd JSON types (lists for numbers, ...)
        raise CameraError(f"malformed intrinsics ({type(exc).__name__}: {exc})", source) from None


def finish_record(
    record: Dict[str, Any], boxes: List[np.ndarray], labels: List[int], attributes: List[dict], segs: List[Any]
) -> Dict[str, Any]:
    record["boxes"] = np.asarray(boxes, np.float32).reshape(-1, 4)
    record["labels"] = np.asarray(labels, np.int64).reshape(-1)
    record["attributes"] = attributes
    record["segmentations"] = segs
    return record


def build_dataset(
    categories: Sequence[str],
    records: List[Dict[str, Any]],
    loader: "RecordLoader",
    source: Any,
    fmt: str,
    warnings: Sequence[str] = (),
    category_ids: Optional[Sequence[int]] = None,
) -> AnnotatedDataset:
    """Wrap records into an :class:`AnnotatedDataset` and set the mask flags consistently.

    Every record's size, instance count and mask memory are checked against the loader's limits
    here, before any image or mask is decoded (:mod:`pomona.data.limits`)."""
    if not records:
        raise EmptyDatasetError("the dataset holds no images", source)
    lim = loader._limits
    check_classes(len(categories), source, AnnotationError, limits=lim)
    segs = [s for r in records for s in (r.get("segmentations") or [])]
    derived = loader.box_to_mask if loader.box_to_mask and any(s is None for s in segs) else None
    has_masks = dataset_has_masks(records) or bool(derived)
    partial = not has_masks and any(s is not None for s in segs)
    for record in records:
        where = record.get("annotation_file", source)
        check_pixels(record["width"], record["height"], where, AnnotationError, limits=lim)
        n = len(record.get("boxes", ()))
        record_masks = n > 0 and (bool(loader.box_to_mask) or any(s is not None for s in record.get("segmentations") or []))
        check_instances(n, record["height"], record["width"], where, AnnotationError, with_masks=record_masks, limits=lim)
    for record in records:
        record["has_masks"] = has_masks
        record["partial_masks"] = partial
    dataset = AnnotatedDataset(categories, records, loader, source=source, has_masks=has_masks, masks_derived=derived)
    dataset.format = fmt
    dataset.warnings = list(warnings)
    dataset.category_ids = list(category_ids) if category_ids is not None else list(range(1, len(categories) + 1))
    return dataset


def dataset_has_masks(records: Sequence[Dict[str, Any]]) -> bool:
    """True when every instance of every record carries a segmentation (and there is at least one)."""
    segs = [s for r in records for s in (r.get("segmentations") or [])]
    return bool(segs) and all(s is not None for s in segs)


def resolve_categories(
    found: Sequence[str], categories: Optional[Sequence[str]], source: Any
) -> List[str]:
    """The dataset's category list: ``categories`` when given (every found name must be in it), else ``found``."""
    if categories is None:
        return list(found)
    categories = list(categories)
    unknown = [name for name in found if name not in categories]
    if unknown:
        raise AnnotationError(f"unknown category {unknown[0]!r}; expected one of {categories}", source)
    return categories


def safe_relpath(path: Path, root: Path) -> str:
    try:
        return Path(os.path.relpath(path, root)).as_posix()
    except ValueError:  # different drives on Windows
        return Path(path).as_posix()
