"""A tiny, deterministic instance segmenter following the model contract, and a tiny dataset.

Used by the engine tests (also imported by torchrun subprocesses through the config's ``imports``):
no BatchNorm, no random sampling, and a loss that is a mean over images, so that DDP with 2
processes x batch b must give the same weights as 1 process x batch 2b.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from pomona.data.sample import AnnotatedDataset, Instances, Sample
from pomona.models import register_model
from pomona.models.registry import _BUILDERS


class TinySegmenter(nn.Module):
    """Per-pixel foreground logits -> connected components as instances."""

    def __init__(self, num_classes: int = 1, width: int = 8, dropout: float = 0.0):
        super().__init__()
        self.num_classes = num_classes
        # Dropout draws from torch's global RNG: a resume test with it checks RNG restoration.
        self.body = nn.Sequential(
            nn.Conv2d(3, width, 3, padding=1), nn.GroupNorm(2, width), nn.ReLU(), nn.Dropout2d(dropout),
            nn.Conv2d(width, width, 3, padding=1), nn.GroupNorm(2, width), nn.ReLU(),
            nn.Conv2d(width, 1, 1),
        )

    def forward(self, images, targets=None):
        logits = [self.body(im[None])[0, 0] for im in images]
        if self.training:
            losses = []
            for logit, target in zip(logits, targets):
                fg = target["masks"].amax(0).float() if len(target["masks"]) else torch.zeros_like(logit)
                losses.append(F.binary_cross_entropy_with_logits(logit, fg))
            return {"loss_mask": torch.stack(losses).mean()}
        return [self._instances(torch.sigmoid(logit)) for logit in logits]

    @staticmethod
    def _instances(prob: torch.Tensor):
        binary = (prob > 0.5).cpu().numpy().astype(np.uint8)
        count, labels = cv2.connectedComponents(binary, connectivity=4)
        masks, boxes, scores = [], [], []
        for c in range(1, count):
            m = labels == c
            ys, xs = np.nonzero(m)
            masks.append(torch.from_numpy(m))
            boxes.append([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
            scores.append(float(prob.detach()[torch.from_numpy(m)].mean()))
        h, w = prob.shape
        if not masks:
            return {"boxes": torch.zeros((0, 4)), "labels": torch.zeros((0,), dtype=torch.int64),
                    "scores": torch.zeros((0,)), "masks": torch.zeros((0, 1, h, w))}
        mask_t = torch.stack(masks).float()[:, None] * prob[None, None]
        return {"boxes": torch.tensor(boxes, dtype=torch.float32), "labels": torch.ones(len(masks), dtype=torch.int64),
                "scores": torch.tensor(scores, dtype=torch.float32), "masks": mask_t.clamp_min(0.0)}


if "test_tiny_segmenter" not in _BUILDERS:
    @register_model("test_tiny_segmenter")
    def build_tiny_segmenter(*, num_classes: int = 1, width: int = 8, dropout: float = 0.0) -> TinySegmenter:
        return TinySegmenter(num_classes=num_classes, width=width, dropout=dropout)


if "test_tiny_maskrcnn" not in _BUILDERS:
    @register_model("test_tiny_maskrcnn")
    def build_tiny_maskrcnn(*, num_classes: int = 1, min_size: int = 96, max_size: int = 128):
        """torchvision Mask R-CNN on a ResNet-18 FPN with frozen BatchNorm, small inputs, no weights."""
        from torchvision.models.detection import MaskRCNN
        from torchvision.models.detection.backbone_utils import resnet_fpn_backbone
        from torchvision.ops import FrozenBatchNorm2d

        backbone = resnet_fpn_backbone(backbone_name="resnet18", weights=None, norm_layer=FrozenBatchNorm2d,
                                       trainable_layers=5)
        return MaskRCNN(backbone, num_classes=num_classes + 1, min_size=min_size, max_size=max_size,
                        rpn_batch_size_per_image=64, box_batch_size_per_image=32,
                        rpn_pre_nms_top_n_train=200, rpn_post_nms_top_n_train=100,
                        rpn_pre_nms_top_n_test=100, rpn_post_nms_top_n_test=50, box_detections_per_img=20)


def tiny_circles(num_images: int = 8, height: int = 48, width: int = 64, seed: int = 0,
                 max_objects: int = 3) -> AnnotatedDataset:
    """Red discs on a green-brown background: a dataset with masks, decoded lazily like the readers."""
    rng = np.random.default_rng(seed)
    records = []
    for i in range(num_images):
        n = int(rng.integers(0, max_objects + 1))
        discs = [(float(rng.uniform(8, width - 8)), float(rng.uniform(8, height - 8)), float(rng.uniform(4, 9)))
                 for _ in range(n)]
        records.append({"image_id": i + 1, "file_name": f"{i:03d}.png", "width": width, "height": height,
                        "discs": discs, "noise_seed": int(rng.integers(1 << 30)),
                        "boxes": np.zeros((0, 4), np.float32), "labels": np.zeros(0, np.int64)})

    def load(record) -> Sample:
        h, w = record["height"], record["width"]
        noise = np.random.default_rng(record["noise_seed"]).integers(0, 40, (h, w, 3))
        image = (np.array([60, 110, 40]) + noise).astype(np.uint8)
        masks = []
        for cx, cy, r in record["discs"]:
            m = np.zeros((h, w), np.uint8)
            cv2.circle(m, (int(round(cx)), int(round(cy))), int(round(r)), 1, -1)
            masks.append(m.astype(bool))
            image[masks[-1]] = (200, 30, 30)
        masks_arr = np.array(masks, bool).reshape(-1, h, w)
        from pomona.ops.masks import masks_to_boxes

        inst = Instances(masks_to_boxes(masks_arr), np.zeros(len(masks), np.int64), masks_arr)
        return Sample(image=image, instances=inst, image_id=record["image_id"], file_name=record["file_name"])

    return AnnotatedDataset(["apple"], records, load, source="tiny_circles", has_masks=True)


def test_tiny_segmenter_follows_the_contract():
    torch.manual_seed(0)
    model = build_tiny_segmenter_for_test()
    sample = tiny_circles(1, seed=3)[0]
    image = torch.from_numpy(sample.image).permute(2, 0, 1).float() / 255
    target = {"masks": torch.from_numpy(sample.instances.masks.astype(np.uint8))}
    model.train()
    losses = model([image], [target])
    assert set(losses) == {"loss_mask"} and losses["loss_mask"].ndim == 0
    model.eval()
    (out,) = model([image])
    assert out["masks"].shape[1:] == (1, sample.height, sample.width)
    assert out["boxes"].shape == (len(out["scores"]), 4) and out["labels"].dtype == torch.int64


def build_tiny_segmenter_for_test():
    from pomona.models import build_model

    return build_model("test_tiny_segmenter", num_classes=1)
