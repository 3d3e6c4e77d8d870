"""Evaluate a model on a dataset: COCO AP/AR, the paper's P/R/F1/mIoU, size breakdown, cost, speed.

:func:`evaluate` is a plain function (``model, samples -> metrics dict``) so experiment runners
stay thin; with ``out_dir`` it also writes ``metrics.json``, ``predictions.json`` (COCO results
format, RLE masks), ``pr_curve.png`` and a few overlay images.

Timing: *model time* is the forward pass (for models that expose a separate ``postprocess``
timing through ``model.last_timing = {"postprocess_s": ...}`` that part is moved to post-processing);
*post-processing time* is everything after it that turns the outputs into instances
(thresholding soft masks, moving to the CPU, RLE encoding). I/O and data decoding are excluded.
"""

from __future__ import annotations

import io
import json
import time
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np
import torch
import torch.nn as nn

from pomona.data.sample import Sample
from pomona.engine import metrics as M
from pomona.engine.data import dataset_categories, sample_to_tensors
from pomona.errors import EmptyDatasetError
from pomona.ops.masks import mask_to_rle
from pomona.utils.io import atomic_write_bytes, atomic_write_text

__all__ = ["evaluate", "predict_samples", "count_parameters", "count_flops", "ground_truth_of", "draw_overlay"]


def count_parameters(model: nn.Module) -> int:
    """Number of parameters (trainable or not), the way the papers' Params column counts them."""
    return int(sum(p.numel() for p in model.parameters()))


def count_flops(model: nn.Module, image: torch.Tensor) -> Optional[int]:
    """FLOPs of one eval-mode forward pass on ``image`` (``float[3, H, W]``) by torch's flop counter.

    torch counts a multiply-add as 2 FLOPs; many papers (and mmdetection's ``get_flops``) report
    multiply-adds as "FLOPs", so callers should also report ``flops / 2`` as MACs.
    Returns None when the counter fails on the model.
    """
    from torch.utils.flop_counter import FlopCounterMode

    was_training = model.training
    model.eval()
    try:
        counter = FlopCounterMode(display=False)
        with torch.no_grad(), counter:
            model([image])
        return int(counter.get_total_flops())
    except Exception:  # noqa: BLE001 - FLOPs are informative; a model the counter cannot trace still evaluates
        return None
    finally:
        model.train(was_training)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _to_numpy(output: Mapping[str, torch.Tensor], mask_threshold: float) -> Dict[str, Any]:
    boxes = output["boxes"].detach().float().cpu().numpy().reshape(-1, 4)
    scores = output["scores"].detach().float().cpu().numpy().reshape(-1)
    labels = output["labels"].detach().cpu().numpy().astype(np.int64).reshape(-1)
    result: Dict[str, Any] = {"boxes": boxes, "scores": scores, "labels": labels, "masks": None, "rles": None}
    if "masks" in output and output["masks"] is not None:
        masks = output["masks"].detach()
        if masks.ndim == 4:
            masks = masks[:, 0]
        binary = (masks.float() > mask_threshold).cpu().numpy() if masks.dtype != torch.bool else masks.cpu().numpy()
        result["masks"] = binary
        result["rles"] = [mask_to_rle(m) for m in binary]
    return result


def predict_samples(
    model: nn.Module, samples: Sequence[Sample], device: Any = "cpu", mask_threshold: float = 0.5,
    batch_size: int = 1, warmup: int = 1,
) -> tuple[List[Dict[str, Any]], Dict[str, float]]:
    """Run the model on every sample; return per-image numpy predictions and timing.

    Returns:
        (predictions, timing): predictions as dicts of ``boxes float32[N,4]``, ``scores``, ``labels``
        (1-based), ``masks bool[N,H,W] | None``, ``rles``; timing ``model_s``, ``postprocess_s`` (totals
        over the timed images), ``images_timed``.
    """
    device = torch.device(device)
    model.eval()
    predictions: List[Dict[str, Any]] = []
    model_s = post_s = 0.0
    timed = 0
    for start in range(0, len(samples), batch_size):
        batch = [samples[i] for i in range(start, min(start + batch_size, len(samples)))]
        images = [sample_to_tensors(s)[0].to(device) for s in batch]
        _sync(device)
        t0 = time.perf_counter()
        with torch.no_grad():
            outputs = model(images)
        _sync(device)
        t1 = time.perf_counter()
        converted = [_to_numpy(o, mask_threshold) for o in outputs]
        t2 = time.perf_counter()
        inner_post = float((getattr(model, "last_timing", None) or {}).get("postprocess_s", 0.0))
        predictions.extend(converted)
        if start >= warmup:  # the first forward passes pay for allocation and lazy init
            model_s += (t1 - t0) - inner_post
            post_s += (t2 - t1) + inner_post
            timed += len(batch)
    return predictions, {"model_s": model_s, "postprocess_s": post_s, "images_timed": timed}


def ground_truth_of(sample: Sample) -> List[Dict[str, Any]]:
    """COCO-style annotations (xyxy ``bbox``, 1-based ``category_id``, RLE) of one sample."""
    inst = sample.instances
    anns = []
    for i in range(len(inst)):
        ann: Dict[str, Any] = {"bbox": inst.boxes[i].tolist(), "category_id": int(inst.labels[i]) + 1,
                               "iscrowd": int(inst.attributes[i].get("iscrowd", 0)) if inst.attributes else 0}
        if inst.masks is not None:
            ann["segmentation"] = mask_to_rle(inst.masks[i])
            ann["area"] = float(inst.masks[i].sum())
        anns.append(ann)
    return anns


def _match_all(gt_anns: Sequence[Sequence[Dict[str, Any]]], predictions: Sequence[Dict[str, Any]],
               iou_type: str, iou_threshold: float) -> Dict[str, np.ndarray]:
    per_image = []
    for anns, pred in zip(gt_anns, predictions):
        anns = [a for a in anns if not a.get("iscrowd")]  # crowd regions count neither as TP nor FN
        gt_labels = np.array([a["category_id"] for a in anns], np.int64)
        if iou_type == "segm":
            ious = M.mask_iou_matrix(pred["rles"], [a["segmentation"] for a in anns])
            pred_areas = pred["masks"].reshape(len(pred["masks"]), -1).sum(1) if len(pred["scores"]) else None
            gt_areas = np.array([a["area"] for a in anns], np.float64)
        else:
            gt_boxes = np.array([a["bbox"] for a in anns], np.float64).reshape(-1, 4)
            ious = M.box_iou_matrix(pred["boxes"], gt_boxes)
            wh = np.clip(pred["boxes"][:, 2:] - pred["boxes"][:, :2], 0, None)
            pred_areas = wh[:, 0] * wh[:, 1]
            gt_areas = (gt_boxes[:, 2] - gt_boxes[:, 0]) * (gt_boxes[:, 3] - gt_boxes[:, 1])
        per_image.append(M.match_image(pred["scores"], pred["labels"], gt_labels, ious, iou_threshold,
                                       pred_areas, gt_areas))
    return M.concat_matches(per_image)


def evaluate(
    model: nn.Module,
    samples: Sequence[Sample],
    *,
    device: Any = "cpu",
    categories: Optional[Sequence[str]] = None,
    iou_threshold: float = 0.5,
    score_threshold: Optional[float] = None,
    mask_threshold: float = 0.5,
    batch_size: int = 1,
    out_dir: Optional[Any] = None,
    max_overlays: int = 4,
    flops: bool = True,
    fps_warmup: int = 1,
) -> Dict[str, Any]:
    """Evaluate ``model`` on ``samples`` (a ``Sequence[Sample]``).

    Args:
        score_threshold: for the paper's P/R/F1/mIoU; None chooses the F1-maximising threshold on
            this data (report it, and pass it back when evaluating a test split).
        out_dir: when given, write metrics.json, predictions.json, pr_curve.png, overlays/.

    Returns:
        ``{"num_images", "num_gt", "num_predictions", "segm" | None, "bbox", "paper", "iou_type",
        "params", "flops", "timing", "files"}`` — see the README of ``pomona val`` for the fields.
    """
    if len(samples) == 0:
        raise EmptyDatasetError("nothing to evaluate: the dataset is empty", getattr(samples, "source", None))
    cats = list(categories) if categories else dataset_categories(samples)
    samples_list = [samples[i] for i in range(len(samples))]
    model = model.to(device)
    predictions, timing = predict_samples(model, samples_list, device, mask_threshold, batch_size, fps_warmup)
    has_masks = all(s.instances.masks is not None for s in samples_list) and all(
        p["rles"] is not None for p in predictions)
    images = [{"id": int(s.image_id) if s.image_id else i + 1, "width": s.width, "height": s.height,
               "file_name": s.file_name} for i, s in enumerate(samples_list)]
    if len({im["id"] for im in images}) != len(images):  # duplicate ids would merge images in COCOeval
        for i, im in enumerate(images):
            im["id"] = i + 1
    gt_anns = [ground_truth_of(s) for s in samples_list]
    gt = M.coco_ground_truth(images, gt_anns, cats)
    results_bbox, results_segm = [], []
    for im, pred in zip(images, predictions):
        results_bbox += M.coco_results(im["id"], pred["boxes"], pred["scores"], pred["labels"])
        if has_masks:
            results_segm += M.coco_results(im["id"], pred["boxes"], pred["scores"], pred["labels"], pred["rles"])
    iou_type = "segm" if has_masks else "bbox"
    matches = _match_all(gt_anns, predictions, iou_type, iou_threshold)
    paper = M.paper_metrics(matches, score_threshold)
    paper["iou_threshold"] = iou_threshold
    result: Dict[str, Any] = {
        "num_images": len(samples_list),
        "num_gt": sum(len(a) for a in gt_anns),
        "num_predictions": int(sum(len(p["scores"]) for p in predictions)),
        "categories": cats,
        "iou_type": iou_type,
        "segm": M.coco_evaluate(gt, results_segm, "segm") if has_masks else None,
        "bbox": M.coco_evaluate(gt, results_bbox, "bbox"),
        "paper": paper,
        "params": count_parameters(model),
        "timing": _timing_summary(timing),
    }
    result["flops"] = _flops_summary(model, samples_list[0], device) if flops else None
    if out_dir is not None:
        result["files"] = _write_outputs(Path(out_dir), result, results_segm if has_masks else results_bbox,
                                         matches, samples_list, predictions, max_overlays)
    return result


def _timing_summary(timing: Mapping[str, float]) -> Dict[str, Any]:
    n = timing["images_timed"]
    if n == 0:
        return {"images_timed": 0, "model_ms_per_image": None, "postprocess_ms_per_image": None,
                "fps_model": None, "fps_total": None}
    model_s, post_s = timing["model_s"] / n, timing["postprocess_s"] / n
    return {
        "images_timed": n,
        "model_ms_per_image": 1000 * model_s,
        "postprocess_ms_per_image": 1000 * post_s,
        "fps_model": 1.0 / model_s if model_s > 0 else None,
        "fps_total": 1.0 / (model_s + post_s) if model_s + post_s > 0 else None,
    }


def _flops_summary(model: nn.Module, sample: Sample, device: Any) -> Dict[str, Any]:
    image = sample_to_tensors(sample)[0].to(device)
    flops = count_flops(model, image)
    return {"input_hw": [sample.height, sample.width], "gflops": None if flops is None else flops / 1e9,
            "gmacs": None if flops is None else flops / 2e9}


def draw_overlay(image: np.ndarray, prediction: Mapping[str, Any], score_threshold: float) -> np.ndarray:
    """``uint8[H, W, 3]`` RGB with the predictions at or above ``score_threshold`` drawn on it."""
    import cv2

    out = image.copy()
    keep = np.flatnonzero(prediction["scores"] >= score_threshold)
    palette = np.array([[230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48],
                        [145, 30, 180], [70, 240, 240], [240, 50, 230]], np.uint8)
    for rank, i in enumerate(keep):
        colour = palette[rank % len(palette)]
        if prediction["masks"] is not None:
            m = prediction["masks"][i]
            out[m] = (0.5 * out[m] + 0.5 * colour).astype(np.uint8)
        x1, y1, x2, y2 = (int(round(v)) for v in prediction["boxes"][i])
        cv2.rectangle(out, (x1, y1), (x2, y2), tuple(int(c) for c in colour), 1)
        cv2.putText(out, f"{prediction['scores'][i]:.2f}", (x1, max(10, y1 - 2)), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                    tuple(int(c) for c in colour), 1, cv2.LINE_AA)
    return out


def _plot_pr_curve(matches: Mapping[str, np.ndarray], paper: Mapping[str, Any]) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curve = M.precision_recall_curve(matches)
    fig, ax = plt.subplots(figsize=(4.5, 4), dpi=100)
    if len(curve["thresholds"]):
        ax.plot(curve["recall"], curve["precision"], lw=1.5, label="P-R")
        ax.plot([paper["recall"]], [paper["precision"]], "o", color="C3",
                label=f"F1={paper['f1']:.3f} @ score {paper['score_threshold']:.2f}")
        ax.legend(loc="lower left", fontsize=8)
    ax.set(xlabel="Recall", ylabel="Precision", xlim=(0, 1.02), ylim=(0, 1.02),
           title=f"P-R at IoU {paper.get('iou_threshold', 0.5):.2f}")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    return buffer.getvalue()


def _write_outputs(out_dir: Path, result: Dict[str, Any], coco_results: List[Dict[str, Any]],
                   matches: Mapping[str, np.ndarray], samples: Sequence[Sample],
                   predictions: Sequence[Dict[str, Any]], max_overlays: int) -> Dict[str, Any]:
    import cv2

    files: Dict[str, Any] = {
        "metrics": str(out_dir / "metrics.json"),
        "predictions": str(out_dir / "predictions.json"),
        "pr_curve": str(out_dir / "pr_curve.png"),
        "overlays": [],
    }
    atomic_write_text(out_dir / "predictions.json", json.dumps(coco_results))
    atomic_write_bytes(out_dir / "pr_curve.png", _plot_pr_curve(matches, result["paper"]))
    threshold = result["paper"]["score_threshold"]
    for i in range(min(max_overlays, len(samples))):
        overlay = draw_overlay(samples[i].image, predictions[i], threshold)
        ok, png = cv2.imencode(".png", cv2.cvtColor(overlay, cv2.COLOR_RGB2BGR))
        if ok:
            path = out_dir / "overlays" / f"{i:04d}_{samples[i].image_id}.png"
            atomic_write_bytes(path, png.tobytes())
            files["overlays"].append(str(path))
    result_with_files = dict(result, files=files)
    atomic_write_text(out_dir / "metrics.json", json.dumps(result_with_files, indent=2, default=_json_default))
    return files


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return str(obj)
