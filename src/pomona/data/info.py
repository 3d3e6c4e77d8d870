"""What a dataset holds, computed from ``dataset.records`` alone (no image is decoded): ``pomona data info``.

Box size is ``sqrt(w * h)`` in pixels of the stored images. SOLOv2 assigns an instance to the FPN levels
whose scale range contains that size (both ends inclusive, as in mmdetection), measured in the *resized*
training image; the counts of :func:`dataset_info` are at the dataset's native resolution, which is what
the model sees when it trains without resizing. :func:`level_info` counts them at a network input
size (``pomona data info --input-size``): per level its scale range, grid S and the objects that
train it, for the standard ranges and for those ``scale_ranges: auto`` derives.
"""

from __future__ import annotations

import io
import os
from collections import Counter
from typing import Any, Dict, Optional, Sequence, Tuple, Union

import numpy as np

from pomona.data.sample import AnnotatedDataset
from pomona.errors import EmptyDatasetError
from pomona.ops.levels import DEFAULT_OVERLAP, derive_scale_ranges, level_counts
from pomona.utils.io import atomic_write_bytes

__all__ = ["SOLOV2_SCALE_RANGES", "dataset_info", "box_sizes", "level_info", "format_info", "plot_info"]

SOLOV2_SCALE_RANGES: Tuple[Tuple[int, int], ...] = ((1, 96), (48, 192), (96, 384), (192, 768), (384, 2048))
PERCENTILES = (0, 5, 25, 50, 75, 95, 100)


def box_sizes(records: Sequence[Dict[str, Any]]) -> np.ndarray:
    """``float64[M]`` ``sqrt(w * h)`` of every box of every record."""
    boxes = [np.asarray(r["boxes"], np.float64).reshape(-1, 4) for r in records]
    if not boxes:
        return np.zeros(0)
    b = np.concatenate(boxes)
    return np.sqrt(np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None))


def dataset_info(dataset: AnnotatedDataset) -> Dict[str, Any]:
    """Statistics of a dataset from its records (JSON-ready dict).

    Keys: ``source, format, images, instances, images_without_instances, instances_per_image
    {min, mean, max, histogram}`` (``histogram[k]`` = images with ``k`` instances), ``box_size
    {percentiles, mean, solov2_scale_ranges [{range, count}], outside_scale_ranges}``, ``classes
    [{index, name, instances}]``, ``masks`` (``"present" | "derived:<method>" | "partial" | "none"``),
    ``masks_derived``, ``image_sizes {"WxH": n}``, ``images_with_depth``, ``images_with_intrinsics``, ``warnings``.
    """
    records = dataset.records
    if not records:
        raise EmptyDatasetError("the dataset holds no images", dataset.source)
    counts = np.array([len(r["boxes"]) for r in records], np.int64)
    sizes = box_sizes(records)
    labels = np.concatenate([np.asarray(r["labels"], np.int64).reshape(-1) for r in records])
    per_class = np.bincount(labels, minlength=len(dataset.categories)) if len(labels) else np.zeros(
        len(dataset.categories), np.int64)
    ranges = [
        {"range": [lo, hi], "count": int(((sizes >= lo) & (sizes <= hi)).sum())} for lo, hi in SOLOV2_SCALE_RANGES
    ]
    in_any = np.zeros(len(sizes), bool)
    for lo, hi in SOLOV2_SCALE_RANGES:
        in_any |= (sizes >= lo) & (sizes <= hi)
    image_sizes = Counter(f"{r['width']}x{r['height']}" for r in records)
    return {
        "source": None if dataset.source is None else os.fspath(dataset.source),
        "format": getattr(dataset, "format", None),
        "images": len(records),
        "instances": int(counts.sum()),
        "images_without_instances": int((counts == 0).sum()),
        "instances_per_image": {
            "min": int(counts.min()),
            "mean": float(counts.mean()),
            "max": int(counts.max()),
            "histogram": np.bincount(counts).tolist(),
        },
        "box_size": {
            "measure": "sqrt(w*h) px",
            "percentiles": {f"p{p}": float(np.percentile(sizes, p)) for p in PERCENTILES} if len(sizes) else {},
            "mean": float(sizes.mean()) if len(sizes) else None,
            "solov2_scale_ranges": ranges,
            "outside_scale_ranges": int((~in_any).sum()),
        },
        "classes": [
            {"index": i, "name": name, "instances": int(per_class[i])} for i, name in enumerate(dataset.categories)
        ],
        "masks": _mask_state(dataset),
        "masks_derived": dataset.masks_derived,
        "image_sizes": dict(image_sizes.most_common()),
        "images_with_depth": sum(1 for r in records if r.get("depth_path")),
        "images_with_intrinsics": sum(1 for r in records if r.get("intrinsics") is not None),
        "warnings": list(getattr(dataset, "warnings", [])),
    }


def _size_summary(sizes: np.ndarray) -> Dict[str, Any]:
    return {"percentiles": {f"p{p}": float(np.percentile(sizes, p)) for p in PERCENTILES} if len(sizes) else {},
            "mean": float(sizes.mean()) if len(sizes) else None}


def level_info(sizes: Sequence[float], grids: Sequence[int],
               model_ranges: Optional[Sequence[Tuple[float, float]]] = None) -> Dict[str, Any]:
    """Which SOLOv2 levels the instances train, from their box sizes at the network input size.

    Args:
        sizes: ``sqrt(w * h)`` of every box after the model's resize
            (:func:`pomona.engine.data.training_box_sizes`).
        grids: the grid S of each level, fine to coarse (the model's ``num_grids``).
        model_ranges: a model's own scale ranges, when they are not the standard ones.

    Returns:
        ``{"measure", "grids", "box_size" {percentiles, mean}, "standard", "auto", "model"}``;
        each of the last three is ``None`` or :func:`pomona.ops.levels.level_counts`'s
        ``{"levels" [{level, range, grid, count}], "outside", "levels_per_instance"}`` (``auto``
        also has ``overlap``). ``standard`` applies to five levels only; ``auto`` needs boxes.
    """
    sizes = np.asarray(sizes, np.float64).reshape(-1)
    grids = [int(g) for g in grids]
    standard = level_counts(sizes, SOLOV2_SCALE_RANGES, grids) if len(grids) == len(SOLOV2_SCALE_RANGES) else None
    auto = None
    if len(sizes):
        auto = {**level_counts(sizes, derive_scale_ranges(sizes, len(grids)), grids), "overlap": DEFAULT_OVERLAP}
    return {
        "measure": "sqrt(w*h) px at the input size",
        "grids": grids,
        "box_size": _size_summary(sizes),
        "standard": standard,
        "auto": auto,
        "model": None if model_ranges is None else level_counts(sizes, [tuple(r) for r in model_ranges], grids),
    }


def _mask_state(dataset: AnnotatedDataset) -> str:
    if dataset.masks_derived:
        return f"derived:{dataset.masks_derived}"
    if dataset.has_masks:
        return "present"
    segs = [s for r in dataset.records for s in (r.get("segmentations") or [])]
    return "partial" if any(s is not None for s in segs) else "none"


def format_info(info: Dict[str, Any]) -> str:
    """Human-readable summary of :func:`dataset_info`."""
    ipi, bs = info["instances_per_image"], info["box_size"]
    lines = [
        f"dataset      {info['source']} ({info['format']})",
        f"images       {info['images']} ({info['images_without_instances']} without instances); sizes "
        + ", ".join(f"{k}: {v}" for k, v in list(info["image_sizes"].items())[:4]),
        f"instances    {info['instances']}; per image min {ipi['min']} / mean {ipi['mean']:.2f} / max {ipi['max']}",
        "classes      " + ", ".join(f"{c['name']}: {c['instances']}" for c in info["classes"]),
    ]
    masks = info["masks"]
    if masks.startswith("derived:"):
        masks = f"DERIVED from boxes ({masks.split(':', 1)[1]}), not annotated"
    lines.append(f"masks        {masks}")
    if bs["percentiles"]:
        p = bs["percentiles"]
        lines.append(
            f"box size     sqrt(w*h) px: p5 {p['p5']:.1f}, p25 {p['p25']:.1f}, median {p['p50']:.1f}, "
            f"p75 {p['p75']:.1f}, p95 {p['p95']:.1f} (min {p['p0']:.1f}, max {p['p100']:.1f})"
        )
        lines.append(
            "SOLOv2 levels " + ", ".join(f"{r['range'][0]}-{r['range'][1]}: {r['count']}" for r in bs["solov2_scale_ranges"])
            + f"; outside all: {bs['outside_scale_ranges']}"
        )
    lines += _level_lines(info)
    hist = ipi["histogram"]
    lines.append("per image    " + " ".join(f"{k}:{n}" for k, n in enumerate(hist) if n))
    if info["images_with_depth"] or info["images_with_intrinsics"]:
        lines.append(f"depth        {info['images_with_depth']} images; intrinsics {info['images_with_intrinsics']}")
    for warning in info["warnings"]:
        lines.append(f"warning      {warning}")
    return "\n".join(lines)


def _num(value: float) -> str:
    return f"{value:g}"


def _level_lines(info: Dict[str, Any]) -> list:
    """The ``--input-size`` lines (none without it)."""
    levels = info.get("levels")
    if not levels:
        return []
    size, scale = info["input_size"], info.get("resize_scale") or {}
    text = f"shorter side {size['min_size']}, longer side at most {size['max_size']} (from {size['source']})"
    if scale:
        text += (f"; images resized x{scale['min']:.3g}" if scale["min"] == scale["max"]
                 else f"; images resized x{scale['min']:.3g}..x{scale['max']:.3g}")
    lines = [f"input size   {text}"]
    p = levels["box_size"]["percentiles"]
    if p:
        lines.append(f"input boxes  sqrt(w*h) px: p5 {p['p5']:.1f}, p25 {p['p25']:.1f}, median {p['p50']:.1f}, "
                     f"p75 {p['p75']:.1f}, p95 {p['p95']:.1f} (min {p['p0']:.1f}, max {p['p100']:.1f})")
    for key, label in (("standard", "levels std  "), ("auto", "levels auto "), ("model", "levels model")):
        counts = levels.get(key)
        if counts is None:
            continue
        lines.append(f"{label} " + ", ".join(
            f"L{r['level']} S{r['grid']} {_num(r['range'][0])}-{_num(r['range'][1])}: {r['count']}"
            for r in counts["levels"])
            + f"; outside all: {counts['outside']}; levels per object {counts['levels_per_instance']:.2f}")
    return lines


def plot_info(dataset: AnnotatedDataset, out_path: Union[str, "os.PathLike[str]"],
              info: Optional[Dict[str, Any]] = None, level_sizes: Optional[Sequence[float]] = None) -> None:
    """Write a PNG with the instances-per-image histogram, box-size histogram (SOLOv2 ranges marked)
    and the class counts. Written atomically.

    With ``level_sizes`` (the sizes at the input size) and ``info["levels"]`` (:func:`level_info`)
    the box-size histogram is at the input size, with the standard ranges shaded and every
    level's range (standard, auto, the model's) drawn as a labelled bar above it.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    info = info or dataset_info(dataset)
    levels = info.get("levels") if level_sizes is not None else None
    sizes = np.asarray(level_sizes, np.float64) if levels else box_sizes(dataset.records)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    hist = info["instances_per_image"]["histogram"]
    axes[0].bar(range(len(hist)), hist, color="tab:green")
    axes[0].set(xlabel="instances per image", ylabel="images", title=f"{info['images']} images")
    if len(sizes):
        bins = np.linspace(0, max(float(sizes.max()), 1.0) * 1.05, 50)
        axes[1].hist(sizes, bins=bins, color="tab:red")
        for k, (lo, hi) in enumerate(SOLOV2_SCALE_RANGES):
            if lo < bins[-1]:
                axes[1].axvspan(lo, min(hi, bins[-1]), alpha=0.08 + 0.04 * k, color="tab:blue", zorder=0)
    if levels and len(sizes):
        _mark_levels(axes[1], levels, bins[-1])
        size = info["input_size"]
        axes[1].set(xlabel=f"box size sqrt(w*h) [px] at input size {size['min_size']}/{size['max_size']} "
                           "(shaded: standard ranges)", ylabel="instances", title=f"{info['instances']} instances")
    else:
        axes[1].set(xlabel="box size sqrt(w*h) [px] (shaded: SOLOv2 level ranges)", ylabel="instances",
                    title=f"{info['instances']} instances")
    names = [c["name"] for c in info["classes"]]
    axes[2].bar(names, [c["instances"] for c in info["classes"]], color="tab:orange")
    axes[2].set(ylabel="instances", title=f"classes; masks: {info['masks']}")
    axes[2].tick_params(axis="x", rotation=30)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    atomic_write_bytes(out_path, buf.getvalue())


def _mark_levels(ax, levels: Dict[str, Any], right: float) -> None:
    """One row of bars per range set above the histogram: level L, grid S and its object count."""
    import matplotlib.transforms as mtransforms

    sets = [(key, levels[key]) for key in ("standard", "auto", "model") if levels.get(key)]
    ax.set_ylim(0, ax.get_ylim()[1] * (1.2 + 0.25 * len(sets)))
    blend = mtransforms.blended_transform_factory(ax.transData, ax.transAxes)
    colours = ("tab:blue", "tab:purple", "tab:green", "tab:olive", "tab:cyan", "tab:brown")
    for row, (key, counts) in enumerate(sets):
        y = 0.92 - 0.15 * row
        ax.text(0.005, y + 0.045, f"{key} ranges", transform=ax.transAxes, ha="left", va="bottom", fontsize=7,
                style="italic")
        for r in counts["levels"]:
            lo, hi = r["range"]
            if lo >= right:
                continue
            offset = 0.02 * (r["level"] % 2)  # neighbouring ranges overlap: alternate heights
            ax.plot([lo, min(hi, right)], [y - offset] * 2, transform=blend, lw=3, solid_capstyle="butt",
                    color=colours[r["level"] % len(colours)], alpha=0.8)
            ax.text((lo + min(hi, right)) / 2, y - offset + 0.012, f"L{r['level']} S{r['grid']}: {r['count']}",
                    transform=blend, ha="center", va="bottom", fontsize=6)
