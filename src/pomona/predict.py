"""The names ``pomona.predict`` has always offered, now served by :mod:`pomona.pipeline`.

New code should import from :mod:`pomona.pipeline` (the one frame loop, its mask sources and
sinks) and :mod:`pomona.visualize` (the overlay). The record schema ``pomona.picking/1`` is
documented in :mod:`pomona.pipeline.record`.
"""

from __future__ import annotations

from typing import Any, Dict, Optional

from pomona.errors import ConfigError
from pomona.localize import LocalizeConfig
from pomona.pipeline import (
    SCHEMA, ExternalMasks, InputFrame, JsonLinesWriter, Pipeline, Predictor, iter_input_frames, load_predictor,
    picking_result, stream_items,
)
from pomona.visualize.overlay import write_overlay

__all__ = [
    "SCHEMA",
    "Predictor",
    "picking_result",
    "write_overlay",
    "load_predictor",
    "InputFrame",
    "iter_input_frames",
    "ExternalMasks",
    "JsonLinesWriter",
    "stream_predict",
]


def stream_predict(
    source: Any,
    writer: Any,
    predictor: Optional[Predictor] = None,
    external: Optional[Any] = None,
    config: Optional[LocalizeConfig] = None,
    overlay_dir: Optional[Any] = None,
    progress: Optional[bool] = None,
) -> Dict[str, Any]:
    """Predict on every frame of a :class:`~pomona.sources.FrameSource`, one JSON line per frame:
    a :class:`~pomona.pipeline.Pipeline` with a JSON Lines sink (``writer``, anything with
    ``write(record)``) and, with ``overlay_dir``, an :class:`~pomona.pipeline.OverlaySink`.

    Returns throughput: ``frames``, ``wall_s``, ``fps`` and the time in seconds spent in the model
    (forward + post-processing), in localization and in I/O (reading frames, writing records and
    overlays), plus the source's skip counts and the pipeline's ``notes``.
    """
    from pomona.pipeline import OverlaySink

    if (predictor is None) == (external is None):
        raise ConfigError("stream_predict needs exactly one of a predictor or external masks")
    masks = predictor if predictor is not None else external
    config = predictor.localize_config if predictor is not None else (config or LocalizeConfig())
    sinks = [writer] + ([OverlaySink(overlay_dir, suffix="")] if overlay_dir is not None else [])
    pipeline = Pipeline(masks, config, sinks)
    report = pipeline.run(stream_items(source), progress=progress, total=getattr(source, "length", None))
    stats = getattr(source, "stats", None)
    report["frames"] = getattr(writer, "count", report["frames"])
    report["skipped"] = dict(stats.skipped) if stats is not None else {}
    report["chosen"] = dict(stats.chosen) if stats is not None else {}
    report["notes"] = pipeline.notes()
    return report
