"""Matrix NMS: empty input, one mask, duplicates decayed, disjoint kept, against a naive loop."""

from __future__ import annotations

import math

import pytest
import torch

from pomona.ops.matrix_nms import matrix_nms


def _square(y0, x0, size, shape=(32, 32)):
    mask = torch.zeros(shape, dtype=torch.bool)
    mask[y0 : y0 + size, x0 : x0 + size] = True
    return mask


def _naive_decay(masks, labels, scores, kernel, sigma):
    """Decay factors by the definition, one pair at a time (masks already sorted by score)."""
    n = len(masks)
    flat = masks.flatten(1).float()

    def iou(i, j):
        inter = (flat[i] * flat[j]).sum()
        union = flat[i].sum() + flat[j].sum() - inter
        return float(inter / union) if union > 0 else 0.0

    def f(x):
        return math.exp(-sigma * x * x) if kernel == "gaussian" else 1 - x

    comp = [max([iou(k, i) for k in range(i) if labels[k] == labels[i]], default=0.0) for i in range(n)]
    decay = []
    for j in range(n):
        terms = [f(iou(i, j)) / f(comp[i]) for i in range(j) if labels[i] == labels[j]]
        decay.append(min(terms + [1.0]))
    return torch.tensor(decay)


def test_empty_input_returns_empty_outputs_with_mask_shape():
    scores, labels, masks, keep = matrix_nms(
        torch.zeros(0, 7, 9, dtype=torch.bool), torch.zeros(0, dtype=torch.int64), torch.zeros(0)
    )
    assert scores.shape == (0,) and labels.shape == (0,) and keep.shape == (0,)
    assert masks.shape == (0, 7, 9)


def test_one_mask_keeps_its_score():
    scores, labels, masks, keep = matrix_nms(_square(2, 2, 5)[None], torch.tensor([0]), torch.tensor([0.7]))
    assert scores.tolist() == pytest.approx([0.7])
    assert keep.tolist() == [0] and labels.tolist() == [0]
    assert torch.equal(masks[0], _square(2, 2, 5))


@pytest.mark.parametrize("kernel,expected", [("gaussian", 0.8 * math.exp(-2.0)), ("linear", 0.0)])
def test_exact_duplicate_is_decayed(kernel, expected):
    mask = _square(4, 4, 10)
    scores, _, _, keep = matrix_nms(
        torch.stack([mask, mask]), torch.tensor([0, 0]), torch.tensor([0.8, 0.9]), kernel=kernel, sigma=2.0
    )
    assert keep.tolist() == [1, 0]  # the higher score first, untouched
    assert scores[0].item() == pytest.approx(0.9)
    assert scores[1].item() == pytest.approx(expected, abs=1e-6)


def test_duplicate_of_another_label_is_not_decayed():
    mask = _square(4, 4, 10)
    scores, labels, _, _ = matrix_nms(torch.stack([mask, mask]), torch.tensor([0, 1]), torch.tensor([0.9, 0.8]))
    assert scores.tolist() == pytest.approx([0.9, 0.8])
    assert labels.tolist() == [0, 1]


def test_disjoint_masks_are_all_kept():
    masks = torch.stack([_square(0, 0, 8), _square(10, 10, 8), _square(20, 0, 8)])
    scores, _, _, keep = matrix_nms(masks, torch.zeros(3, dtype=torch.int64), torch.tensor([0.5, 0.9, 0.7]))
    assert keep.tolist() == [1, 2, 0]
    assert scores.tolist() == pytest.approx([0.9, 0.7, 0.5])


def test_filter_threshold_drops_decayed_duplicate_and_can_empty_everything():
    mask = _square(4, 4, 10)
    masks, labels = torch.stack([mask, mask]), torch.tensor([0, 0])
    scores, _, out_masks, keep = matrix_nms(masks, labels, torch.tensor([0.9, 0.8]), filter_thr=0.2)
    assert keep.tolist() == [0] and out_masks.shape == (1, 32, 32)
    scores, _, out_masks, keep = matrix_nms(masks, labels, torch.tensor([0.09, 0.08]), filter_thr=0.1)
    assert len(scores) == 0 and out_masks.shape == (0, 32, 32)


def test_nms_pre_and_max_num_limit_the_count():
    masks = torch.stack([_square(i, i, 3) for i in range(0, 30, 3)])  # 10 disjoint squares
    scores_in = torch.linspace(0.1, 1.0, 10)
    labels = torch.zeros(10, dtype=torch.int64)
    scores, _, _, keep = matrix_nms(masks, labels, scores_in, nms_pre=6)
    assert keep.tolist() == [9, 8, 7, 6, 5, 4]
    scores, _, _, keep = matrix_nms(masks, labels, scores_in, max_num=3)
    assert keep.tolist() == [9, 8, 7]


@pytest.mark.parametrize("kernel", ["gaussian", "linear"])
def test_matches_pairwise_definition_on_random_overlaps(kernel):
    gen = torch.Generator().manual_seed(3)
    masks = torch.stack([_square(int(y), int(x), int(s)) for y, x, s in torch.randint(2, 14, (12, 3), generator=gen)])
    labels = torch.randint(0, 2, (12,), generator=gen)
    scores_in = torch.rand(12, generator=gen)
    scores, _, _, keep = matrix_nms(masks, labels, scores_in, kernel=kernel, sigma=2.0)
    order = scores_in.argsort(descending=True)
    expected = scores_in[order] * _naive_decay(masks[order], labels[order].tolist(), None, kernel, 2.0)
    by_input = dict(zip(order.tolist(), expected.tolist()))
    assert scores.tolist() == pytest.approx([by_input[k] for k in keep.tolist()], abs=1e-5)


def test_intersections_accumulated_over_pixel_blocks_equal_one_matmul(monkeypatch):
    from pomona.ops import matrix_nms as module

    gen = torch.Generator().manual_seed(5)
    masks = torch.rand(9, 90, 100, generator=gen) > 0.6  # 9000 pixels: three blocks of 4096 at most
    order = torch.randperm(9, generator=gen)[:7]
    monkeypatch.setattr(module, "_BLOCK_ELEMENTS", 1)  # the smallest block the step allows (4096 columns)
    got = module._pairwise_intersections(masks.flatten(1), order)
    flat = masks.flatten(1)[order].double()
    assert torch.equal(got.double(), flat @ flat.t())  # exact: integer counts
    labels = torch.zeros(9, dtype=torch.long)
    scores_in = torch.rand(9, generator=gen)
    scores, _, _, keep = matrix_nms(masks, labels, scores_in)
    by_score = scores_in.argsort(descending=True)
    expected = scores_in[by_score] * _naive_decay(masks[by_score], labels[by_score].tolist(), None, "gaussian", 2.0)
    by_input = dict(zip(by_score.tolist(), expected.tolist()))
    assert scores.tolist() == pytest.approx([by_input[k] for k in keep.tolist()], abs=1e-5)


def test_intersections_of_separate_clusters_equal_the_full_product():
    from pomona.ops.matrix_nms import _overlap_clusters, _pairwise_intersections

    # three groups of overlapping squares far apart, an empty mask, and a chain a-b-c where a and c
    # do not overlap but share a cluster through b
    masks = torch.stack([_square(2, 2, 6, (64, 64)), _square(4, 4, 6, (64, 64)), _square(40, 40, 8, (64, 64)),
                         _square(44, 44, 8, (64, 64)), torch.zeros(64, 64, dtype=torch.bool),
                         _square(2, 40, 5, (64, 64)), _square(5, 43, 5, (64, 64)), _square(8, 46, 5, (64, 64))])
    *_, label = _overlap_clusters(masks)
    groups = {tuple((label == v).nonzero().flatten().tolist()) for v in label.unique().tolist()}
    assert groups == {(0, 1), (2, 3), (4,), (5, 6, 7)}
    order = torch.tensor([7, 3, 0, 4, 1, 6, 2, 5])
    flat = masks.flatten(1)[order].float()
    assert torch.equal(_pairwise_intersections(masks, order), flat @ flat.t())
