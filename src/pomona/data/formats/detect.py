"""Which format a path holds, from its name and (for json) its top-level keys."""

from __future__ import annotations

from pathlib import Path
import importlib
from collections.abc import Mapping
from typing import Callable, Optional

from pomona.data.formats._common import IMAGE_EXTENSIONS, read_json
from pomona.data.formats.coco import looks_like_coco, single_coco_json  # noqa: F401 - single_coco_json lived here
from pomona.data.limits import Limits
from pomona.errors import AnnotationError, DataError

__all__ = ["FORMATS", "detect_format"]


_READERS = {
    "coco": ("pomona.data.formats.coco", "read_coco"),
    "labelme": ("pomona.data.formats.labelme", "read_labelme"),
    "voc": ("pomona.data.formats.voc", "read_voc"),
    "yolo": ("pomona.data.formats.yolo", "read_yolo"),
    "label_png": ("pomona.data.formats.label_png", "read_label_png"),
}


class _Formats(Mapping):
    """Format name -> reader function, each module imported on first use."""

    def __getitem__(self, key: str) -> Callable:
        module, name = _READERS[key]
        return getattr(importlib.import_module(module), name)

    def __iter__(self):
        return iter(_READERS)

    def __len__(self) -> int:
        return len(_READERS)


FORMATS = _Formats()


def detect_format(path: Path, limits: Optional[Limits] = None) -> str:
    """``"coco" | "labelme" | "voc" | "yolo" | "label_png"`` for ``path``, or :class:`DataError`.

    - ``.json``: COCO when it has ``images`` + ``annotations``/``categories``; Labelme when it has ``shapes``.
    - ``.xml``: VOC. ``.yaml``/``.yml``: YOLO data file.
    - folder: ``Annotations/`` or ``*.xml`` -> VOC; ``labels/`` or ``*.txt`` beside images -> YOLO;
      ``masks/`` beside ``images/`` or ``*_instances.png`` -> label PNG; ``*.json`` with ``shapes`` -> Labelme;
      a folder holding exactly one COCO json -> COCO (that file is read).
    """
    path = Path(path)
    if path.is_file():
        suffix = path.suffix.lower()
        if suffix == ".json":
            data = read_json(path, limits=limits)
            if looks_like_coco(data):
                return "coco"
            if isinstance(data, dict) and "shapes" in data:
                return "labelme"
            raise AnnotationError("json is neither COCO (images/annotations) nor Labelme (shapes)", path)
        if suffix == ".xml":
            return "voc"
        if suffix in (".yaml", ".yml"):
            return "yolo"
        raise DataError(f"cannot tell the dataset format of a {suffix or 'suffix-less'} file", path)
    if not path.exists():
        raise DataError("dataset path not found", path)
    if not path.is_dir():
        raise DataError("dataset path is neither a file nor a folder", path)
    return _detect_folder(path, limits)


def _detect_folder(path: Path, limits: Optional[Limits] = None) -> str:
    names = [p for p in path.iterdir()]
    files = [p for p in names if p.is_file()]
    if (path / "Annotations").is_dir() or any(p.suffix.lower() == ".xml" for p in files):
        return "voc"
    if (path / "labels").is_dir() or any(p.suffix.lower() in (".yaml", ".yml") for p in files):
        return "yolo"
    if ((path / "masks").is_dir() and (path / "images").is_dir()) or any(
        p.name.endswith("_instances.png") for p in files
    ):
        return "label_png"
    jsons = [p for p in files if p.suffix.lower() == ".json"]
    coco = []
    for p in jsons:
        try:
            data = read_json(p, limits=limits)
        except AnnotationError:
            continue
        if isinstance(data, dict) and "shapes" in data:
            return "labelme"
        if looks_like_coco(data):
            coco.append(p)
    if len(coco) == 1:
        return "coco"
    if len(coco) > 1:
        raise DataError(f"folder holds {len(coco)} COCO files ({', '.join(p.name for p in coco[:4])}); pass one", path)
    if any(p.suffix.lower() == ".txt" for p in files) and any(p.suffix.lower() in IMAGE_EXTENSIONS for p in files):
        return "yolo"
    raise DataError("cannot tell the dataset format of this folder (no COCO/Labelme json, xml, labels/, masks/)", path)


