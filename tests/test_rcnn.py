"""R-CNN baselines: architecture, parameter counts, a few training steps, eval contract, weights."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest
import torch
import torchvision

from pomona.errors import CheckpointError, ModelError
from pomona.models import build_model, list_models
from pomona.models.rcnn import SingleMapRoIPool
from pomona.models.zfnet import WithinChannelLRN, ZFNetFeatures

RCNN_MODELS = ("faster_rcnn_zf", "faster_rcnn_vgg16", "faster_rcnn_r50_fpn", "mask_rcnn_r50_fpn")
SMALL = dict(min_size=128, max_size=160)
# Fewer proposals and sampled RoIs keep the R50 steps cheap on a shared 2-core machine.
LIGHT_HEADS = dict(rpn_post_nms_top_n_train=256, box_batch_size_per_image=64)


@pytest.fixture(autouse=True)
def _few_threads():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)  # the test machine is shared; one thread wastes no cycles spinning
    yield
    torch.set_num_threads(previous)


def count_params(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def disc_scene(height: int, width: int, centres_radii, seed: int):
    """A leafy-noise image with red discs ("apples"); returns image [3,H,W] in 0..1 and targets."""
    rng = np.random.default_rng(seed)
    image = np.empty((height, width, 3), np.uint8)
    image[..., 0] = rng.integers(20, 70, (height, width))
    image[..., 1] = rng.integers(80, 150, (height, width))
    image[..., 2] = rng.integers(20, 70, (height, width))
    masks = np.zeros((len(centres_radii), height, width), np.uint8)
    for index, (cx, cy, r) in enumerate(centres_radii):
        cv2.circle(image, (cx, cy), r, (200, 30, 30), thickness=-1)
        cv2.circle(masks[index], (cx, cy), r, 1, thickness=-1)
    boxes = []
    for mask in masks:
        ys, xs = np.nonzero(mask)
        boxes.append([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
    target = {
        "boxes": torch.tensor(boxes, dtype=torch.float32),
        "labels": torch.ones(len(boxes), dtype=torch.int64),
        "masks": torch.from_numpy(masks),
    }
    return torch.from_numpy(image).permute(2, 0, 1).float() / 255.0, target


def tiny_batch():
    """Two small images of different, non-multiple-of-32 sizes with 2 and 3 discs."""
    first = disc_scene(120, 150, [(40, 50, 18), (110, 70, 22)], seed=0)
    second = disc_scene(128, 140, [(30, 30, 15), (90, 40, 20), (70, 100, 16)], seed=1)
    return [first[0], second[0]], [first[1], second[1]]


def train_steps(model, images, targets, steps: int, lr: float, momentum: float = 0.9):
    model.train()
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.SGD(params, lr=lr, momentum=momentum, weight_decay=1e-4)
    totals = []
    for _ in range(steps):
        losses = model(images, targets)
        total = sum(losses.values())
        assert all(torch.isfinite(v) for v in losses.values()), losses
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        totals.append(float(total.detach()))
    return totals, losses


def check_eval_contract(model, images, with_masks: bool):
    model.eval()
    with torch.no_grad():
        outputs = model(images)
    assert len(outputs) == len(images)
    for image, out in zip(images, outputs):
        height, width = image.shape[-2:]
        expected = {"boxes", "labels", "scores"} | ({"masks"} if with_masks else set())
        assert set(out) == expected
        n = out["boxes"].shape[0]
        assert out["boxes"].dtype == torch.float32 and out["boxes"].shape == (n, 4)
        assert out["labels"].dtype == torch.int64 and out["labels"].shape == (n,)
        assert out["scores"].dtype == torch.float32 and out["scores"].shape == (n,)
        if n:
            # Boxes come back in original-image pixels, not in the resized (128..160 px) frame.
            boxes = out["boxes"]
            assert (boxes[:, 0] >= 0).all() and (boxes[:, 2] <= width).all()
            assert (boxes[:, 1] >= 0).all() and (boxes[:, 3] <= height).all()
            assert (boxes[:, 2] >= boxes[:, 0]).all() and (boxes[:, 3] >= boxes[:, 1]).all()
            assert set(out["labels"].tolist()) <= {1}
            assert ((out["scores"] >= 0) & (out["scores"] <= 1)).all()
        if with_masks:
            masks = out["masks"]
            assert masks.dtype == torch.float32 and masks.shape == (n, 1, height, width)
            assert ((masks >= 0) & (masks <= 1)).all()
    return outputs


# ----------------------------------------------------------------------------- registry, errors


def test_all_rcnn_models_are_registered():
    assert set(RCNN_MODELS) <= set(list_models())


@pytest.mark.parametrize("bad", [0, -1, 1.5, True])
def test_num_classes_must_count_object_classes(bad):
    with pytest.raises(ModelError, match="num_classes"):
        build_model("faster_rcnn_r50_fpn", num_classes=bad)


def test_unknown_roi_op_is_a_model_error():
    with pytest.raises(ModelError, match="roi_op"):
        build_model("faster_rcnn_zf", roi_op="bilinear", **SMALL)


# ----------------------------------------------------------------------------- ZFNet parts


def test_within_channel_lrn_matches_caffe_formula():
    torch.manual_seed(0)
    x = torch.randn(1, 2, 5, 6) * 30  # large values so the normalisation is visible
    alpha, beta, size = 5e-5, 0.75, 3
    got = WithinChannelLRN(size, alpha, beta)(x)
    xn = x.numpy().astype(np.float64)
    expected = np.empty_like(xn)
    for c in range(2):
        padded = np.pad(xn[0, c] ** 2, 1)
        for i in range(5):
            for j in range(6):
                window_sum = padded[i : i + 3, j : j + 3].sum()
                expected[0, c, i, j] = xn[0, c, i, j] / (1 + alpha / size**2 * window_sum) ** beta
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-5)
    assert not np.allclose(expected, xn, rtol=1e-3)  # the layer did something


def test_zfnet_trunk_is_stride_16_with_256_channels():
    trunk = ZFNetFeatures()
    with torch.no_grad():
        out = trunk(torch.zeros(1, 3, 224, 320))
    assert out.shape == (1, 256, 14, 20)
    assert (trunk.out_channels, trunk.stride) == (256, 16)
    assert sum(isinstance(m, torch.nn.Conv2d) for m in trunk.modules()) == 5


def test_roi_pool_accepts_bf16_features_under_autocast():
    pool = SingleMapRoIPool("c4", output_size=6, spatial_scale=1 / 16)
    features = torch.randn(1, 8, 10, 12).to(torch.bfloat16)
    boxes = [torch.tensor([[0.0, 0.0, 100.0, 80.0], [40.0, 30.0, 180.0, 150.0]])]
    got = pool({"c4": features}, boxes, [(160, 192)])
    expected = torchvision.ops.roi_pool(features.float(), boxes, (6, 6), 1 / 16)
    assert got.dtype == torch.float32 and torch.equal(got, expected)


# ----------------------------------------------------------------------------- parameter counts


def _conv(cin, cout, k):
    return cin * cout * k * k + cout


def _linear(fin, fout):
    return fin * fout + fout


def _expected_single_map_detector(conv_layers, channels, roi, anchors=9, classes=2):
    """py-faster-rcnn's layers counted by hand (torchvision RPN: one objectness logit per anchor)."""
    trunk = sum(_conv(*layer) for layer in conv_layers)
    rpn = _conv(channels, channels, 3) + _conv(channels, anchors, 1) + _conv(channels, 4 * anchors, 1)
    head = _linear(channels * roi * roi, 4096) + _linear(4096, 4096)
    predictor = _linear(4096, classes) + _linear(4096, 4 * classes)
    return trunk + rpn + head + predictor


ZF_CONVS = [(3, 96, 7), (96, 256, 5), (256, 384, 3), (384, 384, 3), (384, 256, 3)]
VGG16_CONVS = [
    (3, 64, 3), (64, 64, 3), (64, 128, 3), (128, 128, 3), (128, 256, 3), (256, 256, 3), (256, 256, 3),
    (256, 512, 3), (512, 512, 3), (512, 512, 3), (512, 512, 3), (512, 512, 3), (512, 512, 3),
]


@pytest.fixture(scope="module")
def zf_model():
    return build_model("faster_rcnn_zf", box_batch_size_per_image=32, **SMALL)


@pytest.fixture(scope="module")
def vgg_model():
    return build_model("faster_rcnn_vgg16", **SMALL)


def test_zf_parameter_count_and_layout(zf_model):
    expected = _expected_single_map_detector(ZF_CONVS, 256, roi=6)
    assert count_params(zf_model) == expected == 58_903_223
    assert zf_model.rpn.anchor_generator.num_anchors_per_location() == [9]
    assert isinstance(zf_model.roi_heads.box_roi_pool, SingleMapRoIPool)
    with torch.no_grad():
        features = {"c4": torch.zeros(1, 256, 8, 8)}
        pooled = zf_model.roi_heads.box_roi_pool(features, [torch.tensor([[0.0, 0, 64, 64]])], [(128, 128)])
    assert pooled.shape == (1, 256, 6, 6)
    assert zf_model.backbone.output_shape() == {"c4": (256, 16)}
    # About the 225 MB of trained ZF weights the detection paper reports (float32).
    assert round(count_params(zf_model) * 4 / 2**20) == 225


def test_vgg16_parameter_count_and_layout(vgg_model):
    expected = _expected_single_map_detector(VGG16_CONVS, 512, roi=7)
    assert count_params(vgg_model) == expected
    assert sum(isinstance(m, torch.nn.Conv2d) for m in vgg_model.backbone.body.modules()) == 13
    assert not any(isinstance(m, torch.nn.MaxPool2d) for m in list(vgg_model.backbone.body)[-3:])
    assert vgg_model.rpn.anchor_generator.num_anchors_per_location() == [9]
    with torch.no_grad():
        feats = vgg_model.backbone(torch.zeros(1, 3, 64, 96))
    assert feats["c4"].shape == (1, 512, 4, 6)


def test_mask_rcnn_r50_fpn_has_the_papers_parameter_count():
    model = build_model("mask_rcnn_r50_fpn")
    # Segmentation paper, Table 2: Mask R-CNN 43.97M; torchvision's with background + apple: 43.976M.
    assert round(count_params(model) / 1e6, 3) == 43.976
    reference = torchvision.models.detection.maskrcnn_resnet50_fpn(weights=None, weights_backbone=None, num_classes=2)
    assert count_params(model) == count_params(reference)
    assert model.transform.min_size == (800,) and model.transform.max_size == 1333


def test_faster_rcnn_r50_fpn_matches_torchvision_builder():
    model = build_model("faster_rcnn_r50_fpn", num_classes=3)
    reference = torchvision.models.detection.fasterrcnn_resnet50_fpn(weights=None, weights_backbone=None, num_classes=4)
    assert count_params(model) == count_params(reference)
    assert model.roi_heads.box_predictor.cls_score.out_features == 4


# ----------------------------------------------------------------------------- train + eval


def test_zf_trains_on_discs_and_loss_decreases(zf_model):
    torch.manual_seed(0)
    images, targets = tiny_batch()
    totals, losses = train_steps(zf_model, images, targets, steps=5, lr=0.002)
    assert set(losses) == {"loss_classifier", "loss_box_reg", "loss_objectness", "loss_rpn_box_reg"}
    assert min(totals[-2:]) < totals[0]
    check_eval_contract(zf_model, images, with_masks=False)


def test_vgg16_trains_and_evaluates(vgg_model):
    torch.manual_seed(0)
    images, targets = tiny_batch()
    totals, _ = train_steps(vgg_model, images, targets, steps=1, lr=0.001)
    assert all(np.isfinite(totals))
    check_eval_contract(vgg_model, images, with_masks=False)


def test_zf_with_roi_align_runs():
    model = build_model("faster_rcnn_zf", roi_op="align", **SMALL)
    images, targets = tiny_batch()
    train_steps(model, images, targets, steps=1, lr=0.001)
    check_eval_contract(model, images, with_masks=False)


def test_faster_rcnn_r50_fpn_trains_and_evaluates():
    torch.manual_seed(0)
    model = build_model("faster_rcnn_r50_fpn", **SMALL, **LIGHT_HEADS)
    images, targets = tiny_batch()
    totals, _ = train_steps(model, images, targets, steps=1, lr=0.001, momentum=0.0)
    assert all(np.isfinite(totals))
    check_eval_contract(model, images, with_masks=False)


def test_mask_rcnn_trains_and_returns_masks_at_image_size():
    torch.manual_seed(0)
    model = build_model("mask_rcnn_r50_fpn", box_score_thresh=0.0, **SMALL, **LIGHT_HEADS)
    images, targets = tiny_batch()
    totals, losses = train_steps(model, images, targets, steps=1, lr=0.001, momentum=0.0)
    assert "loss_mask" in losses and all(np.isfinite(totals))
    outputs = check_eval_contract(model, images, with_masks=True)
    assert outputs[0]["masks"].shape[0] > 0  # score threshold 0: the mask branch really ran


def test_images_without_apples_train():
    model = build_model("faster_rcnn_zf", **SMALL)
    image = torch.rand(3, 100, 130)
    empty = {"boxes": torch.zeros(0, 4), "labels": torch.zeros(0, dtype=torch.int64)}
    train_steps(model, [image], [empty], steps=1, lr=0.001)


# ----------------------------------------------------------------------------- weights


def test_detector_weights_round_trip_and_class_change(tmp_path, caplog):
    source = build_model("faster_rcnn_zf", num_classes=2, **SMALL)
    path = tmp_path / "zf_two_classes.pt"
    torch.save({"model": source.state_dict(), "epoch": 3}, path)
    with caplog.at_level(logging.INFO, logger="pomona.models"):
        loaded = build_model("faster_rcnn_zf", num_classes=1, weights_path=path, **SMALL)
    saved = source.state_dict()
    for key, value in loaded.state_dict().items():
        if key.startswith("roi_heads.box_predictor."):
            assert value.shape != saved[key].shape  # 2 vs 3 classes: kept random, not loaded
        else:
            assert torch.equal(value, saved[key]), key
    assert "skipped" in caplog.text


def test_weights_that_do_not_fit_name_the_file(tmp_path):
    # The usual mistake: a backbone file passed as whole-detector weights.
    wrong = tmp_path / "zf_trunk_only.pt"
    torch.save(ZFNetFeatures().state_dict(), wrong)
    with pytest.raises(CheckpointError, match="zf_trunk_only.pt") as info:
        build_model("faster_rcnn_zf", weights_path=wrong, **SMALL)
    assert "missing" in str(info.value)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="garbage.pt"):
        build_model("mask_rcnn_r50_fpn", weights_path=garbage)
    with pytest.raises(CheckpointError, match="absent.pt"):
        build_model("faster_rcnn_vgg16", backbone_weights_path=tmp_path / "absent.pt")


def test_resnet50_backbone_weights_load_with_frozen_batchnorm(tmp_path):
    classifier = torchvision.models.resnet50(weights=None)
    path = tmp_path / "resnet50_imagenet.pth"
    torch.save(classifier.state_dict(), path)
    model = build_model("mask_rcnn_r50_fpn", backbone_weights_path=path, **SMALL)
    body = model.backbone.body
    assert torch.equal(body.conv1.weight, classifier.conv1.weight)
    assert torch.equal(body.layer4[2].conv3.weight, classifier.layer4[2].conv3.weight)
    assert torch.equal(body.layer3[0].bn1.running_var, classifier.layer3[0].bn1.running_var)
    assert isinstance(body.bn1, torchvision.ops.misc.FrozenBatchNorm2d)
    # torchvision's fine-tuning default: stem and layer1 frozen, layer2..4 train.
    assert not body.layer1[0].conv1.weight.requires_grad and body.layer2[0].conv1.weight.requires_grad


def test_vgg16_backbone_weights_fill_trunk_and_fc_head(tmp_path, vgg_model):
    # A state dict in torchvision's vgg16 layout (checked on the meta device: nothing allocated),
    # filled with the fixture model's tensors; a fresh random model must come out equal to them.
    with torch.device("meta"):
        layout = torchvision.models.vgg16(weights=None).state_dict()
    trunk = {f"features.{k}": v for k, v in vgg_model.backbone.body.state_dict().items()}
    head = vgg_model.roi_heads.box_head
    fc = {"classifier.0.weight": head.fc6.weight, "classifier.0.bias": head.fc6.bias,
          "classifier.3.weight": head.fc7.weight, "classifier.3.bias": head.fc7.bias}
    state = {k: v.detach().clone() for k, v in {**trunk, **fc}.items()}
    assert set(state) == set(layout) - {"classifier.6.weight", "classifier.6.bias"}
    assert all(state[k].shape == layout[k].shape for k in state)
    path = tmp_path / "vgg16_imagenet.pth"
    torch.save(state, path)
    model = build_model("faster_rcnn_vgg16", backbone_weights_path=path, **SMALL)
    assert torch.equal(model.backbone.body[0].weight, state["features.0.weight"])
    assert torch.equal(model.backbone.body[28].weight, state["features.28.weight"])  # conv5_3
    assert torch.equal(model.roi_heads.box_head.fc6.weight, state["classifier.0.weight"])
    assert torch.equal(model.roi_heads.box_head.fc7.bias, state["classifier.3.bias"])
