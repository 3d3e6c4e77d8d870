"""YOLACT: parameter count, Fast NMS, anchors, losses, contract, overfitting, empty images, ONNX.

The learning tests use ``yolact_tiny`` (the same architecture, 0.38M parameters, 128 px) on disc
scenes; the full ``yolact_r50_fpn`` is only built (about a second) for its parameter count.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torchvision

from pomona.errors import ModelError
from pomona.models import build_model, list_models
from pomona.models.yolact.losses import box_region, downsample_masks, ohem_cross_entropy
from pomona.ops.fast_nms import batched_fast_nms, fast_nms

from test_solov2_train import _disc_image, _mask_iou

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _conv(cin, cout, k):
    return cin * cout * k * k + cout


# ----------------------------------------------------------------------------- parameter count


def test_yolact_r50_fpn_has_the_papers_parameter_count():
    model = build_model("yolact_r50_fpn")
    resnet50 = torchvision.models.resnet50(weights=None)
    backbone = sum(p.numel() for n, p in resnet50.named_parameters() if not n.startswith("fc."))
    fpn = sum(_conv(c, 256, 1) + _conv(256, 256, 3) for c in (512, 1024, 2048))
    extra = _conv(2048, 256, 3) + _conv(256, 256, 3)  # P6 from C5, P7 from P6
    anchors, prototypes, classes = 3, 32, 1
    head = _conv(256, 256, 3) + _conv(256, anchors * (classes + 1), 3) + _conv(256, anchors * 4, 3) \
        + _conv(256, anchors * prototypes, 3)
    protonet = 4 * _conv(256, 256, 3) + _conv(256, prototypes, 1)
    semantic = _conv(256, classes, 1)
    expected = backbone + fpn + extra + head + protonet + semantic
    total = sum(p.numel() for p in model.parameters())
    assert total == expected == 34_727_123
    assert abs(total / 34.73e6 - 1) < 0.005  # the segmentation paper's Table 2: 34.73M
    assert model.transform.min_size == (550,) and model.transform.max_size == 550
    assert model.anchors.sizes == [24, 48, 96, 192, 384] and model.anchors.num_anchors == 3


def test_models_are_registered_and_bad_arguments_fail_clearly():
    assert {"yolact_r50_fpn", "yolact_tiny"} <= set(list_models())
    with pytest.raises(ModelError, match="num_classes"):
        build_model("yolact_tiny", num_classes=0)
    with pytest.raises(ModelError, match="unknown YOLACT options"):
        build_model("yolact_tiny", negpos=3)
    with pytest.raises(ModelError, match="test_cfg"):
        build_model("yolact_tiny", test_cfg={"score": 0.1})
    with pytest.raises(ModelError, match="anchor sizes"):
        build_model("yolact_tiny", anchor_sizes=(8, 16))


# ----------------------------------------------------------------------------- Fast NMS


def _iou_numpy(a, b):
    x1, y1 = np.maximum(a[0], b[0]), np.maximum(a[1], b[1])
    x2, y2 = np.minimum(a[2], b[2]), np.minimum(a[3], b[3])
    inter = max(0.0, x2 - x1) * max(0.0, y2 - y1)
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union


def _fast_nms_by_definition(boxes, scores, threshold, top_k=-1):
    """Box j (in descending score order) survives iff no box ranked above it, kept or not, has IoU > threshold."""
    order = sorted(range(len(scores)), key=lambda i: -scores[i])  # Python's sort is stable
    if top_k > 0:
        order = order[:top_k]
    return [j for rank, j in enumerate(order)
            if all(_iou_numpy(boxes[i], boxes[j]) <= threshold for i in order[:rank])]


def _random_boxes(rng, n, clustered=True):
    centres = rng.uniform(20, 80, (n, 2)) if not clustered else rng.uniform(40, 60, (n, 2))
    sizes = rng.uniform(5, 40, (n, 2))
    return np.concatenate([centres - sizes / 2, centres + sizes / 2], 1).astype(np.float32)


@pytest.mark.parametrize("seed", range(6))
def test_fast_nms_equals_its_definition_on_random_boxes(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 60))
    boxes = _random_boxes(rng, n, clustered=seed % 2 == 0)
    scores = rng.uniform(0, 1, n).astype(np.float32)
    for threshold, top_k in ((0.5, -1), (0.3, -1), (0.7, 10)):
        got = fast_nms(torch.from_numpy(boxes), torch.from_numpy(scores), threshold, top_k).tolist()
        assert got == _fast_nms_by_definition(boxes, scores, threshold, top_k)
        # Fast NMS lets suppressed boxes suppress too: it never keeps a box standard NMS removes
        kept_by_nms = set(torchvision.ops.nms(torch.from_numpy(boxes), torch.from_numpy(scores), threshold).tolist())
        if top_k <= 0:
            assert set(got) <= kept_by_nms


def test_fast_nms_edge_cases():
    empty = fast_nms(torch.zeros(0, 4), torch.zeros(0), 0.5)
    assert empty.dtype == torch.int64 and empty.shape == (0,)
    one = torch.tensor([[0.0, 0, 10, 10]])
    assert fast_nms(one, torch.tensor([0.3]), 0.5).tolist() == [0]
    duplicates = one.repeat(3, 1)
    assert fast_nms(duplicates, torch.tensor([0.2, 0.9, 0.5]), 0.5).tolist() == [1]  # the best of identical boxes
    # a chain: A suppresses B, and B (suppressed) still suppresses C in Fast NMS; standard NMS keeps C
    chain = torch.tensor([[0.0, 0, 10, 10], [4.0, 0, 14, 10], [8.0, 0, 18, 10]])
    chain_scores = torch.tensor([0.9, 0.8, 0.7])
    assert fast_nms(chain, chain_scores, 0.4).tolist() == [0]
    assert torchvision.ops.nms(chain, chain_scores, 0.4).tolist() == [0, 2]
    with pytest.raises(ValueError, match="boxes"):
        fast_nms(torch.zeros(3, 5), torch.zeros(3), 0.5)


def test_batched_fast_nms_never_suppresses_across_labels():
    boxes = torch.tensor([[0.0, 0, 10, 10]] * 4)
    scores = torch.tensor([0.9, 0.8, 0.7, 0.6])
    keep, labels = batched_fast_nms(boxes, scores, torch.tensor([0, 0, 1, 1]), 0.5)
    assert keep.tolist() == [0, 2] and labels.tolist() == [0, 1]
    keep, labels = batched_fast_nms(boxes[:0], scores[:0], torch.zeros(0, dtype=torch.int64), 0.5)
    assert keep.shape == (0,) and labels.shape == (0,)


# ----------------------------------------------------------------------------- anchors, targets, loss parts


def test_anchors_are_centred_on_the_cells_of_every_level():
    model = build_model("yolact_tiny")
    for size in ((128, 160), (96, 224)):
        with torch.no_grad():
            levels = model.network.neck(model.network.backbone(torch.zeros(1, 3, *size)))
        grids = [tuple(v.shape[-2:]) for v in levels.values()]
        assert model.network.neck.grid_sizes(size) == grids  # the export metadata relies on this
        anchors = model.anchors_for(size)
        assert len(anchors) == 3 * sum(h * w for h, w in grids)
        with torch.no_grad():
            outputs = model.network(torch.zeros(1, 3, *size))
        assert outputs.cls_logits.shape[1] == outputs.box_deltas.shape[1] == len(anchors)
        # first level: row 0, column 1, the three aspect ratios (h / w = 1, 1/2, 2) at size 3 x stride
        stride = model.anchors.strides[0]
        first = anchors[3:6]
        centres = (first[:, :2] + first[:, 2:]) / 2
        assert torch.allclose(centres, torch.tensor([[1.5 * stride, 0.5 * stride]] * 3))
        w, h = first[:, 2] - first[:, 0], first[:, 3] - first[:, 1]
        assert torch.allclose(h / w, torch.tensor([1.0, 0.5, 2.0]), atol=0.15)
        assert torch.allclose((w * h).sqrt(), torch.full((3,), 3.0 * stride), rtol=0.1)


def test_ohem_keeps_three_hardest_negatives_per_positive():
    torch.manual_seed(0)
    logits = torch.randn(40, 2)
    labels = torch.zeros(40, dtype=torch.int64)
    positive = torch.zeros(40, dtype=torch.bool)
    positive[[3, 17]] = True
    labels[positive] = 1
    negative = ~positive
    negative[[5, 6]] = False  # ignored anchors (IoU between the thresholds) are never mined
    ce = torch.nn.functional.cross_entropy(logits, labels, reduction="none")
    hardest = sorted(ce[negative].tolist(), reverse=True)[:6]
    expected = ce[positive].sum() + sum(hardest)
    assert torch.allclose(ohem_cross_entropy(logits, labels, positive, negative, 3), expected)
    none = torch.zeros(40, dtype=torch.bool)
    assert float(ohem_cross_entropy(logits, labels * 0, none, negative, 3)) == 0.0  # no positives, no mining


def test_box_region_covers_every_touched_pixel():
    region = box_region(torch.tensor([[1.5, 0.0, 3.2, 2.0], [0.2, 0.2, 0.4, 0.4]]), (4, 5))
    expected = np.zeros((2, 4, 5), bool)
    expected[0, 0:2, 1:4] = True
    expected[1, 0, 0] = True  # a sub-pixel box still covers its pixel
    assert np.array_equal(region.numpy(), expected)


def test_downsampled_masks_are_padded_then_resized():
    masks = torch.zeros(1, 6, 8, dtype=torch.uint8)
    masks[0, :4, :4] = 1
    down = downsample_masks(masks, (8, 8), (4, 4))
    expected = torch.zeros(1, 4, 4)
    expected[0, :2, :2] = 1
    assert torch.equal(down, expected)
    assert downsample_masks(masks[:0], (8, 8), (4, 4)).shape == (0, 4, 4)


# ----------------------------------------------------------------------------- contract


def check_contract(outputs, images):
    assert len(outputs) == len(images)
    for image, out in zip(images, outputs):
        height, width = image.shape[-2:]
        assert set(out) == {"boxes", "labels", "scores", "masks"}
        n = len(out["boxes"])
        assert out["boxes"].dtype == torch.float32 and out["boxes"].shape == (n, 4)
        assert out["labels"].dtype == torch.int64 and out["labels"].shape == (n,)
        assert out["scores"].dtype == torch.float32 and out["scores"].shape == (n,)
        assert out["masks"].dtype == torch.float32 and out["masks"].shape == (n, 1, height, width)
        if n:
            boxes = out["boxes"]
            assert (boxes[:, :2] >= 0).all() and (boxes[:, 2] <= width).all() and (boxes[:, 3] <= height).all()
            assert (boxes[:, 2:] >= boxes[:, :2]).all()
            assert set(out["labels"].tolist()) <= {1}
            assert ((out["scores"] > 0) & (out["scores"] <= 1)).all()
            assert (out["scores"][:-1] >= out["scores"][1:]).all()
            masks = out["masks"][:, 0]
            assert ((masks >= 0) & (masks <= 1)).all()
            outside = ~box_region(boxes, (height, width))
            assert (masks[outside] == 0).all()  # assembled masks are cropped by their box


def test_eval_contract_at_the_original_image_size():
    torch.manual_seed(0)
    model = build_model("yolact_tiny", test_cfg={"score_thr": 0.0, "max_per_img": 20}).eval()
    images = [torch.rand(3, 100, 130), torch.rand(3, 90, 61)]
    with torch.no_grad():
        outputs = model(images)
    check_contract(outputs, images)
    assert all(len(o["boxes"]) == 20 for o in outputs)  # score threshold 0: the cap decides


def test_bad_inputs_are_model_errors():
    model = build_model("yolact_tiny")
    with pytest.raises(ModelError, match="image tensors"):
        model.eval()([torch.rand(100, 100)])
    model.train()
    with pytest.raises(ModelError, match="one target dict per image"):
        model([torch.rand(3, 64, 64)])
    with pytest.raises(ModelError, match="masks"):
        model([torch.rand(3, 64, 64)], [{"boxes": torch.zeros(0, 4), "labels": torch.zeros(0, dtype=torch.int64)}])
    bad_label = {"boxes": torch.tensor([[1.0, 1, 9, 9]]), "labels": torch.tensor([2]),
                 "masks": torch.ones(1, 64, 64, dtype=torch.uint8)}
    with pytest.raises(ModelError, match="labels must be 1..1"):
        model([torch.rand(3, 64, 64)], [bad_label])


# ----------------------------------------------------------------------------- learning


def test_overfitting_two_scenes_reaches_mask_iou_above_0_7():
    torch.manual_seed(0)
    model = build_model("yolact_tiny")
    images, targets = zip(_disc_image([(45, 50, 20)], seed=1), _disc_image([(80, 75, 26), (30, 30, 14)], seed=2))
    optimizer = torch.optim.Adam(model.parameters(), lr=5e-3)
    model.train()
    first = None
    # 60 steps: at 45 the mask loss still swings from step to step (1.2-2.0 on a 2-core AMD EPYC with
    # AVX-512, where the test then failed by a few per cent); at 60 it has converged there (IoU ~0.9)
    for _ in range(60):
        losses = model(list(images), list(targets))
        total = sum(losses.values())
        assert torch.isfinite(total)
        first = first or {k: v.item() for k, v in losses.items()}
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
    last = {k: v.item() for k, v in losses.items()}
    for key in ("loss_cls", "loss_box_reg", "loss_mask", "loss_semantic"):
        assert last[key] < 0.3 * first[key], (key, first, last)
    model.eval()
    with torch.no_grad():
        outputs = model(list(images))
    check_contract(outputs, images)
    for out, target in zip(outputs, targets):
        confident = out["scores"] > 0.3
        iou = _mask_iou(out["masks"][confident, 0] > 0.5, target["masks"].bool())
        assert (iou.max(0).values > 0.7).all(), iou  # every disc found by a confident mask


def test_images_without_apples_train_and_predict(blank_scene):
    blank, empty = blank_scene
    model = build_model("yolact_tiny")
    model.train()
    losses = model([blank], [empty])
    assert float(losses["loss_cls"]) == float(losses["loss_box_reg"]) == float(losses["loss_mask"]) == 0.0
    assert float(losses["loss_semantic"]) > 0  # the semantic head still learns "no apple here"
    sum(losses.values()).backward()
    assert model.network.semantic_head.weight.grad.abs().sum() > 0
    # mixed with an image that has apples: the empty one just contributes no positives
    image, target = _disc_image([(45, 50, 20)], seed=1)
    losses = model([blank, image], [empty, target])
    assert all(torch.isfinite(v) and v > 0 for v in losses.values())
    model.eval()
    with torch.no_grad():
        outputs = model([blank])
    check_contract(outputs, [blank])
    model.test_cfg.score_thr = 1.0  # nothing passes: the empty result keeps its shapes
    with torch.no_grad():
        (none,) = model([blank])
    assert none["boxes"].shape == (0, 4) and none["masks"].shape == (0, 1, 96, 120)


def test_trains_and_evaluates_through_the_engine(tmp_path, tiny_detector_run):
    from pomona.engine.checkpoint import load_model
    from pomona.engine.train import train

    cfg = tiny_detector_run("yolact_tiny", "eval.flops=true")
    result = train(cfg)
    assert result["iteration"] == 1 and np.isfinite(result["last_losses"]["loss"])
    assert set(result["last_losses"]) >= {"loss_cls", "loss_box_reg", "loss_mask", "loss_semantic"}
    metrics = result["metrics"]
    assert metrics["segm"] is not None and metrics["flops"]["gflops"] > 0
    assert metrics["params"] == sum(p.numel() for p in build_model("yolact_tiny").parameters())
    model = load_model(tmp_path / "checkpoint_last.pt")
    assert type(model).__name__ == "YOLACT" and model.transform.max_size == 96


def test_whole_model_weights_round_trip_and_skip_other_class_counts(tmp_path):
    source = build_model("yolact_tiny", num_classes=2)
    path = tmp_path / "yolact_two_classes.pt"
    torch.save({"model": source.state_dict()}, path)
    same = build_model("yolact_tiny", num_classes=2, weights_path=path)
    assert all(torch.equal(v, source.state_dict()[k]) for k, v in same.state_dict().items())
    one = build_model("yolact_tiny", num_classes=1, weights_path=path)
    assert torch.equal(one.network.protonet.out.weight, source.network.protonet.out.weight)
    assert one.network.head.cls_out.weight.shape != source.network.head.cls_out.weight.shape


# ----------------------------------------------------------------------------- ONNX


def test_onnx_export_of_the_network_matches_pytorch(tmp_path):
    pytest.importorskip("onnxruntime", reason="onnxruntime is not installed (pip install pomona[deploy])")
    pytest.importorskip("onnx", reason="onnx is not installed (pip install pomona[deploy])")
    from pomona.models.export import export_onnx, load_onnx_runner
    from pomona.models.yolact.export import YOLACTRunner

    torch.manual_seed(0)
    model = build_model("yolact_tiny", min_size=128, max_size=160, test_cfg={"score_thr": 0.0}).eval()
    path = tmp_path / "yolact.onnx"
    meta = export_onnx(model, path, input_size=(128, 160))
    assert meta["family"] == "yolact" and meta["input_size"] == [128, 160]
    onnx_runner = load_onnx_runner(path)
    torch_runner = YOLACTRunner.from_model(model, (128, 160))
    image = torch.rand(3, 128, 160)  # at the export size: no resize, so the model itself must agree too
    (got,) = onnx_runner([image])
    (ref,) = torch_runner([image])
    for a, b in zip(onnx_runner.last_network_outputs, torch_runner.last_network_outputs):
        assert a.shape == b.shape
        np.testing.assert_allclose(a.numpy(), b.numpy(), atol=2e-4, rtol=1e-3)
    with torch.no_grad():
        (direct,) = model([image])
    for out in (got, direct):
        assert len(out["boxes"]) == len(ref["boxes"]) > 0
        np.testing.assert_allclose(out["boxes"].numpy(), ref["boxes"].numpy(), atol=1e-2)
        np.testing.assert_allclose(out["scores"].numpy(), ref["scores"].numpy(), atol=1e-4)
        assert (out["masks"] > 0.5).eq(ref["masks"] > 0.5).float().mean() > 0.999
    with pytest.raises(ModelError, match="multiple of 32"):
        export_onnx(model, tmp_path / "bad.onnx", input_size=(100, 160))


# ----------------------------------------------------------------------------- benchmark


def test_bench_times_yolact_as_a_peer_beside_yolo():
    from pomona.bench import DEFAULT_PEERS, BenchConfig
    from pomona.bench.common import _bench_frame
    from pomona.bench.peers import bench_peer, is_peer

    assert "yolact_r50_fpn" in DEFAULT_PEERS and "yolov8n-seg" in DEFAULT_PEERS
    assert is_peer("yolact_r50_fpn") and not is_peer("yolact")
    cfg = BenchConfig(size=(160, 128), repeats=1, warmup=0, detections=5)
    frame, _ = _bench_frame(cfg.size, 0)
    row = bench_peer("yolact_tiny", cfg, frame, localize_ms=1.0)
    assert row.family == "peer" and row.skipped is None
    assert set(row.stages_ms) == {"preprocess", "model", "postprocess", "localize"}
    assert all(v > 0 for v in row.stages_ms.values()) and row.stages_ms["model"] == min(row.forward_ms.values())
    assert row.detections == 5 and row.gflops > 0  # score threshold 0: the detection cap decides the work
    assert row.params == sum(p.numel() for p in build_model("yolact_tiny").parameters())
