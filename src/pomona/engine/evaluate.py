"""Evaluate a model on a dataset: COCO AP/AR, the paper's P/R/F1/mIoU, size breakdown, cost, speed.

:func:`evaluate` is a plain function (``model, samples -> metrics dict``) so experiment runners
stay thin; with ``out_dir`` it also writes ``metrics.json``, ``predictions.json`` (COCO results
format, RLE masks), ``pr_curve.png`` and a few overlay images.

Timing: *model time* is the forward pass up to the end of the network (SOLOv2's ``network``,
an R-CNN's ``roi_heads``); *post-processing time* is the rest of the forward pass (SOLOv2: Matrix
NMS, mask upsampling, boxes from masks; R-CNN: pasting masks to the image) plus turning outputs
into instances (mask thresholding, copy to the CPU, RLE encoding). A model may instead report its
own split as ``model.last_timing = {"postprocess_s": ...}``. Image decoding and file I/O are excluded.
"""

from __future__ import annotations

import io
import json
import time
from pathlib import Path
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn as nn

from pomona.data.sample import Sample
from pomona.engine import metrics as M
from pomona.engine.data import dataset_categories, sample_to_tensors
from pomona.engine.flops import count_flops
from pomona.engine.input_size import check_images_fit, find_transform
from pomona.errors import DataError, EmptyDatasetError
from pomona.ops.masks import mask_to_rle
from pomona.utils.io import atomic_write_bytes, atomic_write_text

__all__ = ["evaluate", "iter_predictions", "predict_samples", "count_parameters", "ground_truth_of",
           "draw_overlay", "pr_curve_points"]


def count_parameters(model: nn.Module) -> int:
    """Number of parameters (trainable or not), the way the papers' Params column counts them."""
    return int(sum(p.numel() for p in model.parameters()))


def _forward_flops(model: nn.Module, image: torch.Tensor) -> Optional[int]:
    """FLOPs of one eval-mode forward pass on ``image`` (``float[3, H, W]``) by
    :func:`pomona.engine.flops.count_flops`; None when the counter fails on the model."""
    was_training = model.training
    model.eval()
    try:
        return count_flops(lambda: model([image]))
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


def _network_boundary(model: nn.Module) -> Optional[nn.Module]:
    """The submodule whose end marks the end of "model time" (post-processing runs after it).

    SOLOv2 (``model.network``): Matrix NMS, mask resizing and box extraction follow the network.
    torchvision R-CNNs (``model.roi_heads``): pasting masks back to the image size follows.
    """
    for name in ("network", "roi_heads"):
        sub = getattr(model, name, None)
        if isinstance(sub, nn.Module):
            return sub
    return None


def iter_predictions(
    model: nn.Module, samples: Sequence[Sample], timing: Dict[str, float], device: Any = "cpu",
    mask_threshold: float = 0.5, batch_size: int = 1, warmup: int = 1,
) -> Iterator[Tuple[int, Sample, Dict[str, Any]]]:
    """Yield ``(index, sample, prediction)`` one image at a time (nothing else is kept in memory).

    Predictions are numpy dicts: ``boxes float32[N,4]``, ``scores``, ``labels`` (1-based), ``masks
    bool[N,H,W] | None``, ``rles``. ``timing`` accumulates ``model_s``, ``postprocess_s`` and
    ``images_timed`` over the images after the first ``warmup`` ones.
    """
    device = torch.device(device)
    model.eval()
    boundary_end: List[float] = []
    boundary = _network_boundary(model)
    hook = None
    if boundary is not None:
        def mark_end(*_: Any) -> None:  # must return None: a hook's return value replaces the output
            _sync(device)
            boundary_end.append(time.perf_counter())

        hook = boundary.register_forward_hook(mark_end)
    timing.setdefault("model_s", 0.0), timing.setdefault("postprocess_s", 0.0), timing.setdefault("images_timed", 0)
    transform = find_transform(model)
    source = getattr(samples, "source", None)
    try:
        for start in range(0, len(samples), batch_size):
            batch = [samples[i] for i in range(start, min(start + batch_size, len(samples)))]
            for sample in batch:  # an image the resize shrinks to nothing: its name, not a RuntimeError
                check_images_fit([sample.image.transpose(2, 0, 1)], transform,
                                 source=f"{source}: {sample.file_name}" if source else sample.file_name or None)
            images = [sample_to_tensors(s)[0].to(device) for s in batch]
            boundary_end.clear()
            _sync(device)
            t0 = time.perf_counter()
            with torch.no_grad():
                outputs = model(images)
            _sync(device)
            t1 = time.perf_counter()
            converted = [_to_numpy(o, mask_threshold) for o in outputs]
            t2 = time.perf_counter()
            if getattr(model, "last_timing", None):  # a model that times its own post-processing
                inner_post = float(model.last_timing.get("postprocess_s", 0.0))
            elif boundary_end:
                inner_post = max(0.0, t1 - boundary_end[-1])
            else:
                inner_post = 0.0
            if start >= warmup:  # the first forward passes pay for allocation and lazy initialisation
                timing["model_s"] += (t1 - t0) - inner_post
                timing["postprocess_s"] += (t2 - t1) + inner_post
                timing["images_timed"] += len(batch)
            for offset, (sample, prediction) in enumerate(zip(batch, converted)):
                yield start + offset, sample, prediction
    finally:
        if hook is not None:
            hook.remove()


def predict_samples(
    model: nn.Module, samples: Sequence[Sample], device: Any = "cpu", mask_threshold: float = 0.5,
    batch_size: int = 1, warmup: int = 1,
) -> Tuple[List[Dict[str, Any]], Dict[str, float]]:
    """All predictions as a list plus timing (see :func:`iter_predictions`)."""
    timing: Dict[str, float] = {}
    predictions = [p for _, _, p in iter_predictions(model, samples, timing, device, mask_threshold, batch_size,
                                                     warmup)]
    return predictions, timing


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


def _match_one(anns: Sequence[Dict[str, Any]], pred: Mapping[str, Any], iou_type: str,
               iou_threshold: float) -> Dict[str, np.ndarray]:
    anns = [a for a in anns if not a.get("iscrowd")]  # crowd regions count neither as TP nor FN
    gt_labels = np.array([a["category_id"] for a in anns], np.int64)
    if iou_type == "segm":
        ious = M.mask_iou_matrix(pred["rles"], [a["segmentation"] for a in anns])
        masks = pred["masks"]
        pred_areas = masks.reshape(len(masks), -1).sum(1).astype(np.float64) if len(masks) else np.zeros(0)
        gt_areas = np.array([a["area"] for a in anns], np.float64)
    else:
        gt_boxes = np.array([a["bbox"] for a in anns], np.float64).reshape(-1, 4)
        ious = M.box_iou_matrix(pred["boxes"], gt_boxes)
        wh = np.clip(pred["boxes"][:, 2:] - pred["boxes"][:, :2], 0, None)
        pred_areas = wh[:, 0] * wh[:, 1]
        gt_areas = (gt_boxes[:, 2] - gt_boxes[:, 0]) * (gt_boxes[:, 3] - gt_boxes[:, 1])
    return M.match_image(pred["scores"], pred["labels"], gt_labels, ious, iou_threshold, pred_areas, gt_areas)


def _image_id(sample: Sample, index: int, seen: set) -> int:
    image_id = int(sample.image_id) if sample.image_id else index + 1
    if image_id in seen:  # duplicate ids would merge images in COCOeval
        image_id = max(seen) + 1
    seen.add(image_id)
    return image_id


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
    """Evaluate ``model`` on ``samples`` (a ``Sequence[Sample]``), streaming one image at a time.

    Args:
        score_threshold: for the paper's P/R/F1/mIoU; None chooses the F1-maximising threshold on
            this data (report it, and pass it back when evaluating a test split).
        out_dir: when given, write metrics.json, predictions.json, pr_curve.png, overlays/.

    Returns:
        ``num_images``, ``num_gt``, ``num_predictions``, ``categories``, ``iou_type`` (``segm`` when the
        data and the model have masks, else ``bbox``), ``segm`` / ``bbox`` (COCO stats, see
        :func:`pomona.engine.metrics.coco_evaluate`; ``segm`` None for box-only), ``paper`` (see
        :func:`pomona.engine.metrics.paper_metrics`), ``params``, ``flops``, ``timing``,
        ``inference`` (the path of a model from :func:`pomona.inference.prepare_inference`, else None),
        ``pr_curve`` (:func:`pr_curve_points`: the P-R curve at ``iou_threshold``, for plots that put
        several models on one figure) and, with ``out_dir``, ``files``.
    """
    if len(samples) == 0:
        raise EmptyDatasetError("nothing to evaluate: the dataset is empty", getattr(samples, "source", None))
    cats = list(categories) if categories else dataset_categories(samples)
    model = model.to(device)
    timing: Dict[str, float] = {}
    acc = _Accumulator(iou_threshold, max_overlays if out_dir is not None else 0)
    for index, sample, pred in iter_predictions(model, samples, timing, device, mask_threshold, batch_size,
                                                fps_warmup):
        acc.add(index, sample, pred)
    gt = M.coco_ground_truth(acc.images, acc.gt_anns, cats)
    matches = M.concat_matches(acc.per_image)
    paper = M.paper_metrics(matches, score_threshold)
    paper["iou_threshold"] = iou_threshold
    segm = acc.iou_type == "segm"
    result: Dict[str, Any] = {
        "num_images": len(acc.images),
        "num_gt": sum(len(a) for a in acc.gt_anns),
        "num_predictions": len(acc.results_bbox),
        "categories": cats,
        "iou_type": acc.iou_type,
        "segm": M.coco_evaluate(gt, acc.results_segm, "segm") if segm else None,
        "bbox": M.coco_evaluate(gt, acc.results_bbox, "bbox"),
        "paper": paper,
        "pr_curve": pr_curve_points(matches),
        "params": count_parameters(model),
        "timing": _timing_summary(timing),
        "flops": _flops_summary(model, acc.first, device) if flops and acc.first is not None else None,
        # the inference path (pomona.inference) when the model was prepared for one, else None
        "inference": model.describe() if callable(getattr(model, "describe", None)) else None,
    }
    if out_dir is not None:
        result["files"] = _write_outputs(Path(out_dir), result, acc.results_segm if segm else acc.results_bbox,
                                         matches, acc.kept)
    return result


def pr_curve_points(matches: Mapping[str, np.ndarray], max_points: int = 200) -> Dict[str, List[float]]:
    """The P-R curve of :func:`pomona.engine.metrics.precision_recall_curve` as JSON-ready lists
    (``recall``, ``precision``, ``thresholds``), thinned to at most ``max_points`` points taken evenly
    along it (the first and last always kept)."""
    curve = M.precision_recall_curve(matches)
    n = len(curve["thresholds"])
    keep = np.unique(np.linspace(0, n - 1, min(n, max_points)).round().astype(int)) if n else np.zeros(0, int)
    return {key: [float(v) for v in curve[key][keep]] for key in ("recall", "precision", "thresholds")}


class _Accumulator:
    """Per-image ground truth, COCO results and matches, collected while predictions stream by."""

    def __init__(self, iou_threshold: float, max_kept: int):
        self.iou_threshold, self.max_kept = iou_threshold, max_kept
        self.images: List[Dict[str, Any]] = []
        self.gt_anns: List[List[Dict[str, Any]]] = []
        self.per_image: List[Dict[str, np.ndarray]] = []
        self.results_bbox: List[Dict[str, Any]] = []
        self.results_segm: List[Dict[str, Any]] = []
        self.kept: List[Tuple[Sample, Dict[str, Any]]] = []  # a few images for overlays
        self.iou_type: Optional[str] = None  # "segm" when data and model have masks, else "bbox"
        self.first: Optional[Sample] = None
        self._ids: set = set()

    def add(self, index: int, sample: Sample, pred: Dict[str, Any]) -> None:
        self.first = self.first or sample
        has_masks = sample.instances.masks is not None and pred["rles"] is not None
        self.iou_type = self.iou_type or ("segm" if has_masks else "bbox")
        if self.iou_type == "segm" and not has_masks:
            raise DataError("some images have masks (ground truth and prediction) and this one has not",
                            sample.file_name or f"image {index}")
        image_id = _image_id(sample, index, self._ids)
        self.images.append({"id": image_id, "width": sample.width, "height": sample.height,
                            "file_name": sample.file_name})
        anns = ground_truth_of(sample)
        self.gt_anns.append(anns)
        self.results_bbox += M.coco_results(image_id, pred["boxes"], pred["scores"], pred["labels"])
        if self.iou_type == "segm":
            self.results_segm += M.coco_results(image_id, pred["boxes"], pred["scores"], pred["labels"],
                                                pred["rles"])
        self.per_image.append(_match_one(anns, pred, self.iou_type, self.iou_threshold))
        if len(self.kept) < self.max_kept:
            self.kept.append((sample, pred))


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
    flops = _forward_flops(model, image)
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
                   matches: Mapping[str, np.ndarray], overlays: Sequence[Tuple[Sample, Dict[str, Any]]]
                   ) -> Dict[str, Any]:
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
    for i, (sample, prediction) in enumerate(overlays):
        overlay = draw_overlay(sample.image, prediction, threshold)
        ok, png = cv2.imencode(".png", cv2.cvtColor(overlay, cv2.COLOR_RGB2BGR))
        if ok:
            path = out_dir / "overlays" / f"{i:04d}_{sample.image_id}.png"
            atomic_write_bytes(path, png.tobytes())
            files["overlays"].append(str(path))
    atomic_write_text(out_dir / "metrics.json", json.dumps(dict(result, files=files), indent=2, default=_json_default))
    return files


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return str(obj)
