"""Hungarian assignment: costs by the formula, optimality against brute force, empty GT, no graph."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from unim2ae.downstream.detection.assigner import assignment_cost, hungarian_assign
from unim2ae.downstream.detection.box_coder import BoxCoder
from unim2ae.downstream.detection.iou import iou_3d
from unim2ae.geometry.voxel_grid import VoxelGrid

CODER = BoxCoder(VoxelGrid((-54.0, -54.0, -5.0, 54.0, 54.0, 3.0), (0.15, 0.15, 8.0)), 4,
                 (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0))


def _scene(q: int, g: int, k: int = 10, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    gt = torch.zeros(g, 9)
    gt[:, :2] = (torch.rand(g, 2, generator=gen) - 0.5) * 8
    gt[:, 3:6] = torch.rand(g, 3, generator=gen) * 3 + 1
    gt[:, 6] = torch.rand(g, generator=gen) * math.pi
    # queries: jittered copies of the GT (overlapping), plus random ones
    pred = gt[torch.randint(0, g, (q,), generator=gen)] if g else torch.zeros(q, 9)
    pred = pred + torch.randn(q, 9, generator=gen) * torch.tensor([1.0, 1.0, 0.3, 0.3, 0.3, 0.3, 0.5, 0, 0])
    pred[:, 3:6] = pred[:, 3:6].abs() + 0.5
    logits = torch.randn(q, k, generator=gen) * 2
    labels = torch.randint(0, k, (g,), generator=gen)
    return logits, pred, gt, labels


def _naive_cost(logits, pred, gt, labels):
    """The formula of reference §4.5, element by element."""
    c = np.zeros((len(pred), len(gt)))
    iou = iou_3d(pred, gt).double().numpy()
    for i, j in itertools.product(range(len(pred)), range(len(gt))):
        p = 1 / (1 + math.exp(-logits[i, labels[j]].item()))
        pos = -math.log(p + 1e-12) * 0.25 * (1 - p) ** 2
        neg = -math.log(1 - p + 1e-12) * 0.75 * p**2
        l1 = sum(abs((pred[i, a].item() + 54) / 108 - (gt[j, a].item() + 54) / 108) for a in range(2))
        c[i, j] = 0.15 * (pos - neg) + 0.25 * l1 - 0.25 * iou[i, j]
    return c


def _brute_force_min(cost: np.ndarray) -> float:
    q, g = cost.shape
    if g <= q:
        return min(sum(cost[r, j] for j, r in enumerate(rows)) for rows in itertools.permutations(range(q), g))
    return min(sum(cost[i, c] for i, c in enumerate(cols)) for cols in itertools.permutations(range(g), q))


def test_cost_matches_the_formula():
    logits, pred, gt, labels = _scene(6, 4, seed=1)
    cost, iou = assignment_cost(logits, pred, gt, labels, CODER)
    assert (iou > 0).any()
    np.testing.assert_allclose(cost.double().numpy(), _naive_cost(logits, pred, gt, labels), atol=1e-6)


@pytest.mark.parametrize("q, g, seed", [(5, 3, 2), (6, 4, 3), (4, 4, 4), (3, 5, 5), (6, 1, 6)])
def test_assignment_is_optimal_against_brute_force(q, g, seed):
    logits, pred, gt, labels = _scene(q, g, seed=seed)
    a = hungarian_assign(logits, pred, gt, labels, CODER)
    cost = _naive_cost(logits, pred, gt, labels)
    pos = a.gt_index >= 0
    assert pos.sum() == min(q, g) and torch.equal(a.positive, pos)
    matched = a.gt_index[pos]
    assert len(set(matched.tolist())) == len(matched)  # one query per GT
    total = sum(cost[i, j] for i, j in zip(pos.nonzero()[:, 0].tolist(), matched.tolist()))
    assert total == pytest.approx(_brute_force_min(cost), abs=1e-6)
    iou = iou_3d(pred, gt)
    expected_iou = torch.zeros(q)
    expected_iou[pos] = iou[pos, matched].clamp(0, 1)
    torch.testing.assert_close(a.matched_iou, expected_iou)


def test_obvious_match_and_no_gradient():
    gt = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0, 0.0, 0.0], [20.0, 5.0, 0.0, 4.0, 2.0, 1.5, 1.0, 0.0, 0.0]])
    pred = torch.stack([gt[1] + 0.1, torch.tensor([-30.0, 0, 0, 1, 1, 1, 0, 0, 0]), gt[0] - 0.05]).requires_grad_()
    logits = torch.zeros(3, 10, requires_grad=True)
    a = hungarian_assign(logits, pred, gt, torch.tensor([0, 1]), CODER)
    assert a.gt_index.tolist() == [1, -1, 0]
    assert a.matched_iou[0] > 0.7 and a.matched_iou[1] == 0 and a.matched_iou[2] > 0.7
    assert not a.gt_index.requires_grad and not a.matched_iou.requires_grad and logits.grad is None


def test_no_gt_gives_all_negatives():
    logits, pred, _, _ = _scene(7, 0)
    a = hungarian_assign(logits, pred, torch.zeros(0, 9), torch.zeros(0, dtype=torch.long), CODER)
    assert a.gt_index.tolist() == [-1] * 7 and a.matched_iou.sum() == 0


def test_non_finite_prediction_still_assigns():
    logits, pred, gt, labels = _scene(5, 3, seed=7)
    pred[0] = float("nan")
    a = hungarian_assign(logits, pred, gt, labels, CODER)
    assert (a.gt_index >= 0).sum() == 3


def test_bf16_autocast_and_bad_inputs():
    logits, pred, gt, labels = _scene(6, 3, seed=8)
    ref = hungarian_assign(logits, pred, gt, labels, CODER)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = hungarian_assign(logits, pred, gt, labels, CODER)
    assert torch.equal(out.gt_index, ref.gt_index) and torch.equal(out.matched_iou, ref.matched_iou)
    with pytest.raises(ValueError, match="outside"):
        hungarian_assign(logits, pred, gt, torch.tensor([0, 1, 10]), CODER)
    with pytest.raises(ValueError, match=r"boxes_pred \(Q, 9\)"):
        hungarian_assign(logits, pred[:, :7], gt, labels, CODER)
