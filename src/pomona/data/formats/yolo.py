"""YOLO txt labels (Ultralytics layout): boxes ``cls cx cy w h`` and segmentation polygons
``cls x1 y1 x2 y2 ...``, all normalised to 0..1, with the data yaml (``path``, ``train``/``val``/``test``,
``names``).

Layout: the label of ``<root>/images/<sub>/<stem>.<ext>`` is ``<root>/labels/<sub>/<stem>.txt``; where the
path has no ``images`` folder the txt lies beside the image. An image without a label file is a
background image (no instances), as in Ultralytics. A split entry of the yaml is a folder of images, a
``.txt`` list of image paths, or a list of either; relative entries are relative to ``path``, which is
itself relative to the yaml's folder.

Image sizes are read from the image headers when the dataset is opened (YOLO coordinates are
normalised), so a missing image listed in a split file raises :class:`ImageReadError` then.
Category names: the yaml's ``names``; for a bare folder ``classes.txt`` (one name a line) or
``categories``; otherwise ``class0, class1, ...`` up to the largest id found.

The data yaml is a small config file (a few KB even with a thousand names): it may be at most
:data:`MAX_DATA_YAML_BYTES` (1 MiB; YAML parsing in Python is slow, about 1 s per MiB, so the general
``max_annotation_bytes`` limit would let a 1 GiB yaml take many minutes), may not use YAML aliases
(``*name``: a few lines of nested aliases expand to billions of items, the "billion laughs"), and may
list at most ``max_classes`` names (:mod:`pomona.data.limits`). Each is an :class:`AnnotationError`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import yaml

from pomona.data.formats._common import (
    IMAGE_EXTENSIONS,
    RecordLoader,
    as_int,
    as_number,
    build_dataset,
    check_box,
    check_points,
    finish_record,
    image_size,
    _short,
    polygons_box,
    read_text,
    safe_relpath,
)
from pomona.data.limits import Limits, check_classes, check_regular_file, get_limits, resolve_limits
from pomona.data.sample import AnnotatedDataset
from pomona.errors import AnnotationError, ConfigError, DataError, EmptyDatasetError

__all__ = ["read_yolo", "read_yolo_yaml", "write_yolo", "write_yolo_yaml", "mask_polygon", "MAX_DATA_YAML_BYTES"]

#: The largest YOLO data yaml read (bytes). A data yaml is a few KB; PyYAML parses about 1 MiB a
#: second, so this keeps a crafted yaml (a million names) from taking minutes to open.
MAX_DATA_YAML_BYTES = 1 << 20


#: YAML nodes a data yaml may hold besides four per class name (paths, keys, download scripts).
MAX_DATA_YAML_EXTRA_NODES = 10_000
#: libyaml's safe loader where PyYAML has it (some 20x faster than the Python one); aliases are refused
#: by :func:`_check_yaml_nodes` before it runs.
_FAST_LOADER = getattr(yaml, "CSafeLoader", None)


def _check_yaml_nodes(text: str, max_nodes: int, path: Path) -> None:
    """One pass over the YAML events (in C with libyaml), stopping early: no aliases, at most
    ``max_nodes`` nodes. Bounds the time of the load that follows by the node count, not the bytes
    (a 1 MiB flow list of 500,000 one-letter names took over 10 s of CPU in the Python loader)."""
    nodes = 0
    events = yaml.parse(text, Loader=_FAST_LOADER) if _FAST_LOADER is not None else yaml.parse(text)
    for event in events:
        if isinstance(event, yaml.AliasEvent):
            mark = event.start_mark
            raise AnnotationError(f"malformed YAML at line {mark.line + 1} column {mark.column + 1}: aliases (*name) "
                                  "are not allowed in a YOLO data yaml", path)
        if isinstance(event, (yaml.ScalarEvent, yaml.SequenceStartEvent, yaml.MappingStartEvent)):
            nodes += 1
            if nodes > max_nodes:
                raise AnnotationError(f"data yaml holds over {max_nodes:,} YAML nodes (four per class name "
                                      f"within max_classes, plus {MAX_DATA_YAML_EXTRA_NODES:,}); a YOLO data yaml "
                                      "is a small config file", path)


class _NoAliasLoader(yaml.SafeLoader):
    """Safe YAML without aliases: a data yaml has no use for them, and ``*a`` repeated inside nested
    lists is a tiny file that expands to a huge structure (as :mod:`pomona.camera` refuses too)."""

    def compose_node(self, parent, index):  # type: ignore[override]
        if self.check_event(yaml.AliasEvent):
            raise yaml.composer.ComposerError(None, None, "aliases (*name) are not allowed in a YOLO data yaml",
                                              self.peek_event().start_mark)
        return super().compose_node(parent, index)


def read_yolo(
    path: Union[str, os.PathLike],
    *,
    image_root: Optional[Union[str, os.PathLike]] = None,
    box_to_mask: Optional[str] = None,
    categories: Optional[Sequence[str]] = None,
    split: Optional[str] = None,
    limits: Union[None, Limits, Dict[str, Any]] = None,
    allow_outside_root: Optional[bool] = None,
) -> AnnotatedDataset:
    """Read a YOLO data yaml (``split`` default ``"train"``) or a folder of images + labels.

    Class ids must index the names (yaml ``names``, ``classes.txt`` or ``categories``), or without names
    lie below ``max_classes``. Image paths are not confined to a root (Ultralytics' yaml ``path`` and
    list files are often absolute); ``allow_outside_root`` is accepted for a uniform signature."""
    lim = resolve_limits(limits, allow_outside_root=allow_outside_root)
    path = Path(path)
    loader = RecordLoader(path, box_to_mask, lim)
    if path.is_dir():
        yamls = sorted(p for p in path.iterdir() if p.suffix.lower() in (".yaml", ".yml"))
        if len(yamls) > 1 and not (path / "labels").is_dir():
            raise DataError(f"the folder holds {len(yamls)} yaml files; pass the data yaml itself", path)
        if len(yamls) == 1:
            return read_yolo(yamls[0], image_root=image_root, box_to_mask=box_to_mask, categories=categories,
                             split=split, limits=lim)
        root = path
        images = _images_in(path / "images" if (path / "images").is_dir() else path, recursive=True)
        names = categories if categories is not None else _classes_txt(path, lim)
    else:
        root, images, names = read_yolo_yaml(path, split or "train", lim)
        if categories is not None:
            names = _check_names(names, categories, path)
    if names is not None:
        check_classes(len(names), path, AnnotationError, limits=lim)
    if image_root is not None:
        root = Path(image_root)
    if not images:
        raise EmptyDatasetError("no images found", path)
    records = []
    max_class = -1
    for image_id, image_path in enumerate(images, start=1):
        record, top = _read_label(image_path, root, image_id, names, lim)
        max_class = max(max_class, top)
        records.append(record)
    if names is None:
        names = [f"class{i}" for i in range(max_class + 1)] or ["class0"]
    return build_dataset(list(names), records, loader, path, "yolo")


def _check_names(names: List[str], categories: Sequence[str], path: Path) -> List[str]:
    if list(names) != list(categories):
        raise AnnotationError(f"the yaml names {_short(list(names), 200)} differ from the requested categories "
                              f"{_short(list(categories), 200)}", path)
    return list(names)


def read_yolo_yaml(yaml_path: Path, split: str,
                   limits: Optional[Limits] = None) -> Tuple[Path, List[Path], Optional[List[str]]]:
    """Data yaml -> ``(root, image paths of split, names)``."""
    lim = limits or get_limits()
    too_big = (f"data yaml is over {MAX_DATA_YAML_BYTES:,} bytes (pomona.data.formats.yolo.MAX_DATA_YAML_BYTES); "
               "a YOLO data yaml is a small config file")
    if check_regular_file(yaml_path, AnnotationError, kind="annotation", what="data yaml",
                          limits=lim) > MAX_DATA_YAML_BYTES:
        raise AnnotationError(too_big, yaml_path)
    text = read_text(yaml_path, "data yaml", lim)
    if len(text) > MAX_DATA_YAML_BYTES:  # grew since the stat
        raise AnnotationError(too_big, yaml_path)
    try:
        _check_yaml_nodes(text, 4 * lim.max_classes + MAX_DATA_YAML_EXTRA_NODES, yaml_path)
        data = yaml.load(text, Loader=_FAST_LOADER if _FAST_LOADER is not None else _NoAliasLoader)  # noqa: S506
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1} column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise AnnotationError(f"malformed YAML{where}: {problem}", yaml_path) from None
    except RecursionError:
        raise AnnotationError("malformed YAML: nested too deeply", yaml_path) from None
    except (ValueError, TypeError, OverflowError) as exc:  # a value its constructor cannot build (2001-13-45)
        raise AnnotationError(f"malformed YAML ({_short(str(exc), 200)})", yaml_path) from None
    if not isinstance(data, dict):
        raise AnnotationError("YOLO data yaml must be a mapping with names and train/val", yaml_path)
    names = _names(data.get("names"), data.get("nc"), yaml_path, lim)
    base = data.get("path")
    if base is not None and not isinstance(base, str):
        raise AnnotationError("'path' must be a string", yaml_path)
    root = yaml_path.parent / base if base else yaml_path.parent
    if split not in data or data[split] is None:
        raise ConfigError(f"the data yaml has no {split!r} split (has: {[k for k in ('train', 'val', 'test') if data.get(k)]})",
                          yaml_path)
    entries = data[split] if isinstance(data[split], list) else [data[split]]
    images: List[Path] = []
    for entry in entries:
        if not isinstance(entry, str):
            raise AnnotationError(f"{split!r} entries must be paths, got {_short(entry)}", yaml_path)
        images += _split_images(root / entry, root, yaml_path, lim)
    return root, images, names


def _names(names: Any, nc: Any, yaml_path: Path, lim: Optional[Limits] = None) -> List[str]:
    if isinstance(names, (dict, list)):  # bounded before anything is sorted or converted
        check_classes(len(names), yaml_path, AnnotationError, limits=lim)
    if isinstance(names, dict):
        try:
            ids = sorted(int(k) for k in names)
        except (TypeError, ValueError):
            raise AnnotationError("'names' keys must be class ids", yaml_path) from None
        if ids != list(range(len(ids))):
            raise AnnotationError(f"'names' ids must be 0..{len(ids) - 1}, got {_short(ids, 80)}", yaml_path)
        names = [names[k] if k in names else names[str(k)] for k in ids]
    if not isinstance(names, list) or not names or not all(isinstance(n, (str, int)) for n in names):
        raise AnnotationError("'names' must be a non-empty list (or id -> name mapping) of class names", yaml_path)
    if nc is not None and as_int(nc, "'nc'", yaml_path) != len(names):
        raise AnnotationError(f"'nc' is {_short(nc)} but 'names' lists {len(names)} classes", yaml_path)
    return [str(n) for n in names]


def _split_images(entry: Path, root: Path, yaml_path: Path, lim: Limits) -> List[Path]:
    if entry.is_dir():
        return _images_in(entry, recursive=True)
    if entry.suffix.lower() == ".txt" and entry.is_file():
        lines = [ln.strip() for ln in read_text(entry, "image list", lim).splitlines() if ln.strip()]
        if any("\0" in ln for ln in lines):
            raise AnnotationError("image list holds a NUL character", entry)
        return [Path(ln) if Path(ln).is_absolute() else root / ln.lstrip("./") for ln in lines]
    if entry.suffix.lower() in IMAGE_EXTENSIONS:
        return [entry]
    raise AnnotationError(f"split entry {entry} is not a folder, image list or image", yaml_path)


#: entries (files and folders) a YOLO image folder may hold, recursively; ``POMONA_MAX_FOLDER_ENTRIES``
#: raises it. Bounds the walk of a split entry such as ``train: /`` (a yaml may name folders anywhere).
MAX_FOLDER_ENTRIES = 200_000


def _images_in(folder: Path, recursive: bool) -> List[Path]:
    cap = int(float(os.environ.get("POMONA_MAX_FOLDER_ENTRIES", MAX_FOLDER_ENTRIES)))
    try:
        found = []
        for n, p in enumerate(folder.rglob("*") if recursive else folder.iterdir(), start=1):
            if n > cap:
                raise DataError(f"the image folder holds over {cap:,} entries (pomona.data.formats.yolo."
                                f"MAX_FOLDER_ENTRIES; raise it with POMONA_MAX_FOLDER_ENTRIES): is this the "
                                f"dataset's folder?", folder)
            if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file():
                found.append(p)
        return sorted(found)
    except OSError as exc:  # no permission, a name too long, a link loop: not a readable image folder
        raise DataError(f"cannot list the image folder {_short(str(folder), 200)}: "
                        f"{exc.strerror or type(exc).__name__}", folder) from None


def _classes_txt(folder: Path, lim: Optional[Limits] = None) -> Optional[List[str]]:
    path = folder / "classes.txt"
    if not path.is_file():
        return None
    names = [ln.strip() for ln in read_text(path, "classes file", lim).splitlines() if ln.strip()]
    return names or None


def label_path_for(image_path: Path) -> Path:
    """``.../images/a/b.jpg`` -> ``.../labels/a/b.txt`` (the last ``images`` part); else beside the image."""
    parts = list(image_path.parts)
    for i in range(len(parts) - 2, -1, -1):
        if parts[i] == "images":
            return Path(*parts[:i], "labels", *parts[i + 1 :]).with_suffix(".txt")
    return image_path.with_suffix(".txt")


def _read_label(image_path: Path, root: Path, image_id: int, names: Optional[Sequence[str]],
                lim: Optional[Limits] = None) -> Tuple[dict, int]:
    lim = lim or get_limits()
    width, height = image_size(image_path, lim)
    label_path = label_path_for(image_path)
    record: Dict[str, Any] = {
        "file_name": safe_relpath(image_path, root), "image_path": image_path, "width": width, "height": height,
        "image_id": image_id, "annotation_file": label_path, "meta": {"annotation_file": os.fspath(label_path)},
    }
    boxes, labels, attrs, segs = [], [], [], []
    top = -1
    lines = read_text(label_path, "label file", lim).splitlines() if label_path.is_file() else []
    for n, line in enumerate(lines, start=1):
        tokens = line.split()
        if not tokens:
            continue
        parsed = _parse_line(tokens, n, width, height, label_path)
        cls, box, seg = parsed
        if names is not None and cls >= len(names):
            raise AnnotationError(f"line {n}: unknown category id {cls} (the dataset has {len(names)})", label_path)
        if names is None and cls >= lim.max_classes:
            raise AnnotationError(
                f"line {n}: class id {cls} without a names list (classes.txt) is over the {lim.describe('max_classes')}",
                label_path,
            )
        top = max(top, cls)
        if box is None:
            continue
        if len(boxes) >= lim.max_instances:
            raise AnnotationError(f"more than {lim.max_instances:,} instances in one image, over the "
                                  f"{lim.describe('max_instances')}", label_path)
        boxes.append(box)
        labels.append(cls)
        attrs.append({})
        segs.append(seg)
    return finish_record(record, boxes, labels, attrs, segs), top


def _parse_line(tokens: List[str], n: int, width: int, height: int, label_path: Path):
    cls = as_int(tokens[0], f"line {n} class id", label_path)
    if cls < 0:
        raise AnnotationError(f"line {n}: negative class id {cls}", label_path)
    values = np.array([as_number(t, f"line {n} coordinate", label_path) for t in tokens[1:]], np.float64)
    scale = np.array([width, height], np.float64)
    if len(values) == 4:
        cx, cy, w, h = values * np.tile(scale, 2)
        if w < 0 or h < 0:
            raise AnnotationError(f"line {n}: negative box width or height", label_path)
        box = check_box((cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2), width, height, f"line {n} box", label_path)
        return cls, box, None
    if len(values) >= 6 and len(values) % 2 == 0:
        pts = check_points(values.reshape(-1, 2) * scale, width, height, f"line {n} polygon", label_path)
        polygon = pts.reshape(-1).tolist()
        box = check_box(tuple(polygons_box([polygon])), width, height, f"line {n} polygon", label_path)
        return cls, box, {"polygons": [polygon]}
    raise AnnotationError(
        f"line {n}: expected 'cls cx cy w h' or 'cls x1 y1 x2 y2 x3 y3 ...', got {len(tokens)} values", label_path
    )


def mask_polygon(mask: np.ndarray) -> Optional[np.ndarray]:
    """The outline of a mask's largest connected part as ``float64[K, 2]`` (x, y) pixel corners, or
    None for an empty mask. Ultralytics stores one polygon per instance; a mask in several parts
    keeps its largest part (what Ultralytics' own converters do)."""
    import cv2

    contours, _ = cv2.findContours(np.ascontiguousarray(mask, np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    largest = max(contours, key=cv2.contourArea).reshape(-1, 2).astype(np.float64)
    if len(largest) < 3:  # a line or a point: its box corners
        x0, y0 = largest.min(0)
        x1, y1 = largest.max(0) + 1
        return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], np.float64)
    return largest + 0.5  # pixel centres of the boundary pixels


def write_yolo(samples: Sequence[Any], root: Union[str, "os.PathLike[str]"], split: str, *,
               segments: bool = True, link_images: bool = True) -> Dict[str, int]:
    """Write samples in the Ultralytics layout ``root/images/<split>/`` + ``root/labels/<split>/``.

    Each instance becomes ``cls x1 y1 x2 y2 ...`` (its mask's outline, :func:`mask_polygon`) when
    ``segments`` and it has a mask, else ``cls cx cy w h``; coordinates normalised to 0..1. Images
    are linked (or copied with ``link_images=False``) under a name made unique by the image id.
    Label files are written atomically. Returns counts of images, instances and polygons.
    """
    import shutil

    from pomona.utils.io import atomic_write_text

    root = Path(root)
    images_dir, labels_dir = root / "images" / split, root / "labels" / split
    images_dir.mkdir(parents=True, exist_ok=True)
    labels_dir.mkdir(parents=True, exist_ok=True)
    counts = {"images": 0, "instances": 0, "polygons": 0}
    records = getattr(samples, "records", None)
    for index in range(len(samples)):
        sample = samples[index]
        src = Path(records[index]["image_path"]) if records is not None else None
        stem = f"{int(sample.image_id):06d}_{Path(sample.file_name or f'image{index}').stem}"
        lines = []
        height, width = sample.height, sample.width
        inst = sample.instances
        for i in range(len(inst)):
            cls = int(inst.labels[i])
            polygon = mask_polygon(inst.masks[i]) if segments and inst.masks is not None else None
            if polygon is not None:
                xy = np.clip(polygon / [width, height], 0.0, 1.0).reshape(-1)
                lines.append(" ".join([str(cls)] + [f"{v:.6f}" for v in xy]))
                counts["polygons"] += 1
            else:
                x0, y0, x1, y1 = (float(v) for v in inst.boxes[i])
                lines.append(f"{cls} {(x0 + x1) / 2 / width:.6f} {(y0 + y1) / 2 / height:.6f} "
                             f"{(x1 - x0) / width:.6f} {(y1 - y0) / height:.6f}")
            counts["instances"] += 1
        if src is not None and src.is_file():
            dst = images_dir / f"{stem}{src.suffix.lower()}"
            if not dst.exists():
                if link_images:
                    os.symlink(src.resolve(), dst)
                else:
                    shutil.copyfile(src, dst)
        else:  # a sample without a file (synthetic): write its pixels
            import cv2

            dst = images_dir / f"{stem}.png"
            ok, buf = cv2.imencode(".png", np.ascontiguousarray(sample.image[:, :, ::-1]))
            if not ok:
                raise DataError("cannot encode the image as PNG", dst)
            from pomona.utils.io import atomic_write_bytes

            atomic_write_bytes(dst, buf.tobytes())
        atomic_write_text(labels_dir / f"{dst.stem}.txt", "\n".join(lines) + ("\n" if lines else ""))
        counts["images"] += 1
    return counts


def write_yolo_yaml(root: Union[str, "os.PathLike[str]"], categories: Sequence[str], splits: Sequence[str]) -> Path:
    """``root/data.yaml`` naming the splits written by :func:`write_yolo` and the class names."""
    from pomona.utils.io import atomic_write_text

    root = Path(root)
    data = {"path": str(root.resolve()), **{s: f"images/{s}" for s in splits},
            "names": {i: str(n) for i, n in enumerate(categories)}}
    atomic_write_text(root / "data.yaml", yaml.safe_dump(data, sort_keys=False))
    return root / "data.yaml"
