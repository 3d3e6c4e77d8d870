"""Metrics on hand-made cases whose answers are known, and against pycocotools run directly."""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest
import torch
import torchvision
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from pomona.data.sample import Instances, Sample
from pomona.engine import metrics as M
from pomona.engine.evaluate import evaluate
from pomona.ops.masks import mask_to_rle



pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _square(h, w, x, y, size):
    m = np.zeros((h, w), bool)
    m[y:y + size, x:x + size] = True
    return m


def _gt_one_box(box, mask=None, h=200, w=200):
    anns = [{"bbox": box, "category_id": 1}]
    if mask is not None:
        anns[0]["segmentation"] = mask_to_rle(mask)
        anns[0]["area"] = float(mask.sum())
    return M.coco_ground_truth([{"id": 1, "width": w, "height": h, "file_name": "a.png"}], [anns], ["apple"])


def test_perfect_predictions_give_ap_one_for_masks_and_boxes():
    h, w = 120, 160
    masks = [_square(h, w, 10, 10, 30), _square(h, w, 60, 40, 50), _square(h, w, 120, 80, 12)]
    boxes = [[10, 10, 40, 40], [60, 40, 110, 90], [120, 80, 132, 92]]
    anns = [{"bbox": b, "category_id": 1, "segmentation": mask_to_rle(m), "area": float(m.sum())}
            for b, m in zip(boxes, masks)]
    gt = M.coco_ground_truth([{"id": 7, "width": w, "height": h, "file_name": "x"}], [anns], ["apple"])
    scores = np.array([0.9, 0.8, 0.7])
    labels = np.ones(3, np.int64)
    segm = M.coco_evaluate(gt, M.coco_results(7, np.array(boxes), scores, labels, [mask_to_rle(m) for m in masks]),
                           "segm")
    bbox = M.coco_evaluate(gt, M.coco_results(7, np.array(boxes), scores, labels), "bbox")
    for stats in (segm, bbox):
        assert stats["AP"] == pytest.approx(1.0) and stats["AP50"] == pytest.approx(1.0)
        assert stats["AP75"] == pytest.approx(1.0) and stats["AR100"] == pytest.approx(1.0)
        assert stats["AP_small"] == pytest.approx(1.0) and stats["AP_medium"] == pytest.approx(1.0)
        assert stats["AP_large"] is None  # no large object: COCO's -1 becomes None


def test_no_predictions_give_zero():
    gt = _gt_one_box([0, 0, 50, 50], _square(200, 200, 0, 0, 50))
    for kind in ("segm", "bbox"):
        stats = M.coco_evaluate(gt, [], kind)
        assert stats["AP"] == 0.0 and stats["AP50"] == 0.0 and stats["AR100"] == 0.0
    matches = M.match_image(np.zeros(0), np.zeros(0), np.array([1]), np.zeros((0, 1)))
    paper = M.paper_metrics(M.concat_matches([matches]))
    assert (paper["tp"], paper["fp"], paper["fn"]) == (0, 0, 1)
    assert paper["precision"] == 0.0 and paper["recall"] == 0.0 and paper["f1"] == 0.0


def test_known_shift_gives_the_hand_computed_coco_ap():
    # A 100x100 box shifted by 20 px: IoU = 80*100 / (120*100) = 2/3, so it matches at the COCO IoU
    # thresholds 0.50, 0.55, 0.60, 0.65 (4 of 10) with precision 1: AP = 0.4, AP50 = 1, AP75 = 0.
    gt = _gt_one_box([50, 50, 150, 150])
    res = M.coco_results(1, np.array([[70, 50, 170, 150]]), np.array([0.9]), np.array([1]))
    stats = M.coco_evaluate(gt, res, "bbox")
    assert stats["AP"] == pytest.approx(0.4) and stats["AP50"] == pytest.approx(1.0) and stats["AP75"] == 0.0
    # The same with masks: a 40x40 square shifted by 8 px, IoU = 32/48 = 2/3.
    gt_m = _gt_one_box([20, 20, 60, 60], _square(200, 200, 20, 20, 40))
    res_m = M.coco_results(1, np.array([[28, 20, 68, 60]]), np.array([0.9]), np.array([1]),
                           [mask_to_rle(_square(200, 200, 28, 20, 40))])
    stats_m = M.coco_evaluate(gt_m, res_m, "segm")
    assert stats_m["AP"] == pytest.approx(0.4) and stats_m["AP75"] == 0.0


def test_coco_evaluate_equals_pycocotools_run_directly():
    rng = np.random.default_rng(0)
    images, anns, results = [], [], []
    for image_id in range(1, 6):
        images.append({"id": image_id, "width": 300, "height": 300, "file_name": f"{image_id}.png"})
        image_anns = []
        for _ in range(int(rng.integers(1, 5))):
            x, y, s = rng.uniform(0, 200), rng.uniform(0, 200), rng.uniform(10, 90)
            image_anns.append({"bbox": [x, y, x + s, y + s], "category_id": 1})
            if rng.random() < 0.8:  # a shifted, rescaled detection
                dx, dy, k = rng.normal(0, 0.15 * s, 2).tolist() + [rng.uniform(0.8, 1.2)]
                results.append({"image_id": image_id, "category_id": 1, "bbox": [x + dx, y + dy, s * k, s * k],
                                "score": float(rng.uniform(0.05, 1))})
        if rng.random() < 0.5:  # a false positive
            results.append({"image_id": image_id, "category_id": 1, "bbox": [250.0, 250.0, 30.0, 30.0],
                            "score": float(rng.uniform(0.05, 1))})
        anns.append(image_anns)
    gt = M.coco_ground_truth(images, anns, ["apple"])
    ours = M.coco_evaluate(gt, results, "bbox")

    coco_gt = COCO()
    coco_gt.dataset = json.loads(json.dumps(gt))
    with contextlib.redirect_stdout(io.StringIO()):
        coco_gt.createIndex()
        coco_dt = coco_gt.loadRes(json.loads(json.dumps(results)))
        ev = COCOeval(coco_gt, coco_dt, "bbox")
        ev.evaluate(), ev.accumulate(), ev.summarize()
    expected = {n: (None if v < 0 else v) for n, v in zip(M.COCO_STAT_NAMES, ev.stats)}
    assert 0.05 < expected["AP"] < 0.95  # a non-trivial case
    assert ours == pytest.approx(expected)


def test_paper_metrics_against_a_hand_computation():
    # Image 1: objects A, B. p1 (0.9) hits A with IoU 0.8; p2 (0.8) is a duplicate on A (IoU 0.7) -> FP;
    # p3 (0.3) hits B with IoU 0.6. Image 2: object C; p4 (0.6) overlaps it with IoU 0.3 only -> FP.
    m1 = M.match_image(np.array([0.9, 0.8, 0.3]), np.ones(3), np.ones(2),
                       np.array([[0.8, 0.0], [0.7, 0.1], [0.05, 0.6]]))
    m2 = M.match_image(np.array([0.6]), np.ones(1), np.ones(1), np.array([[0.3]]))
    matches = M.concat_matches([m1, m2])
    assert matches["matched"].tolist() == [True, False, True, False]

    everything = M.counts_at_threshold(matches, 0.0)
    assert (everything["tp"], everything["fp"], everything["fn"]) == (2, 2, 1)
    assert everything["precision"] == pytest.approx(2 / 4)
    assert everything["recall"] == pytest.approx(2 / 3)
    assert everything["f1"] == pytest.approx(2 * 0.5 * (2 / 3) / (0.5 + 2 / 3))
    assert everything["miou_paper"] == pytest.approx(2 / (2 + 2 + 1))
    assert everything["mean_matched_iou"] == pytest.approx((0.8 + 0.6) / 2)

    # Thresholds 0.9 / 0.8 / 0.6 / 0.3 give F1 0.5, 0.4, 1/3, 4/7: the best is at 0.3.
    curve = M.precision_recall_curve(matches)
    assert curve["thresholds"].tolist() == [0.9, 0.8, 0.6, 0.3]
    assert curve["f1"] == pytest.approx([0.5, 0.4, 1 / 3, 4 / 7])
    paper = M.paper_metrics(matches)
    assert paper["score_threshold"] == pytest.approx(0.3) and paper["threshold_source"] == "max-f1"
    assert paper["f1"] == pytest.approx(4 / 7)
    # Interpolated precision is 1 up to recall 1/3 and 0.5 up to 2/3: AP = 1/3 + 0.5/3 = 0.5.
    assert M.average_precision(matches) == pytest.approx(0.5) and paper["ap"] == pytest.approx(0.5)
    top = M.paper_metrics(matches, score_threshold=0.85)
    assert (top["tp"], top["fp"], top["fn"], top["threshold_source"]) == (1, 0, 2, "given")
    assert top["precision"] == 1.0 and top["recall"] == pytest.approx(1 / 3)


def test_matching_prefers_highest_iou_and_respects_classes():
    # One prediction, two objects: it takes the one it overlaps more.
    m = M.match_image(np.array([0.9]), np.array([1]), np.array([1, 1]), np.array([[0.55, 0.9]]))
    assert m["iou"].tolist() == [0.9] and m["gt_match_score"].tolist() == [-np.inf, 0.9]
    # A perfect overlap of the wrong class does not match.
    m = M.match_image(np.array([0.9]), np.array([2]), np.array([1]), np.array([[1.0]]))
    assert not m["matched"].any()
    # The IoU threshold is inclusive.
    m = M.match_image(np.array([0.9]), np.array([1]), np.array([1]), np.array([[0.5]]), iou_threshold=0.5)
    assert m["matched"].all()


def test_per_size_breakdown_counts_objects_and_predictions_by_area():
    # A small object found, a medium object missed, a large false positive.
    m = M.match_image(np.array([0.9, 0.8]), np.ones(2), np.ones(2), np.array([[0.9, 0.0], [0.0, 0.0]]),
                      pred_areas=np.array([20 * 20, 100 * 100]), gt_areas=np.array([20 * 20, 50 * 50]))
    sizes = M.paper_metrics(M.concat_matches([m]), score_threshold=0.5)["per_size"]
    assert (sizes["small"]["tp"], sizes["small"]["fn"], sizes["small"]["fp"]) == (1, 0, 0)
    assert (sizes["medium"]["tp"], sizes["medium"]["fn"], sizes["medium"]["recall"]) == (0, 1, 0.0)
    assert (sizes["large"]["fp"], sizes["large"]["precision"], sizes["large"]["num_gt"]) == (1, 0.0, 0)
    assert sizes["large"]["recall"] is None and sizes["medium"]["precision"] is None  # undefined, not 0


def test_box_and_mask_iou_agree_with_independent_computations():
    rng = np.random.default_rng(1)
    a = np.sort(rng.uniform(0, 50, (5, 2, 2)), axis=1).transpose(0, 2, 1).reshape(5, 4)[:, [0, 2, 1, 3]]
    b = np.sort(rng.uniform(0, 50, (3, 2, 2)), axis=1).transpose(0, 2, 1).reshape(3, 4)[:, [0, 2, 1, 3]]
    expected = torchvision.ops.box_iou(torch.tensor(a), torch.tensor(b)).numpy()
    assert M.box_iou_matrix(a, b) == pytest.approx(expected)
    m1, m2 = _square(40, 40, 0, 0, 20), _square(40, 40, 10, 10, 20)
    iou = M.mask_iou_matrix([mask_to_rle(m1)], [mask_to_rle(m2), mask_to_rle(m1)])
    assert iou == pytest.approx(np.array([[100 / 700, 1.0]]))
    assert M.mask_iou_matrix([], [mask_to_rle(m1)]).shape == (0, 1)


class _Oracle(torch.nn.Module):
    """Returns each sample's ground truth (optionally shifted) as predictions, in call order."""

    def __init__(self, samples, shift=0):
        super().__init__()
        self.samples, self.shift, self.calls = samples, shift, 0
        self.weight = torch.nn.Parameter(torch.zeros(3))

    def forward(self, images, targets=None):
        outs = []
        for _ in images:
            inst = self.samples[self.calls % len(self.samples)].instances
            self.calls += 1
            masks = np.roll(inst.masks, self.shift, axis=2)
            boxes = inst.boxes + np.array([self.shift, 0, self.shift, 0], np.float32)
            outs.append({"boxes": torch.tensor(boxes), "labels": torch.tensor(inst.labels + 1),
                         "scores": torch.linspace(0.9, 0.5, len(inst)), "masks": torch.tensor(masks[:, None]).float()})
        return outs


def _square_samples():
    samples = []
    for i, (x, y, s) in enumerate([(5, 5, 20), (40, 10, 16), (10, 30, 24)]):
        m = _square(64, 80, x, y, s)[None]
        samples.append(Sample(np.zeros((64, 80, 3), np.uint8),
                              Instances(np.array([[x, y, x + s, y + s]], np.float32), np.zeros(1, np.int64), m),
                              image_id=i + 1, file_name=f"{i}.png"))
    return samples


def test_evaluate_with_an_oracle_model_and_its_files(tmp_path):
    samples = _square_samples()
    result = evaluate(_Oracle(samples), samples, out_dir=tmp_path, max_overlays=2, fps_warmup=0)
    assert result["segm"]["AP"] == pytest.approx(1.0) and result["bbox"]["AP"] == pytest.approx(1.0)
    paper = result["paper"]
    assert (paper["precision"], paper["recall"], paper["f1"], paper["miou_paper"]) == (1.0, 1.0, 1.0, 1.0)
    assert paper["mean_matched_iou"] == pytest.approx(1.0) and result["params"] == 3 and paper["ap"] == 1.0
    assert result["timing"]["images_timed"] == 3 and result["timing"]["fps_model"] > 0
    preds = json.loads((tmp_path / "predictions.json").read_text())
    assert len(preds) == 3 and {"image_id", "category_id", "bbox", "score", "segmentation"} <= set(preds[0])
    assert (tmp_path / "pr_curve.png").read_bytes()[:4] == b"\x89PNG"
    assert len(list((tmp_path / "overlays").glob("*.png"))) == 2
    assert json.loads((tmp_path / "metrics.json").read_text())["paper"]["f1"] == 1.0


def test_evaluate_with_a_shifted_oracle_matches_the_hand_value():
    # 20/16/24 px squares shifted by 4 px: IoU = (s-4)/(s+4) = 0.667, 0.6, 0.714; all above 0.5.
    samples = _square_samples()
    result = evaluate(_Oracle(samples, shift=4), samples, flops=False)
    assert result["paper"]["f1"] == 1.0
    assert result["paper"]["mean_matched_iou"] == pytest.approx(np.mean([16 / 24, 12 / 20, 20 / 28]))
    # Every IoU is in [0.5, 0.75): all found at IoU 0.5, none at 0.75.
    assert result["segm"]["AP50"] == pytest.approx(1.0)
    assert result["segm"]["AP75"] == 0.0


class _Nothing(torch.nn.Module):
    def forward(self, images, targets=None):
        return [{"boxes": torch.zeros((0, 4)), "labels": torch.zeros(0, dtype=torch.int64), "scores": torch.zeros(0),
                 "masks": torch.zeros((0, 1) + tuple(im.shape[-2:]))} for im in images]


def test_evaluate_a_model_that_finds_nothing(tmp_path):
    result = evaluate(_Nothing(), _square_samples(), out_dir=tmp_path, flops=False)
    assert result["segm"]["AP"] == 0.0 and result["bbox"]["AR100"] == 0.0
    assert (result["paper"]["tp"], result["paper"]["fn"], result["paper"]["f1"]) == (0, 3, 0.0)
    assert json.loads((tmp_path / "predictions.json").read_text()) == []
