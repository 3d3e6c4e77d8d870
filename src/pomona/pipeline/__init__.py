"""One frame pipeline: frames x a mask source -> picking records -> sinks.

Every way of running pomona on frames goes through it: ``pomona predict`` on images, folders and
datasets (batch), ``pomona predict --source`` on cameras, recordings and bags (stream),
``pomona demo`` on synthetic scenes, and a robot node that calls :meth:`Pipeline.process` per
frame. The same frame and mask source give the same record on every path
(``tests/test_pipeline.py``).

::

    from pomona.pipeline import JsonLinesSink, Pipeline, load_predictor
    from pomona.sources import open_source

    predictor = load_predictor("builtin")                 # or a checkpoint, or an exported .onnx
    with open_source("recording.db3") as frames:
        report = Pipeline(predictor, sinks=[JsonLinesSink("picks.jsonl")]).run(frames)

    record = Pipeline(predictor).process(frame)           # one RGBDFrame -> PickingRecord
    record.data["apples"][0]["picking_point"]             # schema pomona.picking/1

Parts:

* mask sources (:mod:`pomona.pipeline.masks`): :class:`Predictor` (a model on any inference
  path, :func:`load_predictor`), :class:`FileMasks` (label PNG or annotations), :class:`TruthMasks`;
* the record (:mod:`pomona.pipeline.record`): :class:`InputFrame` in, :class:`FrameMasks` from
  the mask source, :class:`PickingRecord` out (``data`` is the JSON, schema :data:`SCHEMA`);
* sinks (:mod:`pomona.pipeline.sinks`): :class:`JsonFileSink`, :class:`JsonLinesSink`,
  :class:`CocoResultsSink`, :class:`OverlaySink`;
* inputs (:mod:`pomona.pipeline.inputs`): :func:`iter_input_frames` for files, folders and
  datasets; :func:`stream_items` for a :class:`~pomona.sources.FrameSource`.
"""

from pomona.pipeline.core import NO_DEPTH_NOTE, Pipeline
from pomona.pipeline.inputs import as_item, iter_input_frames, stream_items
from pomona.pipeline.masks import ExternalMasks, FileMasks, MaskSource, TruthMasks, open_masks
from pomona.pipeline.predictor import BUILTIN, Predictor, load_predictor
from pomona.pipeline.record import SCHEMA, FrameMasks, InputFrame, PickingRecord, make_record, picking_result
from pomona.pipeline.sinks import CocoResultsSink, JsonFileSink, JsonLinesSink, JsonLinesWriter, OverlaySink, Sink

__all__ = [
    "Pipeline", "NO_DEPTH_NOTE",
    "MaskSource", "Predictor", "load_predictor", "BUILTIN", "FileMasks", "TruthMasks", "ExternalMasks", "open_masks",
    "SCHEMA", "InputFrame", "FrameMasks", "PickingRecord", "make_record", "picking_result",
    "Sink", "JsonFileSink", "JsonLinesSink", "JsonLinesWriter", "CocoResultsSink", "OverlaySink",
    "iter_input_frames", "stream_items", "as_item",
]
