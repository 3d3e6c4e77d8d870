"""Depth-based background removal ("Foreground-RGB" of the detection paper).

The detection paper blacks out every pixel farther than 1.2 m, and every pixel without depth,
so that the detector sees only the near canopy row. Pixels without depth (0) are treated apart
from pixels beyond the threshold: ``keep_missing=True`` keeps the former.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path, PurePath
from typing import Any, Dict, Iterable, Iterator, Optional, Tuple

import numpy as np

from pomona.errors import ConfigError, DepthError, SizeMismatchError

__all__ = ["DEFAULT_MAX_DEPTH", "foreground_mask", "remove_background", "visible_fractions", "foreground_dataset"]

#: The detection paper's threshold in metres.
DEFAULT_MAX_DEPTH = 1.2


def _check_max_depth(max_depth: float) -> float:
    try:
        max_depth = float(max_depth)
    except (TypeError, ValueError):
        raise ConfigError(f"max_depth must be a number of metres, got {max_depth!r}", "max_depth") from None
    if not np.isfinite(max_depth) or max_depth <= 0:
        raise ConfigError(f"max_depth must be a positive number of metres, got {max_depth}", "max_depth")
    return max_depth


def foreground_mask(
    depth: np.ndarray, max_depth: float = DEFAULT_MAX_DEPTH, *, keep_missing: bool = False
) -> np.ndarray:
    """Pixels to keep: ``0 < depth <= max_depth`` (plus ``depth == 0`` with ``keep_missing``).

    Args:
        depth: ``float32[H, W]`` metres, 0 = no depth.

    Returns:
        ``bool[H, W]``.
    """
    max_depth = _check_max_depth(max_depth)
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise DepthError(f"depth must be 2-D, got shape {depth.shape}")
    near = depth <= max_depth  # includes 0: "no depth" is decided below
    return near if keep_missing else near & (depth > 0)


def remove_background(
    frame: Any, max_depth: float = DEFAULT_MAX_DEPTH, *, keep_missing: bool = False
) -> Tuple[np.ndarray, np.ndarray]:
    """The Foreground-RGB image of a frame and its mask.

    Args:
        frame: an :class:`~pomona.data.frame.RGBDFrame` (``rgb``, ``depth``) or a
            :class:`~pomona.data.sample.Sample` (``image``, ``depth``).
        max_depth: metres; pixels farther away become black.
        keep_missing: keep pixels without depth (default: they become black, as in the paper).

    Returns:
        ``(foreground_rgb uint8[H, W, 3], foreground_mask bool[H, W])``; removed pixels are 0 in
        ``foreground_rgb`` and ``False`` in ``foreground_mask``.

    Raises:
        DepthError: the frame has no depth.
        SizeMismatchError: colour and depth differ in size.
    """
    rgb = getattr(frame, "rgb", None)
    if rgb is None:
        rgb = getattr(frame, "image", None)
    source = getattr(frame, "frame_id", None) or getattr(frame, "file_name", None) or None
    depth = getattr(frame, "depth", None)
    if rgb is None:
        raise DepthError("remove_background() needs a frame with a colour image", source)
    if depth is None:
        raise DepthError("the frame has no depth; background removal needs registered depth", source)
    if depth.shape != rgb.shape[:2]:
        raise SizeMismatchError(
            f"depth is {depth.shape[1]}x{depth.shape[0]} but colour is {rgb.shape[1]}x{rgb.shape[0]}", source
        )
    mask = foreground_mask(depth, max_depth, keep_missing=keep_missing)
    foreground_rgb = np.where(mask[:, :, None], rgb, np.uint8(0)).astype(np.uint8, copy=False)
    return foreground_rgb, mask


def visible_fractions(instances: Any, foreground: np.ndarray) -> np.ndarray:
    """Fraction of each instance left visible by a foreground mask.

    Uses the instance masks when there are any, else the pixels of each (rounded) box; an
    instance with no pixels at all counts as invisible.

    Args:
        instances: :class:`~pomona.data.sample.Instances` (``boxes``, ``masks``).
        foreground: ``bool[H, W]``.

    Returns:
        ``float64[N]`` in 0..1.
    """
    n = len(instances.boxes)
    if n == 0:  # (reshape(0, -1) below would fail)
        return np.zeros(0, np.float64)
    if instances.masks is not None:
        masks = instances.masks.reshape(n, -1)
        area = masks.sum(axis=1)
        kept = (masks & foreground.reshape(1, -1)).sum(axis=1)
    else:
        height, width = foreground.shape
        # summed-area table: kept pixels of any box in O(1)
        table = np.pad(foreground.astype(np.int64).cumsum(0).cumsum(1), ((1, 0), (1, 0)))
        boxes = np.round(instances.boxes).astype(np.int64)
        x1, x2 = np.clip(boxes[:, 0], 0, width), np.clip(boxes[:, 2], 0, width)
        y1, y2 = np.clip(boxes[:, 1], 0, height), np.clip(boxes[:, 3], 0, height)
        area = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
        kept = table[y2, x2] - table[y1, x2] - table[y2, x1] + table[y1, x1]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(area > 0, kept / np.maximum(area, 1), 0.0)


def _safe_relative(name: Any) -> Optional[str]:
    if not name:
        return None
    path = PurePath(str(name))
    return None if path.is_absolute() or ".." in path.parts else str(path)


def foreground_dataset(
    samples: Iterable[Any],
    max_depth: float = DEFAULT_MAX_DEPTH,
    *,
    keep_missing: bool = False,
    min_visible: float = 0.0,
    stats: Optional[Dict[str, Any]] = None,
    output_dir: Optional[os.PathLike] = None,
) -> Iterator[Any]:
    """Foreground-RGB versions of annotated samples, with the same annotations.

    Each output :class:`~pomona.data.sample.Sample` has the foreground image (file name with a
    ``.png`` suffix: black borders must not be blurred by JPEG), the original depth, intrinsics and
    instances; instances whose visible fraction (see :func:`visible_fractions`) is below
    ``min_visible`` are dropped and the others carry ``attributes["visible_fraction"]``.

    Args:
        stats: when given, filled with ``fractions`` (foreground share per image), ``instances_in``
            and ``instances_kept``.
        output_dir: where a writer will put the images; a sample whose output would land on its
            own source image or depth raises :class:`~pomona.errors.ConfigError`.

    Raises:
        DepthError: a sample has no depth.
    """
    min_visible = float(min_visible)
    if stats is not None:
        stats.setdefault("fractions", [])
        stats.setdefault("instances_in", 0)
        stats.setdefault("instances_kept", 0)
    for sample in samples:
        meta = dict(getattr(sample, "meta", None) or {})
        source = meta.get("image_path") or sample.file_name or None
        if sample.depth is None:
            raise DepthError("the image has no depth; background removal needs registered depth", source)
        foreground_rgb, mask = remove_background(sample, max_depth, keep_missing=keep_missing)
        fractions = visible_fractions(sample.instances, mask)
        keep = fractions >= min_visible if min_visible > 0 else np.ones(len(fractions), bool)
        instances = sample.instances.select(np.flatnonzero(keep))
        for attributes, fraction in zip(instances.attributes, fractions[keep]):
            attributes["visible_fraction"] = round(float(fraction), 4)
        # never write outside the output folder: absolute or '..' names keep only their base name
        file_name = _safe_relative(sample.file_name) or PurePath(str(sample.file_name)).name
        file_name = str(PurePath(file_name).with_suffix(".png"))
        depth_file = _safe_relative(meta.get("depth_file"))
        depth_file = depth_file or str(PurePath(file_name).with_suffix("")) + "_depth_mm.png"
        if output_dir is not None:
            _refuse_overwrite(Path(output_dir), (file_name, depth_file), meta)
        for key in ("depth_path", "depth_scale", "depth_unit"):
            meta.pop(key, None)
        meta["depth_file"] = depth_file
        if stats is not None:
            stats["fractions"].append(float(mask.mean()))
            stats["instances_in"] += len(fractions)
            stats["instances_kept"] += len(instances)
        yield dataclasses.replace(sample, image=foreground_rgb, instances=instances, file_name=file_name, meta=meta)


def _refuse_overwrite(output_dir: Path, names: Tuple[str, ...], meta: Dict[str, Any]) -> None:
    sources = {Path(meta[key]).resolve() for key in ("image_path", "depth_path") if meta.get(key)}
    for name in names:
        target = (output_dir / name).resolve()
        if target in sources:
            raise ConfigError("the output would overwrite this input file; choose another OUT", target)
