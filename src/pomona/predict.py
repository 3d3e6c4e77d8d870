"""Model + localization over RGB-D frames, with a versioned JSON result and a Fig. 12 overlay.

The JSON written per frame (schema ``"pomona.picking/1"``; all 3D values in metres in the colour
camera frame, x right, y down, z along the optical axis; pixels with the centre of the top-left
pixel at (0, 0))::

    {
      "schema": "pomona.picking/1",
      "frame_id": str | null, "timestamp": float | null,
      "image": {"width": int, "height": int},
      "intrinsics": {width, height, fx, fy, cx, cy, model, coeffs} | null,
      "model": str,                      # registry name, or "masks:<file>" for external masks
      "localization": {...},             # the LocalizeConfig used (method, thresholds, ...)
      "timings_ms": {"preprocess": float, "model": float, "postprocess": float, "localize": float},
      "inference": {...} | null,         # the inference path (precision, backend, ...) when one was used
      "num_apples": int, "num_pickable": int,
      "mask_source": {"path": str, ...},  # only with external masks (--masks): file, label ids / image
      "picking_order": [int, ...],       # apple indices, first to pick first
      "apples": [                        # one per mask, in mask order
        {"index", "score", "pickable", "reason", "centre_px": [u, v], "radius_px", "circle_iou",
         "area_px", "depth_m", "depth_source", "depth_pixels", "picking_point": [x, y, z] | null,
         "fruit_centre": [x, y, z] | null, "diameter_m", "size_source", "approach": [dx, dy, dz] | null,
         "order": int | null}
      ]
    }

``reason`` is null or one of ``too_small, occluded, centre_off_apple, no_valid_depth, out_of_range,
invalid_point, implausible_size`` (:data:`pomona.localize.REASONS`);
``picking_point`` lies on the visible fruit surface (see :mod:`pomona.localize`).
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from pomona.data.frame import RGBDFrame
from pomona.errors import ConfigError, ImageReadError, ModelError
from pomona.localize import Apple, LocalizeConfig, localize
from pomona.visualize.overlay import write_overlay  # noqa: F401 - moved; importable from here as before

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

SCHEMA = "pomona.picking/1"
PathLike = Union[str, "os.PathLike[str]"]


def load_predictor(checkpoint: PathLike, device: str = "cpu", input_size: Optional[Tuple[int, int]] = None,
                   **kwargs: Any) -> "Predictor":
    """A :class:`Predictor` for a checkpoint written by ``pomona train`` (the one place models load).

    ``score_threshold=None`` (or absent) takes the threshold stored with the weights (chosen on
    validation data, e.g. by ``scripts/make_demo_model.py``), else 0.5. ``inference`` (an
    :class:`~pomona.inference.InferenceConfig`; default: the fast CPU path) says how the model
    runs; pass :data:`pomona.inference.REFERENCE` for plain fp32 eager. ``input_size``
    ``(min_size, max_size)`` runs the model at another input size than the one it was trained at
    (see :mod:`pomona.engine.input_size`); ``predictor.input_size`` says which size it runs at.
    """
    from pomona.engine.checkpoint import load_checkpoint, model_from_checkpoint
    from pomona.engine.input_size import set_input_size

    data = load_checkpoint(checkpoint)
    if kwargs.get("score_threshold") is None:
        kwargs["score_threshold"] = float(data.get("score_threshold", 0.5))
    model = model_from_checkpoint(data, checkpoint, device=device, eval_mode=True)
    if input_size is not None:
        set_input_size(model, *input_size)
    if kwargs.get("input_size_source") is None:
        kwargs["input_size_source"] = "input_size" if input_size is not None else "the checkpoint"
    kwargs.setdefault("model_name", getattr(model, "pomona_name", None) or type(model).__name__)
    if "inference" not in kwargs:
        from pomona.inference import InferenceConfig

        kwargs["inference"] = InferenceConfig()
    return Predictor(model, device=device, **kwargs)


class Predictor:
    """Runs a model that follows the detection contract, then :func:`~pomona.localize.localize`.

    Args:
        model: ``model(list[Tensor[3, H, W]]) -> list[dict]`` in eval mode, each dict with
            ``scores float[N]`` and ``masks float[N, 1, H, W]`` in 0..1 (an ``nn.Module`` or any callable).
        device: where images are sent.
        score_threshold: detections below it are dropped before localization.
        mask_threshold: soft masks are binarised at it.
        localize_config: :class:`LocalizeConfig` (default: robust).
        model_name: written into the JSON.
        input_size_source: where the model's input size came from, for :attr:`input_size`.
        inference: an :class:`~pomona.inference.InferenceConfig`: run the model on that path
            (:func:`~pomona.inference.prepare_inference`, with ``score_floor`` = ``score_threshold``
            so discarded detections are never pasted back); None: call ``model`` as given.

    The model's ``boxes`` (when it gives them) are passed to :func:`localize` to narrow the
    search for each mask; mask models' boxes contain their masks.
    """

    def __init__(
        self,
        model: Any,
        device: str = "cpu",
        score_threshold: float = 0.5,
        mask_threshold: float = 0.5,
        localize_config: Optional[LocalizeConfig] = None,
        model_name: Optional[str] = None,
        inference: Optional[Any] = None,
        input_size_source: Optional[str] = None,
    ):
        from pomona.engine.input_size import input_size_of

        self.device = device
        self.score_threshold = float(score_threshold)
        self.inference: Optional[Dict[str, Any]] = None
        if inference is not None:
            from pomona.inference import prepare_inference

            model_name = model_name or getattr(model, "pomona_name", None)
            model = prepare_inference(model, dataclasses.replace(inference, score_floor=self.score_threshold), device)
            self.inference = model.describe()
        self.model = model
        size = input_size_of(model)  # of the model that runs (a prepared copy has its own transform)
        self.input_size: Optional[Dict[str, Any]] = None if size is None else {**size, "source": input_size_source}
        self.mask_threshold = float(mask_threshold)
        self.localize_config = localize_config or LocalizeConfig()
        self.model_name = model_name or getattr(model, "pomona_name", None) or type(model).__name__

    def segment(self, rgb: np.ndarray, source: Any = None) -> Tuple[np.ndarray, np.ndarray, Dict[str, float]]:
        """``uint8[H, W, 3]`` -> (``bool[N, H, W]`` masks, ``float32[N]`` scores, timings in ms).

        Model time is measured around the forward pass alone (synchronised on CUDA);
        post-processing covers thresholding and the copy back to numpy.

        Raises:
            ModelError: naming ``source`` (the image file or frame), for an image the model cannot
                take: not ``H x W x 3``, or so thin that a side would keep fewer than
                :data:`~pomona.engine.input_size.MIN_RESIZED_SIDE` px at the model's input size.
        """
        masks, scores, _, timings = self._segment(rgb, source)
        return masks, scores, timings

    def _check_image(self, rgb: Any, source: Any) -> None:
        shape = getattr(rgb, "shape", None)
        if shape is None or len(shape) != 3 or shape[2] != 3:
            raise ModelError(f"expected an RGB image of shape (H, W, 3), got {shape}", source)
        if self.input_size is not None:
            from pomona.engine.input_size import check_image_fits

            check_image_fits(shape[0], shape[1], self.input_size["min_size"], self.input_size["max_size"], source)
        elif shape[0] < 1 or shape[1] < 1:
            raise ModelError(f"the image is {shape[1]}x{shape[0]} px: it has no pixels", source)

    def _segment(self, rgb: np.ndarray, source: Any = None):
        import torch

        self._check_image(rgb, source)
        image = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).to(self.device).float().div_(255.0)
        if hasattr(self.model, "eval"):
            self.model.eval()
        start = time.perf_counter()
        with torch.inference_mode():
            outputs = self.model([image])
        if str(self.device).startswith("cuda"):
            torch.cuda.synchronize()
        model_ms = (time.perf_counter() - start) * 1e3
        start = time.perf_counter()
        masks, scores, boxes = self._postprocess(outputs, rgb.shape[:2])
        post_ms = (time.perf_counter() - start) * 1e3
        inner = getattr(self.model, "last_timing", None)
        if inner:  # a prepared model times its own stages
            pre_ms = inner.get("preprocess_s", 0.0) * 1e3
            inner_post = inner.get("postprocess_s", 0.0) * 1e3
            return masks, scores, boxes, {"preprocess": pre_ms, "model": max(model_ms - pre_ms - inner_post, 0.0),
                                          "postprocess": post_ms + inner_post}
        return masks, scores, boxes, {"preprocess": 0.0, "model": model_ms, "postprocess": post_ms}

    def _postprocess(self, outputs: Any, size: Tuple[int, int]) -> Tuple[np.ndarray, np.ndarray, Optional[np.ndarray]]:
        if not isinstance(outputs, (list, tuple)) or len(outputs) != 1 or not isinstance(outputs[0], dict):
            raise ModelError(f"model {self.model_name} must return a list with one dict per image in eval mode")
        out = outputs[0]
        if "masks" not in out:
            raise ModelError(f"model {self.model_name} gives no masks; localization needs an instance-mask model")
        scores = out["scores"].detach().float().cpu().numpy().reshape(-1)
        keep = np.flatnonzero(scores >= self.score_threshold)
        soft = out["masks"]
        if soft.ndim == 4:
            soft = soft[:, 0]
        if len(keep) == 0:
            return np.zeros((0,) + tuple(size), bool), np.zeros((0,), np.float32), None
        masks = (soft[keep] >= self.mask_threshold).cpu().numpy()
        # boxes of mask models contain their masks (SOLOv2: computed from them; Mask R-CNN: masks
        # pasted inside); localize uses them to skip scanning each full-frame mask
        boxes = out["boxes"].detach().float().cpu().numpy().reshape(-1, 4)[keep] if "boxes" in out else None
        return masks, scores[keep].astype(np.float32), boxes

    def predict_frame(self, frame: RGBDFrame, source: Any = None) -> Tuple[Dict[str, Any], List[Apple], np.ndarray]:
        """One frame -> (JSON-ready result in schema :data:`SCHEMA`, apples, ``bool[N, H, W]`` masks).

        ``source`` (default: the frame id) names the frame in errors, e.g. an image the model cannot
        take (see :meth:`segment`)."""
        masks, scores, boxes, timings = self._segment(frame.rgb, frame.frame_id if source is None else source)
        start = time.perf_counter()
        apples = localize(masks, frame, scores, self.localize_config, boxes=boxes)
        timings["localize"] = (time.perf_counter() - start) * 1e3
        result = picking_result(frame, apples, self.model_name, self.localize_config, timings)
        result["inference"] = self.inference
        return result, apples, masks


def picking_result(
    frame: RGBDFrame,
    apples: Sequence[Apple],
    model_name: str,
    config: LocalizeConfig,
    timings_ms: Optional[Dict[str, float]] = None,
) -> Dict[str, Any]:
    """The per-frame JSON dict (schema :data:`SCHEMA`, see the module docstring)."""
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


# ---------------------------------------------------------------------------- inputs and external masks
@dataclasses.dataclass
class InputFrame:
    """A frame to predict on, with the ground truth when it came from an annotated dataset."""

    frame: RGBDFrame
    source: str
    truth: Optional[Any] = None  # pomona.data.sample.Instances
    file_name: Optional[str] = None


def iter_input_frames(
    inputs: Sequence[PathLike],
    depth: Optional[Sequence[PathLike]] = None,
    intrinsics: Optional[PathLike] = None,
    depth_unit: Optional[str] = None,
    prefer_datasets: bool = False,
):
    """Frames from a mix of inputs, lazily, as :class:`InputFrame`.

    Each input is one of: a colour image (its depth from ``depth``, one per image input, in
    order, and ``intrinsics``); a frame folder (:func:`pomona.data.io.read_frame_folder`:
    ``color/`` + ``depth/`` or ``*_color.png`` + ``*_depth.png``, with its ``intrinsics.json``); an
    annotated dataset (file or folder in any format :func:`pomona.data.formats.load_dataset`
    reads; its ground truth rides along for ``--masks gt``); or a folder of plain images.
    A folder is read as frames first, as a dataset first with ``prefer_datasets`` (``--masks gt``).
    """
    from pomona.data.io import COLOR_EXTENSIONS, load_frame

    images = [p for p in inputs if os.path.isfile(p) and os.path.splitext(str(p))[1].lower() in COLOR_EXTENSIONS]
    depth = list(depth or [])
    if depth and len(depth) != len(images):
        raise ConfigError(f"{len(depth)} --depth files for {len(images)} image inputs (give one per image)")
    depth_of = dict(zip(map(str, images), depth))
    for path in inputs:
        if not os.path.exists(path):
            raise ImageReadError("input not found", path)
        if path in images:
            frame = load_frame(path, depth_of.get(str(path)), intrinsics, depth_unit=depth_unit)
            yield InputFrame(frame, os.fspath(path), file_name=os.path.basename(path))
        elif os.path.isdir(path):
            yield from _iter_folder(path, intrinsics, depth_unit, prefer_datasets)
        else:
            yield from _iter_dataset(path, intrinsics)


def _iter_folder(path: PathLike, intrinsics: Optional[PathLike], depth_unit: Optional[str], prefer_datasets: bool):
    from pomona.data.io import COLOR_EXTENSIONS, load_frame, read_frame_folder
    from pomona.errors import DataError, EmptyDatasetError

    def as_dataset():
        try:
            return _iter_dataset(path, intrinsics)
        except DataError:
            return None

    def as_frames():
        try:
            folder = read_frame_folder(path, intrinsics=intrinsics, depth_unit=depth_unit, require_depth=False)
        except EmptyDatasetError:
            return None
        return (InputFrame(frame, os.fspath(color), file_name=os.path.basename(color))
                for (_, color, _), frame in zip(folder.pairs, folder))

    for reader in (as_dataset, as_frames) if prefer_datasets else (as_frames, as_dataset):
        frames = reader()
        if frames is not None:
            yield from frames
            return
    plain = sorted(p for p in os.listdir(path) if os.path.splitext(p)[1].lower() in COLOR_EXTENSIONS)
    if not plain:
        raise EmptyDatasetError("no frames, dataset or images found in the folder", path)
    for name in plain:
        full = os.path.join(path, name)
        yield InputFrame(load_frame(full, None, intrinsics), full, file_name=name)


def _iter_dataset(path: PathLike, intrinsics: Optional[PathLike]):
    """Reads the annotations now (so a path that is no dataset fails here) and returns a lazy
    iterator over its frames."""
    from pomona.camera import Intrinsics
    from pomona.data.formats import load_dataset

    dataset = load_dataset(path)
    override = Intrinsics.load(intrinsics) if intrinsics is not None else None
    return _dataset_frames(dataset, path, override)


def _dataset_frames(dataset, path: PathLike, override):
    for sample in dataset:
        frame = RGBDFrame(
            sample.image,
            sample.depth,
            override or sample.intrinsics,
            frame_id=os.path.splitext(os.path.basename(sample.file_name))[0] or str(sample.image_id),
        )
        yield InputFrame(frame, os.fspath(path), truth=sample.instances, file_name=sample.file_name)


class ExternalMasks:
    """Masks that come from a file instead of a model (ground truth or another tool).

    ``source`` is ``"gt"`` (the input dataset's own masks), a label PNG (one id per instance,
    0 = background; mask ``i`` is the ``i``-th smallest id; for a single input frame) or an
    annotated dataset (e.g. a COCO json), whose images are matched to frames by file name.
    """

    def __init__(self, source: PathLike):
        self.source = os.fspath(source)
        self._label_ids: List[int] = []
        self._label_masks: Optional[np.ndarray] = None
        self._dataset = None
        self._used_label_png = False
        if self.source == "gt":
            return
        if not os.path.exists(self.source):
            raise ImageReadError("masks file not found", self.source)
        if self.source.lower().endswith(".png"):
            from pomona.data.formats._common import read_label_image

            labels = read_label_image(self.source)
            self._label_ids = [int(i) for i in np.unique(labels) if i != 0]
            from pomona.data.limits import check_instances

            check_instances(len(self._label_ids), labels.shape[0], labels.shape[1], self.source)
            self._label_masks = np.zeros((len(self._label_ids),) + labels.shape, bool)
            for k, label in enumerate(self._label_ids):
                self._label_masks[k] = labels == label
        else:
            from pomona.data.formats import load_dataset

            self._dataset = load_dataset(self.source)
            self._by_name: Dict[str, int] = {}
            for i, record in enumerate(self._dataset.records):
                name = str(record["file_name"])
                self._by_name.setdefault(name, i)
                self._by_name.setdefault(os.path.basename(name), i)
                self._by_name.setdefault(_strip_colour_suffix(os.path.splitext(os.path.basename(name))[0]), i)

    @property
    def name(self) -> str:
        return "masks:gt" if self.source == "gt" else f"masks:{os.path.basename(self.source)}"

    def masks_for(self, item: InputFrame) -> Tuple[np.ndarray, Optional[np.ndarray], Dict[str, Any]]:
        """-> (``bool[N, H, W]`` masks, scores or ``None``, a description for the JSON)."""
        if self.source == "gt":
            truth = item.truth
            if truth is None or truth.masks is None:
                raise ImageReadError("--masks gt needs an annotated dataset with masks as input", item.source)
            return truth.masks, None, {"path": "gt"}
        if self._label_masks is not None:
            if self._used_label_png:
                raise ImageReadError(
                    "a label PNG holds the masks of one frame, but several frames were given", self.source
                )
            self._used_label_png = True
            return self._label_masks, None, {"path": self.source, "label_ids": self._label_ids}
        index = self._match(item)
        record = self._dataset.records[index]
        loader = getattr(self._dataset, "_loader", None)
        if hasattr(loader, "load_instances"):  # decode masks without reading the image again
            instances = loader.load_instances(record)
        else:
            instances = self._dataset[index].instances
        if instances.masks is None:
            raise ImageReadError(f"the annotations of {record['file_name']} carry no masks", self.source)
        return instances.masks, None, {"path": self.source, "image": str(record["file_name"])}

    def _match(self, item: InputFrame) -> int:
        names = [item.file_name or "", os.path.basename(item.file_name or "")]
        names.append(_strip_colour_suffix(os.path.splitext(os.path.basename(item.file_name or ""))[0]))
        names.append(item.frame.frame_id or "")
        for name in names:
            if name and name in self._by_name:
                return self._by_name[name]
        if len(self._dataset.records) == 1:
            return 0
        raise ImageReadError(f"no image in the masks file matches the frame {item.frame.frame_id!r}", self.source)


def _strip_colour_suffix(stem: str) -> str:
    from pomona.data.io import COLOR_SUFFIXES

    for suffix in COLOR_SUFFIXES:
        if stem.endswith(suffix) and len(stem) > len(suffix):
            return stem[: -len(suffix)]
    return stem


# ---------------------------------------------------------------------------- streaming (cameras, recordings)
class JsonLinesWriter:
    """One JSON record per line, flushed as written: a crash or Ctrl-C keeps every record before it.

    Unlike the per-frame files this is not written atomically (a stream has no end to wait for);
    a reader should ignore a last line without its newline.
    """

    def __init__(self, path: PathLike):
        self.path = os.fspath(path)
        parent = os.path.dirname(os.path.abspath(self.path))
        os.makedirs(parent, exist_ok=True)
        self._file = open(self.path, "w", encoding="utf-8")
        self.count = 0

    def write(self, record: Dict[str, Any]) -> None:
        import json

        self._file.write(json.dumps(record, separators=(",", ":")) + "\n")
        self._file.flush()
        self.count += 1

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()

    def __enter__(self) -> "JsonLinesWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def stream_predict(
    source: Any,
    writer: JsonLinesWriter,
    predictor: Optional[Predictor] = None,
    external: Optional[ExternalMasks] = None,
    config: Optional[LocalizeConfig] = None,
    overlay_dir: Optional[PathLike] = None,
    progress: Optional[bool] = None,
) -> Dict[str, Any]:
    """Predict on every frame of a :class:`~pomona.sources.FrameSource`, one JSON line per frame.

    Each record is the :func:`picking_result` of the frame (schema :data:`SCHEMA`, with the
    frame's ``timestamp``); overlays go to ``overlay_dir/<frame_id>.png``. ``progress``: a tqdm bar
    (``None``: only on a terminal; with a total when the source knows its length).

    Returns throughput: ``frames``, ``wall_s``, ``fps`` and the time in seconds spent in the model
    (forward + post-processing), in localization and in I/O (reading frames, writing records and
    overlays), plus the source's skip counts.
    """
    from tqdm import tqdm

    if (predictor is None) == (external is None):
        raise ConfigError("stream_predict needs exactly one of a predictor or external masks")
    config = predictor.localize_config if predictor is not None else (config or LocalizeConfig())
    spent = {"model": 0.0, "localize": 0.0, "io": 0.0}
    start = time.perf_counter()
    frames = iter(source)
    bar = tqdm(total=getattr(source, "length", None), unit="frame", disable=None if progress is None else not progress)
    try:
        while True:
            tick = time.perf_counter()
            frame = next(frames, None)
            spent["io"] += time.perf_counter() - tick
            if frame is None:
                break
            result, apples, masks = _predict_one(frame, predictor, external, config, source)
            spent["model"] += (result["timings_ms"]["preprocess"] + result["timings_ms"]["model"]
                               + result["timings_ms"]["postprocess"]) / 1e3
            spent["localize"] += result["timings_ms"]["localize"] / 1e3
            tick = time.perf_counter()
            writer.write(result)
            if overlay_dir is not None:
                from pomona.localize import resize_masks

                tinted = resize_masks(masks, frame.height, frame.width) if len(masks) else None
                write_overlay(frame, apples, os.path.join(os.fspath(overlay_dir), f"{frame.frame_id}.png"), tinted)
            spent["io"] += time.perf_counter() - tick
            bar.update(1)
    finally:
        bar.close()
    wall = time.perf_counter() - start
    count = writer.count
    stats = getattr(source, "stats", None)
    return {
        "frames": count, "wall_s": wall, "fps": count / wall if wall > 0 else 0.0,
        "time_s": spent, "per_frame_ms": {k: 1e3 * v / max(count, 1) for k, v in spent.items()},
        "skipped": dict(stats.skipped) if stats is not None else {},
        "chosen": dict(stats.chosen) if stats is not None else {},
    }


def _predict_one(frame: RGBDFrame, predictor, external, config, source):
    if predictor is not None:
        spec = os.fspath(getattr(source, "spec", "") or "")
        return predictor.predict_frame(frame, source=f"{spec} (frame {frame.frame_id})" if spec else None)
    item = InputFrame(frame, os.fspath(getattr(source, "spec", "")), file_name=frame.frame_id)
    masks, scores, description = external.masks_for(item)
    tick = time.perf_counter()
    apples = localize(masks, frame, scores, config)
    result = picking_result(frame, apples, external.name, config, {"localize": (time.perf_counter() - tick) * 1e3})
    result["mask_source"] = description
    return result, apples, masks
