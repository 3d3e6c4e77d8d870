"""How a segmenter does on the real data of ``shared/data``: AppleBBCH81 crops and the Azure Kinect frame.

- :func:`tagged_apples_found`: the real RGB-D orchard frame has 28 tagged objects annotated (26 apples and
  two reference spheres; many more apples are visible and unlabelled, so only recall on the tagged fruit
  means anything). An apple counts as found when one predicted mask overlaps its labelled mask with
  IoU >= 0.5, one prediction per apple (greedy matching by IoU). The labelled masks are approximate
  (the tagged-fruit mask AND the box), which bounds the IoU a perfect mask can reach.
- :func:`photo_boxes_found`: on AppleBBCH81 crops (boxes only), the share of annotated boxes matched by a
  predicted box at IoU >= 0.5 above a score threshold, and COCO box AP when asked.

The network input size matters on the Kinect frame: its 1920x1080 image shows apples of ~40-60 px, while
the AppleBBCH81 crops (640 px, resized to the model's input) show them at the sizes the model was trained
on. :func:`matched_input_size` picks the input size at which the frame's median apple has the training
median's size -- the rule the model card uses -- so the result does not depend on a size tried on it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Dict, Sequence, Tuple

import numpy as np

from pomona.errors import DataError

__all__ = ["KINECT_FOLDER", "BALL_TAGS", "kinect_truth", "tagged_apples_found", "matched_input_size",
           "photo_boxes_found", "match_boxes", "default_shared_data"]

KINECT_FOLDER = "azure-kinect-orchard"
BALL_TAGS = ("BALL_060", "BALL_120")


def kinect_truth(data_dir: "os.PathLike[str] | str") -> Tuple[np.ndarray, Dict[str, np.ndarray]]:
    """``(rgb uint8[H, W, 3], {tag: bool[H, W] mask})`` of the tagged objects of the real Kinect frame."""
    from pomona.data.formats._common import read_label_image
    from pomona.data.io import read_color

    folder = Path(data_dir) / KINECT_FOLDER
    found = sorted(folder.glob("*_instances.json"))
    if not found:
        raise DataError("no *_instances.json (the tagged objects of the Kinect frame) here", folder)
    stem = found[0].name[: -len("_instances.json")]
    tag_of = json.loads(found[0].read_text())["labels"]
    labels = read_label_image(folder / f"{stem}_instances.png")
    rgb = read_color(folder / f"{stem}_color.png")
    return rgb, {tag: labels == int(k) for k, tag in tag_of.items()}


def matched_input_size(object_px: float, train_px: float, image_hw: Tuple[int, int], multiple: int = 32) -> Tuple[int, int]:
    """``(width, height)`` of a network input at which objects of median size ``object_px`` (in the image)
    appear at ``train_px``, rounded to ``multiple``."""
    scale = train_px / float(object_px)
    h, w = image_hw
    return (max(multiple, int(round(w * scale / multiple)) * multiple),
            max(multiple, int(round(h * scale / multiple)) * multiple))


def _predict_masks(model: Any, rgb: np.ndarray, score_threshold: float) -> Tuple[np.ndarray, np.ndarray]:
    import torch

    image = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float().div_(255.0)
    with torch.no_grad():
        out = model([image])[0]
    keep = out["scores"] >= score_threshold
    masks = out["masks"][keep]
    if masks.ndim == 4:
        masks = masks[:, 0]
    masks = (masks > 0.5) if masks.dtype != torch.bool else masks
    return masks.cpu().numpy(), out["scores"][keep].cpu().numpy()


def tagged_apples_found(model: Any, data_dir: "os.PathLike[str] | str", *, score_threshold: float = 0.3,
                        iou_threshold: float = 0.5) -> Dict[str, Any]:
    """Recall of the tagged apples (and, separately, the reference spheres) of the real Kinect frame.

    ``model`` follows the detection contract (a list of images in 0..1 -> dicts with ``masks`` and
    ``scores``), at whatever input size it was given. Returns ``apples``, ``found``, ``share``,
    ``per_tag {tag: best IoU}``, ``spheres_found`` and ``predictions`` (masks above the threshold).
    """
    from pomona.experiments.localization import match_masks

    rgb, truth = kinect_truth(data_dir)
    pred, scores = _predict_masks(model, rgb, score_threshold)
    tags = [t for t in truth if t not in BALL_TAGS]
    out: Dict[str, Any] = {"score_threshold": score_threshold, "iou_threshold": iou_threshold,
                           "predictions": int(len(pred))}
    for name, group in (("apples", tags), ("spheres", [t for t in BALL_TAGS if t in truth])):
        gt = np.stack([truth[t] for t in group]) if group else np.zeros((0,) + rgb.shape[:2], bool)
        match = match_masks(pred, gt, iou_threshold)
        found = sorted({group[g] for g in match if g >= 0})
        best = {}
        if len(pred) and len(gt):
            inter = np.einsum("phw,ghw->pg", pred.astype(np.float32), gt.astype(np.float32))
            union = pred.reshape(len(pred), -1).sum(1)[:, None] + gt.reshape(len(gt), -1).sum(1)[None] - inter
            best = {t: float((inter / np.maximum(union, 1))[:, g].max()) for g, t in enumerate(group)}
        out[name] = {"count": len(group), "found": len(found), "share": len(found) / max(1, len(group)),
                     "found_tags": found, "best_iou": best}
    return out


def match_boxes(gt: np.ndarray, pred: np.ndarray, iou_threshold: float = 0.5) -> int:
    """Number of ``gt`` boxes (xyxy ``[G, 4]``) matched one-to-one by ``pred`` boxes (``[P, 4]``) at
    ``iou_threshold``, greedily from the highest IoU."""
    import torch
    from torchvision.ops import box_iou

    gt = torch.as_tensor(np.asarray(gt, np.float32)).reshape(-1, 4)
    pred = torch.as_tensor(np.asarray(pred, np.float32)).reshape(-1, 4)
    if len(gt) == 0 or len(pred) == 0:
        return 0
    iou = box_iou(gt, pred)
    pred_taken, gt_taken, hits = np.zeros(len(pred), bool), np.zeros(len(gt), bool), 0
    for flat in torch.argsort(iou.flatten(), descending=True).tolist():
        g, p = divmod(flat, len(pred))
        if iou[g, p] < iou_threshold:
            break
        if not pred_taken[p] and not gt_taken[g]:
            pred_taken[p] = gt_taken[g] = True
            hits += 1
    return hits


def default_shared_data() -> Path:
    """``$POMONA_SHARED_DATA``, else the ``shared/data`` folder beside the checkout (may not exist)."""
    env = os.environ.get("POMONA_SHARED_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[4] / "shared" / "data"  # src/pomona/experiments -> checkout's parent


def photo_boxes_found(model: Any, samples: Sequence[Any], *, score_threshold: float = 0.3,
                      iou_threshold: float = 0.5) -> Dict[str, Any]:
    """Share of annotated boxes matched one-to-one by a predicted box at ``iou_threshold`` (scores above
    ``score_threshold``), per image and overall."""
    import torch

    per_image, total, found = [], 0, 0
    for sample in samples:
        image = torch.from_numpy(np.ascontiguousarray(sample.image)).permute(2, 0, 1).float().div_(255.0)
        with torch.no_grad():
            out = model([image])[0]
        boxes = out["boxes"][out["scores"] >= score_threshold].float().cpu().numpy()
        gt = np.asarray(sample.instances.boxes, np.float32).reshape(-1, 4)
        hit = match_boxes(gt, boxes, iou_threshold)
        per_image.append({"file_name": sample.file_name, "boxes": int(len(gt)), "found": hit,
                          "predictions": int(len(boxes))})
        total, found = total + len(gt), found + hit
    return {"images": per_image, "boxes": total, "found": found, "share": found / max(1, total),
            "score_threshold": score_threshold, "iou_threshold": iou_threshold}
