"""The picking record of one frame: masks + frame -> localize -> the ``pomona.picking/1`` JSON.

The JSON (schema ``"pomona.picking/1"``; all 3D values in metres in the colour camera frame, x
right, y down, z along the optical axis; pixels with the centre of the top-left pixel at (0, 0))::

    {
      "schema": "pomona.picking/1",
      "frame_id": str | null, "timestamp": float | null,
      "image": {"width": int, "height": int},
      "intrinsics": {width, height, fx, fy, cx, cy, model, coeffs} | null,
      "model": str,                      # registry name, or "masks:<file>" for masks from a file
      "localization": {...},             # the LocalizeConfig used (method, thresholds, ...)
      "timings_ms": {"preprocess": float, "model": float, "postprocess": float, "localize": float},
      "inference": {...} | null,         # the inference path (precision, backend, ...) when one was used
      "num_apples": int, "num_pickable": int,
      "mask_source": {"path": str, ...},  # only with masks from a file or the ground truth
      "picking_order": [int, ...],       # apple indices, first to pick first
      "apples": [                        # one per mask, in mask order, then split parts
        {"index", "score", "pickable", "reason", "centre_px": [u, v], "radius_px", "circle_iou",
         "area_px", "depth_m", "depth_source", "depth_pixels", "picking_point": [x, y, z] | null,
         "fruit_centre": [x, y, z] | null, "diameter_m", "size_source", "approach": [dx, dy, dz] | null,
         "order": int | null,
         "box": [x1, y1, x2, y2],          # pixel edges; the model's box, else the mask's extent
         "category_id": int,               # 1-based (the model's label; 1 for masks from files)
         "mask": {"size": [h, w], "counts": str}}   # COCO compressed RLE at the frame size
      ]
    }

``box``, ``category_id`` and ``mask`` were added within version 1 (readers of the first records
ignore unknown keys); ``mask`` is left out when the pipeline runs with ``rle=False``.
Also added within version 1 (fruit sizing): ``size_estimator`` (the estimator of :mod:`pomona.sizing`
that produced the size; ``size_source`` keeps its first values ``sphere_fit`` / ``circle`` and
gains ``silhouette`` / ``naive``), ``size_note`` (why the configured estimator was not the one
used, else null), ``axes_m`` (``[major, minor]`` silhouette diameters or null) and ``split_from``
(for an apple split off a ``merged`` mask, the index of that mask; such parts follow the masks in
``apples``, with their own ``box`` and ``mask``).
``reason`` is null or one of :data:`pomona.localize.REASONS`; ``picking_point`` lies on the
visible fruit surface (see :mod:`pomona.localize`).
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from pomona.data.frame import RGBDFrame
from pomona.localize import Apple, LocalizeConfig, localize, resize_masks

__all__ = ["SCHEMA", "FrameMasks", "InputFrame", "PickingRecord", "picking_result", "make_record"]

SCHEMA = "pomona.picking/1"


@dataclasses.dataclass
class InputFrame:
    """A frame to predict on, with where it came from and its ground truth when it has one.

    Attributes:
        frame: the RGB-D frame.
        source: the input it came from (file, folder, dataset or stream spec), for messages.
        truth: the ground-truth :class:`~pomona.data.sample.Instances` of an annotated dataset.
        file_name: the image's file name (matches masks files to frames).
        image_id: the dataset's image id (COCO results refer to it); None outside datasets.
    """

    frame: RGBDFrame
    source: str = ""
    truth: Optional[Any] = None
    file_name: Optional[str] = None
    image_id: Optional[int] = None


@dataclasses.dataclass
class FrameMasks:
    """What a mask source gives for one frame.

    Attributes:
        masks: ``bool[N, h, w]`` at the frame size or a rescale of it.
        scores: ``float32[N]`` or None (masks from files).
        boxes: ``float32[N, 4]`` ``x1 y1 x2 y2`` in frame pixels that contain the masks, or None.
        labels: ``int64[N]`` 1-based category ids, or None (= 1).
        timings_ms: ``preprocess`` / ``model`` / ``postprocess`` of the source.
        name: the ``model`` entry of the record.
        inference: the record's ``inference`` section (the path the model ran on), or None.
        info: the record's ``mask_source`` section, or None (a model).
    """

    masks: np.ndarray
    scores: Optional[np.ndarray] = None
    boxes: Optional[np.ndarray] = None
    labels: Optional[np.ndarray] = None
    timings_ms: Dict[str, float] = dataclasses.field(default_factory=dict)
    name: str = "masks"
    inference: Optional[Dict[str, Any]] = None
    info: Optional[Dict[str, Any]] = None


@dataclasses.dataclass
class PickingRecord:
    """The result of one frame: the JSON record and the arrays behind it.

    Attributes:
        data: the JSON-ready dict in schema :data:`SCHEMA` (see the module docstring).
        frame: the frame.
        apples: one :class:`~pomona.localize.Apple` per mask, in mask order, then the parts of
            merged masks that split (``split_from``; they carry their own ``part_mask``).
        masks: ``bool[N, H, W]`` at the frame size.
        boxes: ``float32[N, 4]`` ``x1 y1 x2 y2``.
        scores: ``float32[N]`` or None.
        labels: ``int64[N]`` 1-based category ids.
        item: the :class:`InputFrame` the frame came in (source, file name, truth, image id).
        stem: a file-name stem unique within a pipeline run (set by :class:`~pomona.pipeline.Pipeline`).
    """

    data: Dict[str, Any]
    frame: RGBDFrame
    apples: List[Apple]
    masks: np.ndarray
    boxes: np.ndarray
    scores: Optional[np.ndarray]
    labels: np.ndarray
    item: InputFrame
    stem: str = ""

    def to_dict(self) -> Dict[str, Any]:
        """The JSON record (schema :data:`SCHEMA`)."""
        return self.data


def make_record(item: InputFrame, found: FrameMasks, config: LocalizeConfig, rle: bool = True) -> PickingRecord:
    """Localize ``found``'s masks in ``item.frame`` and build the record: the one step every
    path (batch, stream, demo, :meth:`Predictor.predict_frame <pomona.pipeline.Predictor.predict_frame>`)
    goes through."""
    from pomona.ops.masks import mask_to_rle, masks_to_boxes

    frame = item.frame
    start = time.perf_counter()
    apples = localize(found.masks, frame, found.scores, config, boxes=found.boxes)
    localize_ms = (time.perf_counter() - start) * 1e3
    masks = resize_masks(found.masks, frame.height, frame.width, item.source) if len(found.masks) else (
        np.zeros((0, frame.height, frame.width), bool))
    boxes = (np.asarray(found.boxes, np.float32).reshape(-1, 4) if found.boxes is not None
             else masks_to_boxes(masks).astype(np.float32).reshape(-1, 4))
    labels = (np.asarray(found.labels, np.int64).reshape(-1) if found.labels is not None
              else np.ones(len(masks), np.int64))
    data = picking_result(frame, apples, found.name, config, {**found.timings_ms, "localize": localize_ms})
    data["inference"] = found.inference
    if found.info is not None:
        data["mask_source"] = found.info
    for entry, box, label, mask in zip(data["apples"], boxes, labels, masks):
        entry["box"] = [round(float(v), 2) for v in box]
        entry["category_id"] = int(label)
        if rle:
            entry["mask"] = mask_to_rle(mask)
    for entry, apple in zip(data["apples"][len(masks):], apples[len(masks):]):  # parts of merged masks
        entry["box"] = [round(float(v), 2) for v in apple.box_px]
        entry["category_id"] = int(labels[apple.split_from])
        if rle:
            entry["mask"] = mask_to_rle(apple.full_part_mask(frame.height, frame.width))
    return PickingRecord(data, frame, list(apples), masks, boxes, found.scores, labels, item)


def picking_result(
    frame: RGBDFrame,
    apples: Sequence[Apple],
    model_name: str,
    config: LocalizeConfig,
    timings_ms: Optional[Dict[str, float]] = None,
) -> Dict[str, Any]:
    """The per-frame JSON dict without the per-mask ``box``/``category_id``/``mask`` entries
    (schema :data:`SCHEMA`, see the module docstring)."""
    timings = {"preprocess": 0.0, "model": 0.0, "postprocess": 0.0, "localize": 0.0}
    timings.update({k: round(float(v), 3) for k, v in (timings_ms or {}).items()})
    order = sorted((a for a in apples if a.order is not None), key=lambda a: a.order)
    return {
        "schema": SCHEMA,
        "frame_id": frame.frame_id,
        "timestamp": frame.timestamp,
        "image": {"width": frame.width, "height": frame.height},
        "intrinsics": None if frame.intrinsics is None else frame.intrinsics.to_dict(),
        "model": model_name,
        "localization": _config_dict(config),
        "timings_ms": timings,
        "inference": None,
        "num_apples": len(apples),
        "num_pickable": sum(1 for a in apples if a.pickable),
        "picking_order": [a.index for a in order],
        "apples": [a.to_dict() for a in apples],
    }


def _config_dict(config: LocalizeConfig) -> Dict[str, Any]:
    out = dataclasses.asdict(config)
    out["radius_range_m"] = list(config.radius_range_m)
    return out


def frame_stem(item: InputFrame) -> str:
    """A file-name stem for the frame: its id, else the stem of its source."""
    name = item.frame.frame_id or os.path.splitext(os.path.basename(os.fspath(item.source) or "frame"))[0]
    return str(name)
