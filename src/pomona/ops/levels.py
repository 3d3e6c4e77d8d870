"""Which pyramid level an instance trains: resize scale, data-derived scale ranges, level counts.

SOLOv2 assigns an instance to every level whose scale range holds ``sqrt(w * h)`` of its box in
the *resized* network input. The standard ranges were chosen for COCO at about 1333x800; orchard
fruit occupy a narrow band of sizes, so at a CPU input size every apple falls into the first range
and the other levels train on negatives only. :func:`derive_scale_ranges` spreads the levels
over the sizes the training data actually has (quantiles of the box sizes, widened so that
neighbouring levels overlap, as the standard ranges do).

Pure numpy; shared by the data report (``pomona data info --input-size``) and the engine
(``model.kwargs.scale_ranges: auto``).
"""

from __future__ import annotations

from typing import List, Optional, Sequence, Tuple

import numpy as np

__all__ = ["resize_scale", "derive_scale_ranges", "level_counts", "DEFAULT_OVERLAP"]

#: Each derived range is widened by this factor at both ends (the standard ranges overlap by 2x;
#: a narrow size band needs less).
DEFAULT_OVERLAP = 1.25


def resize_scale(height: float, width: float, min_size: float, max_size: float) -> float:
    """The factor torchvision's ``GeneralizedRCNNTransform`` resizes an image by (shorter side to
    ``min_size``, unless the longer side would exceed ``max_size``)."""
    short, long = min(height, width), max(height, width)
    if short <= 0:
        raise ValueError(f"image size must be positive, got {height}x{width}")
    return float(min(min_size / short, max_size / long))


def derive_scale_ranges(
    sizes: Sequence[float], num_levels: int, overlap: float = DEFAULT_OVERLAP, upper: float = 2048.0
) -> List[Tuple[float, float]]:
    """Scale ranges that give each level an equal share of the instances, overlapping.

    Level ``i`` (fine to coarse) covers the sizes between the ``i / L`` and ``(i + 1) / L``
    quantiles of ``sizes``, widened by ``overlap`` at both ends; the first range starts at 1 and
    the last ends at ``upper``, so no instance is left out.

    Args:
        sizes: ``sqrt(w * h)`` of the training boxes at the network input size (pixels).
        num_levels: L, the number of head levels.
        overlap: >= 1; 1 gives disjoint ranges.

    Returns:
        ``[(low, high), ...]`` of length L, increasing, rounded to 0.1 px.
    """
    sizes = np.asarray(sizes, np.float64).reshape(-1)
    sizes = sizes[np.isfinite(sizes) & (sizes > 0)]
    if num_levels < 1:
        raise ValueError(f"num_levels must be >= 1, got {num_levels}")
    if overlap < 1:
        raise ValueError(f"overlap must be >= 1, got {overlap}")
    if len(sizes) == 0:
        raise ValueError("no box sizes to derive scale ranges from")
    edges = np.quantile(sizes, np.linspace(0.0, 1.0, num_levels + 1))
    ranges = []
    for i in range(num_levels):
        low = 1.0 if i == 0 else float(edges[i]) / overlap
        high = upper if i == num_levels - 1 else float(edges[i + 1]) * overlap
        ranges.append((round(low, 1), round(max(high, low), 1)))
    return ranges


def level_counts(sizes: Sequence[float], scale_ranges: Sequence[Tuple[float, float]],
                 grids: Optional[Sequence[int]] = None) -> dict:
    """How many instances train each level (both ends inclusive, as the assignment does).

    Returns ``{"levels": [{"level", "range", "grid"?, "count"}], "outside": n, "levels_per_instance":
    mean number of levels an instance trains}``.
    """
    sizes = np.asarray(sizes, np.float64).reshape(-1)
    hits = np.stack([(sizes >= lo) & (sizes <= hi) for lo, hi in scale_ranges]) if len(scale_ranges) else \
        np.zeros((0, len(sizes)), bool)
    levels = []
    for i, (lo, hi) in enumerate(scale_ranges):
        row = {"level": i, "range": [float(lo), float(hi)], "count": int(hits[i].sum())}
        if grids is not None:
            row["grid"] = int(grids[i])
        levels.append(row)
    per_instance = hits.sum(0) if len(sizes) else np.zeros(0)
    return {"levels": levels, "outside": int((per_instance == 0).sum()),
            "levels_per_instance": float(per_instance.mean()) if len(sizes) else 0.0}
