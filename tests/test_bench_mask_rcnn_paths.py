"""`pomona bench`'s Mask R-CNN peer on its exported paths (:mod:`pomona.bench.mask_rcnn`).

The exported graph must compute what the eager ``model`` stage computes. Parity is checked on a
torchvision Mask R-CNN with a ResNet-18 FPN trunk and thin heads (random weights, seed 0, 128x96
input): the graph holds the same detection ops as the R50-FPN peer (RPN, RoIAlign, NMS, box and mask
heads), at a fraction of the export time; ``tests/test_inference.py``'s bench CLI test runs the
R50-FPN peer itself through every path.
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import torch

from pomona.bench import mask_rcnn as mr
from pomona.bench.common import BenchConfig, ModelRow, _bench_frame, _to_tensor

pytestmark = pytest.mark.usefixtures("one_torch_thread")

HAS_ORT = importlib.util.find_spec("onnxruntime") is not None
HAS_OV = importlib.util.find_spec("openvino") is not None
SIZE = (128, 96)  # width, height
DETECTIONS = 20
#: parity tolerances, fp32 on both sides, on eager's top TOP_K detections matched by box IoU. Measured
#: here on the synthetic frame (worst of onnxruntime 1.32 / OpenVINO 2026.5, top 20): this model score
#: 4e-7, box IoU 0.999998, mask probability 3e-5; the R50-FPN peer at 128x96 and 160x128 score 1.6e-5,
#: IoU 0.9996, mask 1.5e-3 (on uniform-noise input: score 1.3e-4, box 4e-3 px, mask 6e-3).
BOX_IOU, SCORE_TOL, MASK_TOL, TOP_K = 0.999, 1e-4, 2e-3, 10


def small_mask_rcnn(width: int, height: int, detections: int) -> torch.nn.Module:
    """torchvision's Mask R-CNN with a ResNet-18 FPN and thin heads: the peer's graph, smaller."""
    from torchvision.models.detection import MaskRCNN
    from torchvision.models.detection.backbone_utils import resnet_fpn_backbone
    from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
    from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor

    torch.manual_seed(0)
    backbone = resnet_fpn_backbone(backbone_name="resnet18", weights=None, trainable_layers=5,
                                   norm_layer=torch.nn.BatchNorm2d)
    return MaskRCNN(backbone, num_classes=None, min_size=min(width, height), max_size=max(width, height),
                    box_score_thresh=0.0, box_detections_per_img=detections,
                    box_head=TwoMLPHead(256 * 7 * 7, 128), box_predictor=FastRCNNPredictor(128, 2),
                    mask_head=MaskRCNNHeads(256, (64, 64), 1), mask_predictor=MaskRCNNPredictor(64, 64, 2)).eval()


@pytest.fixture(scope="module")
def exported():
    """(model, batch, eager detections, ONNX graph) on one synthetic frame."""
    model = small_mask_rcnn(*SIZE, DETECTIONS)
    frame, _ = _bench_frame(SIZE, 0)
    with torch.inference_mode():
        batch, _ = model.transform([_to_tensor(frame.rgb)])
    with torch.no_grad():
        eager = mr.MaskRCNNNetwork(model, batch.image_sizes[0])(batch.tensors)
    graph = mr.export_mask_rcnn(model, batch.tensors, batch.image_sizes[0])
    return model, batch, dict(zip(mr.OUTPUT_NAMES, eager)), graph


def _compare(eager, other):
    """Worst differences of ``other``'s detections from ``eager``'s: (sorted scores, box IoU of each
    of eager's top-k with its best match, that match's score, mask probabilities, label)."""
    from torchvision.ops import box_iou

    assert other["boxes"].shape == eager["boxes"].shape and other["masks"].shape == eager["masks"].shape
    score_gap = (eager["scores"].sort().values - other["scores"].sort().values).abs().max().item()
    top = eager["scores"].argsort(descending=True)[:TOP_K]
    iou = box_iou(eager["boxes"][top], other["boxes"])
    best_iou, match = iou.max(1)
    match_score = (eager["scores"][top] - other["scores"][match]).abs().max().item()
    mask = (eager["masks"][top] - other["masks"][match]).abs().max().item()
    same_label = bool((eager["labels"][top] == other["labels"][match]).all())
    return score_gap, best_iou.min().item(), match_score, mask, same_label


@pytest.mark.parametrize("backend", [
    pytest.param("onnxruntime", marks=pytest.mark.skipif(not HAS_ORT, reason="onnxruntime is not installed")),
    pytest.param("openvino", marks=pytest.mark.skipif(not HAS_OV, reason="openvino is not installed")),
])
def test_exported_graph_matches_eager(exported, backend):
    model, batch, eager, graph = exported
    assert len(eager["scores"]) == DETECTIONS  # score threshold 0: the top DETECTIONS instances
    other = mr.exported_runner(graph, backend, "fp32")(batch.tensors)[0]
    assert set(other) == set(mr.OUTPUT_NAMES)
    assert other["boxes"].dtype == torch.float32 and other["masks"].shape[1:] == (1, 28, 28)
    score_gap, iou, match_score, mask, same_label = _compare(eager, other)
    assert score_gap <= SCORE_TOL and match_score <= SCORE_TOL
    assert iou >= BOX_IOU and same_label
    assert mask <= MASK_TOL
    # the graph ends where the eager stage ends: the transform's paste-back takes its output as is
    with torch.inference_mode():
        pasted = model.transform.postprocess([other], batch.image_sizes, [(SIZE[1], SIZE[0])])[0]
    assert pasted["masks"].shape == (DETECTIONS, 1, SIZE[1], SIZE[0])


def test_the_comparison_sees_a_wrong_graph(exported):
    """The parity check is not vacuous: detections from a different model fail it."""
    _, batch, eager, _ = exported
    torch.manual_seed(1)
    other_model = small_mask_rcnn(*SIZE, DETECTIONS)
    for p in other_model.roi_heads.parameters():
        torch.nn.init.normal_(p, std=0.05)
    with torch.no_grad():
        other = dict(zip(mr.OUTPUT_NAMES, mr.MaskRCNNNetwork(other_model, batch.image_sizes[0])(batch.tensors)))
    score_gap, iou, match_score, mask, _ = _compare(eager, other)
    assert score_gap > SCORE_TOL or iou < BOX_IOU or match_score > SCORE_TOL or mask > MASK_TOL


def _row() -> ModelRow:
    cfg = BenchConfig(size=SIZE, repeats=1, warmup=0, detections=5)
    frame, _ = _bench_frame(SIZE, 0)
    return mr.peer_mask_rcnn("mask_rcnn_r50_fpn", cfg, frame, 1.0, build=small_mask_rcnn)


def test_bench_row_times_every_installed_path():
    row = _row()
    expected = {"fp32 eager"} | ({"fp32/onnxruntime"} if HAS_ORT else set())
    if HAS_OV:
        expected.add(("bf16" if mr._bf16_fast() else "fp32") + "/openvino")
    assert expected <= set(row.forward_ms), (row.forward_ms, row.path_errors)
    assert not (set(row.path_errors) & set(row.forward_ms))  # a path either ran or says why not
    for label in {"fp32/onnxruntime", "fp32/openvino"} - set(row.forward_ms):
        assert "not installed" in row.path_errors.get(label, "not installed")
    assert row.path in row.forward_ms and row.stages_ms["model"] == min(row.forward_ms.values())
    assert row.dtype == ("bf16" if row.path.startswith("bf16") else "fp32")
    assert set(row.stages_ms) == {"preprocess", "model", "postprocess", "localize"}
    assert all(v > 0 for v in row.stages_ms.values()) and row.detections == 5


def test_a_path_that_cannot_run_says_why_and_the_others_still_time(monkeypatch):
    def broken_export(*args, **kwargs):
        raise RuntimeError("Exporting the operator 'torchvision::nms' to ONNX opset version 17 is not supported")

    monkeypatch.setattr(mr, "export_mask_rcnn", broken_export)
    monkeypatch.setattr(mr, "_exported_paths", lambda: ({"fp32/onnxruntime": ("onnxruntime", "fp32"),
                                                         "fp32/openvino": ("openvino", "fp32")}, {}))
    row = _row()
    assert set(row.forward_ms) == {"fp32 eager"} | ({"bf16+cl/eager (autocast)"} if mr._bf16_fast() else set())
    for label in ("fp32/onnxruntime", "fp32/openvino"):
        assert row.path_errors[label].startswith("ONNX export failed: RuntimeError: Exporting the operator")

    def runner(graph, backend, precision="fp32"):
        if backend == "openvino":
            raise ValueError("Cannot create NonMaxSuppression layer")
        return lambda x: [{"boxes": torch.zeros(0, 4), "labels": torch.zeros(0, dtype=torch.int64),
                           "scores": torch.zeros(0), "masks": torch.zeros(0, 1, 28, 28)}]

    monkeypatch.setattr(mr, "export_mask_rcnn", lambda *a: b"graph")
    monkeypatch.setattr(mr, "exported_runner", runner)
    row = _row()
    assert "fp32/onnxruntime" in row.forward_ms
    assert row.path_errors == {"fp32/openvino": "openvino could not run the exported graph: "
                                                "ValueError: Cannot create NonMaxSuppression layer"}


def test_the_report_prints_the_paths_and_why_one_did_not_run():
    from pomona.bench.report import format_report

    row = {"name": "mask_rcnn_r50_fpn", "family": "peer", "path": "fp32/onnxruntime", "weights": "random",
           "stages_ms": {"preprocess": 1.0, "model": 10.0, "postprocess": 2.0, "localize": 1.0}, "total_ms": 14.0,
           "forward_ms": {"fp32 eager": 12.0, "fp32/onnxruntime": 10.0}, "detections": 5, "params": 44e6,
           "gflops": 1.0, "dtype": "fp32", "path_errors": {"fp32/openvino": "openvino is not installed"}}
    text = format_report({"frame": {"width": 128, "height": 96, "apples": 1}, "torch": "x", "threads": 1,
                          "repeats": 1, "warmup": 0, "detections": 5, "matmul_peak_gflops": {"fp32": 100.0},
                          "rows": [row], "targets": []})
    assert "fp32 eager 12.0, fp32/onnxruntime 10.0 (best: fp32/onnxruntime)" in text
    assert "fp32/openvino not run: openvino is not installed" in text
