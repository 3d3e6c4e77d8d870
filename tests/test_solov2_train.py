"""SOLOv2 learns: the loss falls and the masks reach IoU > 0.8 when overfitting two disc images.

Uses the tiny test model (``solov2_tiny``, ~0.4M params, 128 px) with Att-Blocks in both branches;
about 30 s on 2 idle cores (1-2 min when the machine is shared).
"""

from __future__ import annotations

import torch

from pomona.models import build_model


def _disc_image(discs, size=128, seed=0):
    """A dark noisy image with bright discs ``(cy, cx, r)`` and their targets (labels 1-based)."""
    gen = torch.Generator().manual_seed(seed)
    ys, xs = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    image = torch.full((3, size, size), 0.2) + 0.1 * torch.rand(3, size, size, generator=gen)
    masks, boxes = [], []
    for cy, cx, r in discs:
        mask = (ys - cy) ** 2 + (xs - cx) ** 2 <= r * r
        image[0][mask], image[1][mask] = 0.9, 0.15
        rows, cols = mask.nonzero(as_tuple=True)
        boxes.append([cols.min(), rows.min(), cols.max() + 1, rows.max() + 1])
        masks.append(mask.to(torch.uint8))
    target = {"boxes": torch.tensor(boxes, dtype=torch.float32), "labels": torch.ones(len(discs), dtype=torch.int64),
              "masks": torch.stack(masks)}
    return image, target


def _mask_iou(pred: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """IoU matrix [P, T] of bool masks."""
    inter = (pred[:, None] & truth[None]).flatten(2).sum(-1).float()
    union = (pred[:, None] | truth[None]).flatten(2).sum(-1).float()
    return inter / union.clamp(min=1)


def overfit(model, images, targets, iterations: int, lr: float):
    """Adam on ``images`` for ``iterations`` steps in train mode, every loss finite; the loss history."""
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    model.train()
    history = []
    for _ in range(iterations):
        losses = model(list(images), list(targets))
        total = sum(losses.values())
        assert torch.isfinite(total)
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        history.append({k: v.item() for k, v in losses.items()})
    return history


def best_confident_ious(model, images, targets, score: float = 0.3):
    """In eval mode, per image: each truth mask's best IoU with a confident (score > ``score``) mask."""
    model.eval()
    with torch.no_grad():
        outputs = model(list(images))
    best = []
    for out, target in zip(outputs, targets):
        confident = out["scores"] > score
        assert confident.any(), out["scores"]
        best.append(_mask_iou(out["masks"][confident, 0] > 0.5, target["masks"].bool()).max(0).values)
    return best


def test_overfitting_two_images_reaches_iou_above_0_8():
    torch.manual_seed(0)
    torch.set_num_threads(2)
    model = build_model("solov2_tiny", attention="both")
    images, targets = zip(_disc_image([(45, 50, 20)], seed=1), _disc_image([(80, 75, 26)], seed=2))
    history = overfit(model, images, targets, 50, 5e-3)
    assert history[-1]["loss_ins"] < 0.3 * history[0]["loss_ins"]
    assert history[-1]["loss_cate"] < 0.3 * history[0]["loss_cate"]
    for iou in best_confident_ious(model, images, targets):
        assert (iou > 0.8).all(), iou  # every disc found by a confident mask
