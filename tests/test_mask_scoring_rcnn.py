"""Mask Scoring R-CNN: parameter count, the MaskIoU target and loss, test-time rescoring,
contract, overfitting, images without apples, the engine.

Learning tests use ``mask_scoring_rcnn_tiny`` (the same heads on the tiny trunk, 32-channel FPN,
128 px); the full ``mask_scoring_rcnn_r50_fpn`` is built for its parameter count only.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torchvision
from torchvision.models.detection.roi_heads import RoIHeads, project_masks_on_boxes

from pomona.errors import ModelError
from pomona.models import build_model, list_models
from pomona.models.mask_scoring_rcnn import MaskIoUHead, MaskScoringRoIHeads, mask_iou_targets

from test_rcnn import check_eval_contract, tiny_batch
from test_solov2_train import _disc_image, best_confident_ious, overfit

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _count(module):
    return sum(p.numel() for p in module.parameters())


def test_mask_scoring_rcnn_r50_fpn_has_the_papers_parameter_count():
    model = build_model("mask_scoring_rcnn_r50_fpn")
    mask_rcnn = torchvision.models.detection.maskrcnn_resnet50_fpn(weights=None, weights_backbone=None, num_classes=2)
    # MaskIoU head by hand: 4 convs (257 -> 256, then 256 -> 256), fc 256*7*7 -> 1024 -> 1024 -> 1 class
    convs = (257 * 256 * 9 + 256) + 3 * (256 * 256 * 9 + 256)
    fcs = (256 * 7 * 7 * 1024 + 1024) + (1024 * 1024 + 1024) + (1024 * 1 + 1)
    assert _count(model.roi_heads.mask_iou_head) == convs + fcs == 16_259_329
    total = _count(model)
    assert total == _count(mask_rcnn) + convs + fcs == 60_234_844
    assert abs(total / 60.23e6 - 1) < 0.005  # the segmentation paper's Table 2: 60.23M
    assert isinstance(model.roi_heads, MaskScoringRoIHeads) and isinstance(model.roi_heads, RoIHeads)
    assert model.transform.min_size == (800,) and model.transform.max_size == 1333


def test_registered_and_bad_arguments_fail_clearly():
    assert {"mask_scoring_rcnn_r50_fpn", "mask_scoring_rcnn_tiny"} <= set(list_models())
    with pytest.raises(ModelError, match="num_classes"):
        build_model("mask_scoring_rcnn_tiny", num_classes=0)
    model = build_model("mask_scoring_rcnn_tiny").train()
    image, target = _disc_image([(40, 40, 15)], seed=0)
    with pytest.raises(ModelError, match="masks"):
        model([image], [{"boxes": target["boxes"], "labels": target["labels"]}])


# ----------------------------------------------------------------------------- the MaskIoU target and head


def _iou_numpy(pred, truth):
    pred, truth = pred.astype(bool), truth.astype(bool)
    union = np.logical_or(pred, truth).sum()
    return 0.0 if union == 0 else np.logical_and(pred, truth).sum() / union


def test_mask_iou_target_equals_an_independent_iou():
    rng = np.random.default_rng(0)
    probs = rng.uniform(0, 1, (7, 28, 28)).astype(np.float32)
    gt = (rng.uniform(0, 1, (7, 28, 28)) > 0.6).astype(np.float32) * rng.uniform(0.4, 1.0, (7, 1, 1)).astype(np.float32)
    probs[5] = 0.1  # nothing predicted
    gt[6] = 0.0  # no ground truth in the RoI
    probs[6] = 0.9
    got = mask_iou_targets(torch.from_numpy(probs), torch.from_numpy(gt)).numpy()
    expected = [_iou_numpy(p > 0.5, g >= 0.5) for p, g in zip(probs, gt)]
    np.testing.assert_allclose(got, expected, rtol=1e-6)
    assert got[6] == 0.0 and 0.0 < got[0] < 1.0
    same = torch.from_numpy(gt[:1])
    assert float(mask_iou_targets(same * 0 + (same >= 0.5).float(), same)) == 1.0  # a perfect mask scores 1


def test_mask_iou_head_reads_features_and_pooled_mask():
    head = MaskIoUHead(in_channels=8, num_classes=3, conv_channels=8, fc_channels=16, roi_size=14)
    assert head.convs[0].in_channels == 9 and head.convs[-2].stride == (2, 2)
    out = head(torch.randn(5, 8, 14, 14), torch.rand(5, 28, 28))
    assert out.shape == (5, 3)
    assert head(torch.randn(0, 8, 14, 14), torch.rand(0, 28, 28)).shape == (0, 3)


def test_mask_iou_loss_is_half_the_mse_against_the_true_iou():
    torch.manual_seed(0)
    heads = build_model("mask_scoring_rcnn_tiny").roi_heads
    gt_masks = [torch.zeros(2, 64, 64, dtype=torch.uint8)]
    gt_masks[0][0, 10:40, 10:30] = 1
    gt_masks[0][1, 30:60, 35:60] = 1
    proposals = [torch.tensor([[8.0, 8, 34, 44], [30, 28, 62, 62], [12, 12, 28, 38]])]
    matched = [torch.tensor([0, 1, 0])]
    labels = [torch.tensor([1, 1])]
    mask_features = torch.randn(3, 32, 14, 14)
    mask_logits = torch.randn(3, 2, 28, 28)
    loss = heads._mask_iou_loss(mask_features, mask_logits, proposals, gt_masks, labels, matched)
    probs = mask_logits[:, 1].sigmoid()
    crops = project_masks_on_boxes(gt_masks[0], proposals[0], matched[0], 28)
    target = torch.tensor([_iou_numpy(p.numpy() > 0.5, c.numpy() >= 0.5) for p, c in zip(probs, crops)])
    predicted = heads.mask_iou_head(mask_features, probs)[:, 0]
    assert (target > 0).all()
    assert torch.allclose(loss, 0.5 * ((predicted - target.float()) ** 2).mean(), atol=1e-6)


def test_test_time_score_is_class_score_times_predicted_mask_iou():
    torch.manual_seed(0)
    model = build_model("mask_scoring_rcnn_tiny", box_score_thresh=0.0).eval()
    images, _ = tiny_batch()
    heads = model.roi_heads
    plain = RoIHeads(heads.box_roi_pool, heads.box_head, heads.box_predictor, 0.5, 0.5, 512, 0.25, None,
                     heads.score_thresh, heads.nms_thresh, heads.detections_per_img, mask_roi_pool=heads.mask_roi_pool,
                     mask_head=heads.mask_head, mask_predictor=heads.mask_predictor).eval()
    with torch.no_grad():
        image_list, _ = model.transform(images)
        features = model.backbone(image_list.tensors)
        proposals, _ = model.rpn(image_list, features)
        scored, _ = heads(features, proposals, image_list.image_sizes)
        reference, _ = plain(features, proposals, image_list.image_sizes)  # torchvision's Mask R-CNN heads
    with torch.no_grad():
        feats = heads.mask_roi_pool(features, [r["boxes"] for r in reference], image_list.image_sizes)
        ious = heads.mask_iou_head(feats, torch.cat([r["masks"][:, 0] for r in reference]))[:, 0].clamp(0, 1)
    for got, ref, iou in zip(scored, reference, ious.split([len(r["boxes"]) for r in reference])):
        assert len(got["boxes"]) == len(ref["boxes"]) > 0
        expected = ref["scores"] * iou
        order = torch.argsort(expected, descending=True)
        assert torch.allclose(got["scores"], expected[order], atol=1e-6)
        assert torch.allclose(got["boxes"], ref["boxes"][order])
        assert torch.allclose(got["masks"], ref["masks"][order])
        assert (got["scores"] <= ref["scores"][order] + 1e-6).all()  # a predicted IoU never raises a score


# ----------------------------------------------------------------------------- contract and learning


def test_trains_one_step_and_follows_the_eval_contract():
    torch.manual_seed(0)
    model = build_model("mask_scoring_rcnn_tiny", box_score_thresh=0.0)
    images, targets = tiny_batch()
    model.train()
    losses = model(images, targets)
    assert set(losses) == {"loss_classifier", "loss_box_reg", "loss_mask", "loss_mask_iou", "loss_objectness",
                           "loss_rpn_box_reg"}
    sum(losses.values()).backward()
    assert model.roi_heads.mask_iou_head.fc_out.weight.grad.abs().sum() > 0
    outputs = check_eval_contract(model, images, with_masks=True)
    assert all(len(o["boxes"]) > 0 for o in outputs)
    assert all((o["scores"][:-1] >= o["scores"][1:]).all() for o in outputs)


def test_overfitting_two_scenes_reaches_mask_iou_above_0_7():
    torch.manual_seed(0)
    model = build_model("mask_scoring_rcnn_tiny")
    images, targets = zip(_disc_image([(45, 50, 20)], seed=1), _disc_image([(80, 75, 26), (30, 30, 14)], seed=2))
    overfit(model, images, targets, 45, 3e-3)
    for iou in best_confident_ious(model, images, targets):
        assert (iou > 0.7).all(), iou  # every disc found by a confident mask


def test_images_without_apples_train_and_predict(blank_scene):
    blank, empty = blank_scene
    model = build_model("mask_scoring_rcnn_tiny")
    model.train()
    losses = model([blank], [empty])
    assert float(losses["loss_mask"]) == float(losses["loss_mask_iou"]) == 0.0
    sum(losses.values()).backward()
    image, target = _disc_image([(45, 50, 20)], seed=1)
    losses = model([blank, image], [empty, target])
    assert all(torch.isfinite(v) for v in losses.values())
    check_eval_contract(model, [blank], with_masks=True)
    model.roi_heads.score_thresh = 1.0  # nothing passes: the empty result keeps its shapes
    model.eval()
    with torch.no_grad():
        (none,) = model([blank])
    assert none["boxes"].shape == (0, 4) and none["masks"].shape == (0, 1, 96, 120)


def test_trains_and_evaluates_through_the_engine(tmp_path, tiny_detector_run):
    from pomona.engine.checkpoint import load_model
    from pomona.engine.train import train

    cfg = tiny_detector_run("mask_scoring_rcnn_tiny", "eval.flops=false")
    result = train(cfg)
    assert result["iteration"] == 1 and "loss_mask_iou" in result["last_losses"]
    assert result["metrics"]["segm"] is not None
    model = load_model(tmp_path / "checkpoint_last.pt")
    assert isinstance(model.roi_heads, MaskScoringRoIHeads) and model.transform.max_size == 96


def test_whole_model_weights_round_trip_and_skip_other_class_counts(tmp_path):
    source = build_model("mask_scoring_rcnn_tiny", num_classes=2)
    path = tmp_path / "ms_two_classes.pt"
    torch.save(source.state_dict(), path)
    one = build_model("mask_scoring_rcnn_tiny", num_classes=1, weights_path=path)
    head = one.roi_heads.mask_iou_head
    assert torch.equal(head.convs[0].weight, source.roi_heads.mask_iou_head.convs[0].weight)
    assert head.fc_out.weight.shape == (1, 128) != source.roi_heads.mask_iou_head.fc_out.weight.shape
