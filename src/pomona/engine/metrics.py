"""Detection / instance-segmentation metrics: COCO AP/AR (pycocotools) and the papers' P, R, F1, mIoU.

Everything here is a pure function of ground truth and predictions held as plain numpy / COCO
dicts; no model, no files. Two families:

* COCO: :func:`coco_ground_truth`, :func:`coco_results`, :func:`coco_evaluate` — mask or box AP,
  AP50, AP75, per-size AP and AR, exactly as pycocotools computes them.
* The segmentation paper's numbers (:func:`match_image`, :func:`paper_metrics`): predictions are
  matched greedily in descending score to the unmatched ground truth of the same class with the
  highest IoU >= ``iou_threshold`` (0.5). Then Precision = TP / detections, Recall = TP / ground
  truth, F1 = 2PR / (P + R), and two "mIoU"s that must not be confused:
  ``miou_paper`` = TP / (TP + FP + FN) as the paper writes it, and ``mean_matched_iou`` = the mean
  IoU of the matched (TP) pairs.

Greedy matching in score order is prefix-consistent (the matches of the top-k predictions do not
depend on the rest), so one matching gives the counts at every score threshold: the P-R curve,
the F1-optimal threshold and the counts at any given threshold.
"""

from __future__ import annotations

import contextlib
import io
from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

__all__ = [
    "COCO_STAT_NAMES",
    "SIZE_RANGES",
    "size_name",
    "box_iou_matrix",
    "mask_iou_matrix",
    "match_image",
    "concat_matches",
    "precision_recall_curve",
    "average_precision",
    "best_f1_threshold",
    "counts_at_threshold",
    "paper_metrics",
    "coco_ground_truth",
    "coco_results",
    "coco_evaluate",
]

COCO_STAT_NAMES = (
    "AP", "AP50", "AP75", "AP_small", "AP_medium", "AP_large",
    "AR1", "AR10", "AR100", "AR_small", "AR_medium", "AR_large",
)
# COCO's area ranges in pixels^2 (small < 32^2 <= medium < 96^2 <= large).
SIZE_RANGES = {"small": (0.0, 32.0 ** 2), "medium": (32.0 ** 2, 96.0 ** 2), "large": (96.0 ** 2, float("inf"))}


def size_name(area: float) -> str:
    """COCO size bucket of an object area in pixels^2."""
    for name, (low, high) in SIZE_RANGES.items():
        if low <= area < high:
            return name
    return "large"


def box_iou_matrix(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """``float[A, 4]`` x ``float[B, 4]`` xyxy boxes -> ``float64[A, B]`` IoU (pycocotools' box IoU)."""
    a = np.asarray(boxes_a, np.float64).reshape(-1, 4)
    b = np.asarray(boxes_b, np.float64).reshape(-1, 4)
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    to_xywh = lambda x: np.concatenate([x[:, :2], x[:, 2:] - x[:, :2]], axis=1)  # noqa: E731
    return np.asarray(mask_utils.iou(to_xywh(a).tolist(), to_xywh(b).tolist(), [0] * len(b)), np.float64)


def mask_iou_matrix(rles_a: Sequence[Mapping[str, Any]], rles_b: Sequence[Mapping[str, Any]]) -> np.ndarray:
    """COCO RLEs (as from :func:`pomona.ops.masks.mask_to_rle`) -> ``float64[A, B]`` mask IoU."""
    if len(rles_a) == 0 or len(rles_b) == 0:
        return np.zeros((len(rles_a), len(rles_b)))
    enc = lambda r: {"size": list(r["size"]), "counts": r["counts"].encode("ascii") if isinstance(r["counts"], str)  # noqa: E731
                     else r["counts"]}
    return np.asarray(mask_utils.iou([enc(r) for r in rles_a], [enc(r) for r in rles_b], [0] * len(rles_b)),
                      np.float64)


def match_image(
    scores: np.ndarray,
    pred_labels: np.ndarray,
    gt_labels: np.ndarray,
    ious: np.ndarray,
    iou_threshold: float = 0.5,
    pred_areas: Optional[np.ndarray] = None,
    gt_areas: Optional[np.ndarray] = None,
) -> Dict[str, np.ndarray]:
    """Greedy matching of one image's predictions to its ground truth.

    Args:
        scores: ``float[P]`` prediction scores.
        pred_labels, gt_labels: ``int[P]`` / ``int[G]``; only equal labels can match.
        ious: ``float[P, G]`` IoU of every prediction with every ground-truth object.
        iou_threshold: minimum IoU of a match (``>=``).
        pred_areas, gt_areas: optional areas (pixels^2) for the per-size breakdown.

    Returns:
        ``scores float[P]``, ``matched bool[P]``, ``iou float[P]`` (IoU with the matched object, 0 if
        none), ``pred_areas float[P]``, ``gt_match_score float[G]`` (score of the prediction that
        matched each object, -inf if none), ``gt_areas float[G]``.
    """
    scores = np.asarray(scores, np.float64).reshape(-1)
    pred_labels = np.asarray(pred_labels).reshape(-1)
    gt_labels = np.asarray(gt_labels).reshape(-1)
    num_pred, num_gt = len(scores), len(gt_labels)
    ious = np.asarray(ious, np.float64).reshape(num_pred, num_gt)
    matched = np.zeros(num_pred, bool)
    matched_iou = np.zeros(num_pred)
    gt_match_score = np.full(num_gt, -np.inf)
    gt_taken = np.zeros(num_gt, bool)
    for p in np.argsort(-scores, kind="stable"):
        candidates = (~gt_taken) & (gt_labels == pred_labels[p]) & (ious[p] >= iou_threshold)
        if not candidates.any():
            continue
        g = int(np.argmax(np.where(candidates, ious[p], -1.0)))
        gt_taken[g] = True
        matched[p], matched_iou[p] = True, ious[p, g]
        gt_match_score[g] = scores[p]
    return {
        "scores": scores,
        "matched": matched,
        "iou": matched_iou,
        "pred_areas": np.zeros(num_pred) if pred_areas is None else np.asarray(pred_areas, np.float64),
        "gt_match_score": gt_match_score,
        "gt_areas": np.zeros(num_gt) if gt_areas is None else np.asarray(gt_areas, np.float64),
    }


def concat_matches(per_image: Sequence[Mapping[str, np.ndarray]]) -> Dict[str, np.ndarray]:
    """Join :func:`match_image` results of many images into one record."""
    keys = ("scores", "matched", "iou", "pred_areas", "gt_match_score", "gt_areas")
    if not per_image:
        return {k: np.zeros(0, bool if k == "matched" else np.float64) for k in keys}
    return {k: np.concatenate([np.asarray(m[k]) for m in per_image]) for k in keys}


def _prf(tp: float, fp: float, fn: float) -> Dict[str, float]:
    precision = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return {"precision": precision, "recall": recall, "f1": f1}


def precision_recall_curve(matches: Mapping[str, np.ndarray]) -> Dict[str, np.ndarray]:
    """P-R curve over all score thresholds.

    Returns:
        ``thresholds float[K]`` (distinct scores, descending) and ``precision``, ``recall``, ``f1``
        ``float[K]``: the values when keeping predictions with score >= each threshold.
    """
    scores, matched = np.asarray(matches["scores"]), np.asarray(matches["matched"], bool)
    num_gt = len(matches["gt_match_score"])
    if len(scores) == 0:
        empty = np.zeros(0)
        return {"thresholds": empty, "precision": empty, "recall": empty, "f1": empty}
    order = np.argsort(-scores, kind="stable")
    sorted_scores = scores[order]
    tp = np.cumsum(matched[order])
    fp = np.cumsum(~matched[order])
    # Keep the last index of each run of equal scores: a threshold keeps all tied predictions.
    last = np.r_[np.flatnonzero(np.diff(sorted_scores) != 0), len(sorted_scores) - 1]
    tp, fp = tp[last].astype(np.float64), fp[last].astype(np.float64)
    precision = tp / (tp + fp)
    recall = tp / num_gt if num_gt else np.zeros_like(tp)
    denom = precision + recall
    f1 = np.divide(2 * precision * recall, denom, out=np.zeros_like(denom), where=denom > 0)
    return {"thresholds": sorted_scores[last], "precision": precision, "recall": recall, "f1": f1}


def average_precision(matches: Mapping[str, np.ndarray]) -> float:
    """Area under the P-R curve of the matching (all-point interpolation, as PASCAL VOC 2010+).

    The paper's "AP = area under P-R" at the matching's IoU threshold; precision at recall r is the
    best precision at any recall >= r.
    """
    curve = precision_recall_curve(matches)
    if len(curve["thresholds"]) == 0 or len(matches["gt_match_score"]) == 0:
        return 0.0
    recall = np.r_[0.0, curve["recall"]]
    precision = np.r_[0.0, curve["precision"]]
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    return float(np.sum((recall[1:] - recall[:-1]) * envelope[1:]))


def best_f1_threshold(matches: Mapping[str, np.ndarray]) -> float:
    """The score threshold maximising F1 (the highest such threshold on ties; 0.0 without predictions)."""
    curve = precision_recall_curve(matches)
    if len(curve["thresholds"]) == 0:
        return 0.0
    return float(curve["thresholds"][int(np.argmax(curve["f1"]))])


def counts_at_threshold(matches: Mapping[str, np.ndarray], score_threshold: float,
                        size: Optional[str] = None) -> Dict[str, float]:
    """TP / FP / FN, Precision, Recall, F1 and both mIoUs keeping predictions with score >= threshold.

    Args:
        size: restrict to one COCO size bucket (ground truth by its area, predictions by theirs).
    """
    keep = np.asarray(matches["scores"]) >= score_threshold
    gt_found = np.asarray(matches["gt_match_score"]) >= score_threshold
    gt_in = np.ones(len(gt_found), bool)
    if size is not None:
        low, high = SIZE_RANGES[size]
        pa, ga = np.asarray(matches["pred_areas"]), np.asarray(matches["gt_areas"])
        keep &= (pa >= low) & (pa < high)
        gt_in = (ga >= low) & (ga < high)
    matched = np.asarray(matches["matched"], bool) & keep
    tp_pred = int(matched.sum())
    fp = int(keep.sum()) - tp_pred
    tp = int((gt_found & gt_in).sum()) if size is not None else tp_pred
    fn = int(gt_in.sum()) - tp
    out = {"tp": tp, "fp": fp, "fn": fn, "num_gt": int(gt_in.sum()), "num_predictions": int(keep.sum())}
    out.update(_prf(tp, fp, fn) if size is None else _prf_sized(tp_pred, fp, tp, fn))
    if size is not None:  # a bucket without objects has no recall, one without predictions no precision
        if out["num_gt"] == 0:
            out.update(recall=None, f1=None)
        if out["num_predictions"] == 0:
            out.update(precision=None, f1=None)
    out["miou_paper"] = tp / (tp + fp + fn) if tp + fp + fn else 0.0
    ious = np.asarray(matches["iou"])[matched]
    out["mean_matched_iou"] = float(ious.mean()) if len(ious) else 0.0
    return out


def _prf_sized(tp_pred: int, fp: int, tp_gt: int, fn: int) -> Dict[str, float]:
    # Within a size bucket a prediction and its object can fall in different buckets, so precision
    # counts predictions of the bucket and recall counts objects of the bucket.
    precision = tp_pred / (tp_pred + fp) if tp_pred + fp else 0.0
    recall = tp_gt / (tp_gt + fn) if tp_gt + fn else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return {"precision": precision, "recall": recall, "f1": f1}


def paper_metrics(matches: Mapping[str, np.ndarray], score_threshold: Optional[float] = None) -> Dict[str, Any]:
    """The paper's numbers at one score threshold (chosen to maximise F1 when not given).

    Returns:
        ``score_threshold``, ``threshold_source`` (``"max-f1"`` or ``"given"``), the counts and
        rates of :func:`counts_at_threshold`, ``ap`` (:func:`average_precision`, threshold-free) and
        ``per_size`` the counts and rates per COCO size bucket.
    """
    source = "given"
    if score_threshold is None:
        score_threshold, source = best_f1_threshold(matches), "max-f1"
    out: Dict[str, Any] = {"score_threshold": float(score_threshold), "threshold_source": source}
    out.update(counts_at_threshold(matches, score_threshold))
    out["ap"] = average_precision(matches)
    out["per_size"] = {name: counts_at_threshold(matches, score_threshold, name) for name in SIZE_RANGES}
    return out


def coco_ground_truth(
    images: Sequence[Mapping[str, Any]],
    annotations_per_image: Sequence[Sequence[Mapping[str, Any]]],
    categories: Sequence[str],
) -> Dict[str, Any]:
    """Build a COCO ground-truth dict.

    Args:
        images: ``{"id", "width", "height", "file_name"}`` per image.
        annotations_per_image: per image, dicts with ``bbox`` (xyxy), ``category_id`` (1-based),
            optional ``segmentation`` (RLE), ``area``, ``iscrowd``.
        categories: names; category id = index + 1.
    """
    anns: List[Dict[str, Any]] = []
    for image, image_anns in zip(images, annotations_per_image):
        for ann in image_anns:
            x1, y1, x2, y2 = (float(v) for v in ann["bbox"])
            entry = {
                "id": len(anns) + 1,
                "image_id": int(image["id"]),
                "category_id": int(ann["category_id"]),
                "bbox": [x1, y1, x2 - x1, y2 - y1],
                "iscrowd": int(ann.get("iscrowd", 0)),
            }
            if ann.get("segmentation") is not None:
                entry["segmentation"] = ann["segmentation"]
            entry["area"] = float(ann["area"]) if ann.get("area") is not None else (x2 - x1) * (y2 - y1)
            anns.append(entry)
    return {
        "images": [dict(im) for im in images],
        "annotations": anns,
        "categories": [{"id": i + 1, "name": name} for i, name in enumerate(categories)],
    }


def coco_results(
    image_id: int, boxes: np.ndarray, scores: np.ndarray, labels: np.ndarray,
    rles: Optional[Sequence[Mapping[str, Any]]] = None,
) -> List[Dict[str, Any]]:
    """One image's predictions in COCO results format (``bbox`` xywh, ``segmentation`` RLE if given)."""
    out = []
    for i in range(len(scores)):
        x1, y1, x2, y2 = (float(v) for v in boxes[i])
        entry = {"image_id": int(image_id), "category_id": int(labels[i]), "bbox": [x1, y1, x2 - x1, y2 - y1],
                 "score": float(scores[i])}
        if rles is not None:
            entry["segmentation"] = dict(rles[i])
        out.append(entry)
    return out


def _coco_from_dict(data: Mapping[str, Any]) -> COCO:
    coco = COCO()
    coco.dataset = {k: list(v) for k, v in data.items() if k in ("images", "annotations", "categories")}
    with contextlib.redirect_stdout(io.StringIO()):
        coco.createIndex()
    return coco


def _results_coco(gt: COCO, results: Sequence[Mapping[str, Any]], iou_type: str) -> COCO:
    # Built by hand instead of COCO.loadRes, which fails on an empty result list.
    anns = []
    for i, res in enumerate(results):
        ann = dict(res)
        if iou_type == "segm":
            rle = ann["segmentation"]
            rle = {"size": list(rle["size"]), "counts": rle["counts"].encode("ascii")
                   if isinstance(rle["counts"], str) else rle["counts"]}
            ann["segmentation"] = rle
            ann["area"] = float(mask_utils.area(rle))
        else:
            ann["area"] = float(ann["bbox"][2] * ann["bbox"][3])
        ann["id"], ann["iscrowd"] = i + 1, 0
        anns.append(ann)
    return _coco_from_dict({"images": gt.dataset["images"], "categories": gt.dataset["categories"],
                            "annotations": anns})


def coco_evaluate(ground_truth: Mapping[str, Any], results: Sequence[Mapping[str, Any]],
                  iou_type: str = "segm") -> Dict[str, Optional[float]]:
    """COCO AP/AR with pycocotools.

    Args:
        ground_truth: a dict from :func:`coco_ground_truth` (annotations need ``segmentation`` for segm).
        results: COCO results (from :func:`coco_results`).
        iou_type: ``"segm"`` or ``"bbox"``.

    Returns:
        the 12 COCO statistics named as :data:`COCO_STAT_NAMES`, in 0..1; ``None`` where COCO gives -1
        (no ground truth in that size range). No predictions gives 0.0 where ground truth exists.
    """
    gt = _coco_from_dict(ground_truth)
    dt = _results_coco(gt, results, iou_type)
    evaluator = COCOeval(gt, dt, iouType=iou_type)
    with contextlib.redirect_stdout(io.StringIO()):
        evaluator.evaluate()
        evaluator.accumulate()
        evaluator.summarize()
    return {name: (None if value < 0 else float(value)) for name, value in zip(COCO_STAT_NAMES, evaluator.stats)}
