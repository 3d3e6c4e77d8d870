"""The main job on built-in data: synthetic RGB-D scenes -> segmentation -> picking points.

``run_demo`` renders a few scenes with the synthetic orchard generator, segments them with the
built-in demo model (or any checkpoint, or the scenes' ground-truth masks), localizes every apple,
and compares the result with the generator's exact truth. It writes, under ``out_dir``:

- ``frames/<id>.json``: the per-frame result (schema ``pomona.picking/1``, see :mod:`pomona.pipeline.record`)
  with a ``truth`` section (matches, picking-point errors);
- ``frames/<id>_overlay.png``: the paper's Fig. 12 style picture (blue = pickable, each reason its own style);
- ``summary.json`` and ``report.md``: detection precision/recall, pickable decisions and 3D errors;
- with a model and the real data of ``shared/data`` present (AppleBBCH81 validation crops, real orchard
  photos the built-in model never trained on): ``real/<name>_overlay.png`` and a "real photos" section,
  the share of annotated apples the model finds there (box IoU >= 0.5, above its score threshold).

The scenes go through the same :class:`pomona.pipeline.Pipeline` as ``pomona predict``; the demo
adds a sink that writes the ``truth`` section into each record before the JSON and overlay sinks.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from pomona.data.frame import RGBDFrame
from pomona.localize import Apple, LocalizeConfig
from pomona.resources import BUILTIN_MODEL as DEMO_CHECKPOINT
from pomona.resources import builtin_model_path as demo_checkpoint_path
from pomona.utils.io import atomic_write_text

__all__ = ["DEMO_CHECKPOINT", "demo_checkpoint_path", "run_demo", "match_masks"]

PathLike = Union[str, "os.PathLike[str]"]


def mask_iou_matrix(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """``bool[P, H, W]`` x ``bool[G, H, W]`` -> ``float[P, G]`` mask IoU."""
    if len(pred) == 0 or len(gt) == 0:
        return np.zeros((len(pred), len(gt)))
    p = pred.reshape(len(pred), -1).astype(np.float32)
    g = gt.reshape(len(gt), -1).astype(np.float32)
    inter = p @ g.T
    union = p.sum(1)[:, None] + g.sum(1)[None, :] - inter
    return inter / np.maximum(union, 1.0)


def match_masks(pred: np.ndarray, scores: Optional[np.ndarray], gt: np.ndarray,
                iou_threshold: float = 0.5) -> List[Tuple[int, int, float]]:
    """Greedy one-to-one matching by score, then IoU: ``[(pred_index, gt_index, iou), ...]``."""
    ious = mask_iou_matrix(pred, gt)
    order = np.argsort(-np.asarray(scores)) if scores is not None else np.arange(len(pred))
    taken = np.zeros(len(gt), bool)
    pairs = []
    for p in order:
        if len(gt) == 0:
            break
        candidates = np.where(taken, -1.0, ious[p])
        g = int(np.argmax(candidates))
        if candidates[g] >= iou_threshold:
            taken[g] = True
            pairs.append((int(p), g, float(ious[p, g])))
    return pairs


def _truth_section(apples: Sequence[Apple], pred_masks: np.ndarray, scores: Optional[np.ndarray],
                   gt_masks: np.ndarray, gt_attrs: Sequence[Dict[str, Any]]) -> Dict[str, Any]:
    pairs = match_masks(pred_masks, scores, gt_masks)
    by_index = {a.index: a for a in apples}
    matches = []
    for p, g, iou in pairs:
        truth = gt_attrs[g]
        apple = by_index[p]
        entry = {"pred": p, "truth": g, "mask_iou": round(iou, 4), "pred_pickable": apple.pickable,
                 "truth_pickable": bool(truth.get("pickable")), "background_row": bool(truth.get("background_row"))}
        if apple.picking_point is not None and truth.get("picking_point_m") is not None:
            err = np.abs(np.asarray(apple.picking_point) - np.asarray(truth["picking_point_m"])) * 1000.0
            entry["picking_point_error_mm"] = [round(float(e), 2) for e in err]
        matches.append(entry)
    near = sum(1 for a in gt_attrs if not a.get("background_row"))
    return {"num_truth": int(len(gt_masks)), "num_truth_near_row": near, "num_pred": int(len(pred_masks)),
            "matches": matches}


def _aggregate(frames: Sequence[Dict[str, Any]]) -> Dict[str, Any]:
    num_truth = sum(f["truth"]["num_truth"] for f in frames)
    num_pred = sum(f["truth"]["num_pred"] for f in frames)
    near = sum(f["truth"]["num_truth_near_row"] for f in frames)
    matches = [m for f in frames for m in f["truth"]["matches"]]
    tp = len(matches)
    both = [m for m in matches if m["pred_pickable"] and m["truth_pickable"]]
    pred_pick = sum(m["pred_pickable"] for m in matches)
    truth_pick = sum(m["truth_pickable"] for m in matches)
    errors = np.array([m["picking_point_error_mm"] for m in both if "picking_point_error_mm" in m]).reshape(-1, 3)
    summary: Dict[str, Any] = {
        "frames": len(frames),
        "truth_apples": num_truth,
        "predicted_apples": num_pred,
        "matched_iou50": tp,
        "precision": tp / num_pred if num_pred else 0.0,
        "recall": tp / num_truth if num_truth else 0.0,
        "recall_near_row": (sum(not m["background_row"] for m in matches) / near if near else 0.0),
        "mean_mask_iou_matched": float(np.mean([m["mask_iou"] for m in matches])) if matches else 0.0,
        "pickable_agreement": {
            "pred_and_truth": len(both), "pred_pickable": pred_pick, "truth_pickable": truth_pick,
            "precision": len(both) / pred_pick if pred_pick else 0.0,
            "recall": len(both) / truth_pick if truth_pick else 0.0,
        },
    }
    if len(errors):
        summary["picking_point_error_mm"] = {
            "n": int(len(errors)),
            "median_xyz": [round(float(v), 2) for v in np.median(errors, axis=0)],
            "max_xyz": [round(float(v), 2) for v in errors.max(axis=0)],
        }
    timing_keys = ("model", "postprocess", "localize")
    summary["median_timings_ms"] = {
        k: round(float(np.median([f["timings_ms"][k] for f in frames])), 2) for k in timing_keys
    } if frames else {}
    return summary


def _report(summary: Dict[str, Any], settings: Dict[str, Any]) -> str:
    from pomona.engine.input_size import describe_input_size

    lines = ["# pomona demo report", "",
             f"Model: `{settings['model']}` — localization: `{settings['method']}` — "
             f"{summary['frames']} synthetic scenes (seed {settings['seed']}, camera {settings['camera']}, "
             f"{settings['size'][0]}x{settings['size'][1]})"
             + (f"; the model resizes to: {describe_input_size(settings['input_size'])}"
                if settings.get("input_size") else "")
             + (f"; {settings['threads']} CPU thread(s)" if settings.get("threads") else "") + ".", "",
             "| quantity | value |", "|---|---|",
             f"| apples in the truth (visible, incl. next row) | {summary['truth_apples']} |",
             f"| apples predicted | {summary['predicted_apples']} |",
             f"| matched at mask IoU >= 0.5 | {summary['matched_iou50']} |",
             f"| precision / recall | {summary['precision']:.3f} / {summary['recall']:.3f} |",
             f"| recall of the near row (within reach, not the next row) | {summary['recall_near_row']:.3f} |",
             f"| mean mask IoU of matches | {summary['mean_mask_iou_matched']:.3f} |"]
    pick = summary["pickable_agreement"]
    lines.append(f"| pickable: predicted / truth / both | {pick['pred_pickable']} / {pick['truth_pickable']} / "
                 f"{pick['pred_and_truth']} |")
    if "picking_point_error_mm" in summary:
        e = summary["picking_point_error_mm"]
        lines.append(f"| picking-point error, median X/Y/Z (mm) | {' / '.join(f'{v:.1f}' for v in e['median_xyz'])} "
                     f"(n = {e['n']}) |")
        lines.append(f"| picking-point error, max X/Y/Z (mm) | {' / '.join(f'{v:.1f}' for v in e['max_xyz'])} |")
    t = summary.get("median_timings_ms", {})
    if t:
        lines.append(f"| median ms per frame: model / post-processing / localization | "
                     f"{t['model']:.0f} / {t['postprocess']:.1f} / {t['localize']:.1f} |")
    lines += ["", "Per-frame results are in `frames/` (JSON + overlay PNG: blue = pickable, each reason its own "
                  "style, legend beside).",
              "Scenes are synthetic with exact truth; numbers on real orchards will differ.", ""]
    real = summary.get("real_photos")
    if real:
        lines += ["## Real orchard photos", "",
                  f"{len(real['images'])} AppleBBCH81 validation crops (real photos, boxes annotated; `{real['source']}`): "
                  f"the model finds **{real['found']} of {real['boxes']}** annotated apples "
                  f"({100 * real['share']:.0f} %, box IoU >= {real['iou_threshold']}, score >= "
                  f"{real['score_threshold']:.2f}), with {real['predictions']} detections in all. Overlays: `real/` "
                  "(green = annotated box, blue = predicted mask).", ""]
    elif summary.get("real_photos_skipped"):
        lines += ["## Real orchard photos", "", f"Skipped: {summary['real_photos_skipped']}.", ""]
    return "\n".join(lines)


def _real_photo_section(predictor: Any, data_dir: Path, num: int, out: Path) -> Dict[str, Any]:
    """The model on the first ``num`` AppleBBCH81 validation crops: boxes found, overlays under ``out/real``."""
    import cv2

    from pomona.data.formats import load_dataset
    from pomona.experiments.real_data import match_boxes
    from pomona.ops.masks import masks_to_boxes
    from pomona.utils.io import atomic_write_bytes

    source = data_dir / "applebbch81" / "val.json"
    dataset = load_dataset(source)
    (out / "real").mkdir(parents=True, exist_ok=True)
    images, boxes, found, predictions = [], 0, 0, 0
    for index in range(min(int(num), len(dataset))):
        sample = dataset[index]
        masks, scores, _ = predictor.segment(sample.image)
        pred_boxes = masks_to_boxes(masks) if len(masks) else np.zeros((0, 4), np.float32)
        gt = np.asarray(sample.instances.boxes, np.float32).reshape(-1, 4)
        hit = match_boxes(gt, pred_boxes, 0.5)
        vis = cv2.cvtColor(sample.image, cv2.COLOR_RGB2BGR)
        for mask in masks:
            contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            cv2.drawContours(vis, contours, -1, (255, 128, 0), 2)
        for x0, y0, x1, y1 in gt.round().astype(int):
            cv2.rectangle(vis, (x0, y0), (x1, y1), (0, 200, 0), 1)
        name = Path(sample.file_name).stem
        ok, png = cv2.imencode(".png", vis)
        if ok:
            atomic_write_bytes(out / "real" / f"{name}_overlay.png", png.tobytes())
        images.append({"file_name": sample.file_name, "boxes": int(len(gt)), "found": int(hit),
                       "predictions": int(len(masks))})
        boxes, found, predictions = boxes + len(gt), found + hit, predictions + len(masks)
    return {"source": str(source), "images": images, "boxes": boxes, "found": found, "predictions": predictions,
            "share": found / max(1, boxes), "iou_threshold": 0.5, "score_threshold": predictor.score_threshold}


def demo_frame(index: int, seed: int = 2026, camera: str = "realsense-d435", size: Tuple[int, int] = (640, 480)
               ) -> Tuple[RGBDFrame, str, Any]:
    """Scene ``index`` of the demo: (the RGB-D frame ``scene_<index>``, its source name, its truth
    :class:`~pomona.data.sample.Instances`)."""
    from pomona.data.synthetic import generate_scene

    sample = generate_scene(index, seed=seed, camera=camera, size=size)
    frame = RGBDFrame(sample.image, sample.depth, sample.intrinsics, frame_id=f"scene_{index:04d}")
    return frame, f"synthetic scene {index} (seed {seed})", sample.instances


class _TruthSink:
    """Adds the ``truth`` section (matches with the generator's exact truth) to each record."""

    def __init__(self) -> None:
        self.records: List[Dict[str, Any]] = []

    def write(self, record: Any) -> None:
        truth = record.item.truth
        record.data["truth"] = _truth_section(record.apples, record.masks, record.scores, truth.masks,
                                              truth.attributes)
        self.records.append(record.data)

    def close(self) -> None:
        pass


def run_demo(
    out_dir: PathLike,
    *,
    num: int = 4,
    seed: int = 2026,
    camera: str = "realsense-d435",
    size: Tuple[int, int] = (640, 480),
    checkpoint: Optional[PathLike] = None,
    use_truth_masks: bool = False,
    method: str = "robust",
    score_threshold: Optional[float] = None,
    progress: bool = False,
    input_size: Optional[Tuple[int, int]] = None,
    real_photos: int = 6,
    data_dir: Optional[PathLike] = None,
    threads: Optional[int] = None,
) -> Dict[str, Any]:
    """Run the whole pipeline on ``num`` synthetic scenes and write results under ``out_dir``.

    Args:
        checkpoint: a ``pomona train`` checkpoint; ``None`` = the built-in demo model.
        use_truth_masks: localize the generator's ground-truth masks instead of running a model.
        method: ``"paper"`` (single centre pixel) or ``"robust"`` localization.
        score_threshold: detections below it are dropped (default: the checkpoint's stored
            ``score_threshold``, chosen on validation data, else 0.5).
        input_size: ``(min_size, max_size)`` to run the model at (default: the size it was trained at).
        real_photos: also run the model on this many AppleBBCH81 validation crops from ``data_dir``
            (default: ``shared/data`` beside the checkout, or ``$POMONA_SHARED_DATA``), when present.
        threads: torch's intra-op threads for the run (default: as set); the count used is in
            ``settings["threads"]``.

    Returns:
        The summary dict that is also written to ``summary.json``.
    """
    import torch

    from pomona.pipeline import InputFrame, JsonFileSink, OverlaySink, Pipeline, Predictor, TruthMasks, load_predictor

    if threads is not None:
        torch.set_num_threads(int(threads))
    out = Path(out_dir)
    config = dataclasses.replace(LocalizeConfig(), method=method)
    predictor: Optional[Predictor] = None
    if use_truth_masks:
        masks_source: Any = TruthMasks(name="masks:ground-truth")
    else:
        ckpt = Path(checkpoint) if checkpoint is not None else demo_checkpoint_path()
        predictor = load_predictor(ckpt, localize_config=config, score_threshold=score_threshold,
                                   input_size=input_size, input_size_source="--input-size" if input_size else None)
        score_threshold = predictor.score_threshold
        masks_source = predictor
    model_name = masks_source.name
    truth_sink = _TruthSink()
    pipeline = Pipeline(masks_source, config,
                        [truth_sink, JsonFileSink(out / "frames"), OverlaySink(out / "frames")])
    pipeline.run((InputFrame(*demo_frame(i, seed, camera, size)) for i in range(int(num))), progress=progress,
                 total=int(num))
    frames = truth_sink.records
    summary = _aggregate(frames)
    if predictor is not None and real_photos > 0:
        from pomona.experiments.real_data import default_shared_data

        data = Path(data_dir) if data_dir is not None else default_shared_data()
        if (data / "applebbch81" / "val.json").is_file():
            summary["real_photos"] = _real_photo_section(predictor, data, real_photos, out)
        else:
            summary["real_photos_skipped"] = f"no AppleBBCH81 data at {data / 'applebbch81'}"
    settings = {"model": model_name, "method": method, "seed": seed, "camera": camera, "size": list(size),
                "num": int(num), "score_threshold": score_threshold,
                "input_size": predictor.input_size if predictor is not None else None,
                "threads": torch.get_num_threads()}
    summary["settings"] = settings
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    atomic_write_text(out / "report.md", _report(summary, settings))
    return summary
