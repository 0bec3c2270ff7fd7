"""TransFusion losses: hand-computed values, focal vs a naive loop, composition, gradients, loss going down."""

from __future__ import annotations

import math

import pytest
import torch

from unim2ae.downstream.detection.assigner import hungarian_assign
from unim2ae.downstream.detection.box_coder import BoxCoder
from unim2ae.downstream.detection.gaussian import heatmap_targets
from unim2ae.downstream.detection.losses import (
    DETECTION_LOSS_NAMES,
    OFFICIAL_CODE_WEIGHTS,
    gaussian_focal_loss,
    l1_loss,
    sigmoid_focal_loss,
    transfusion_losses,
)
from unim2ae.downstream.detection.outputs import TransFusionOutput
from unim2ae.geometry.voxel_grid import VoxelGrid

# a small grid: +-8 m at 0.5 m, stride 2 -> a 16 x 16 map of 1 m cells
CODER = BoxCoder(VoxelGrid((-8.0, -8.0, -3.0, 8.0, 8.0, 1.0), (0.5, 0.5, 4.0)), 2, (-10.0, -10.0, -5.0, 10, 10, 5))
K, Q = 3, 6


def _sig(x: float) -> float:
    return 1 / (1 + math.exp(-x))


def test_gaussian_focal_loss_by_hand():
    logits = torch.tensor([[[[0.0, 2.0], [-1.0, 12.0]]]])
    target = torch.tensor([[[[1.0, 0.5], [0.0, 1.0]]]])
    p = [0.5, _sig(2.0), _sig(-1.0), 1 - 1e-4]  # the last one clamped
    pos = -math.log(p[0]) * (1 - p[0]) ** 2 - math.log(p[3]) * (1 - p[3]) ** 2
    neg = -math.log(1 - p[1]) * p[1] ** 2 * 0.5**4 - math.log(1 - p[2]) * p[2] ** 2
    assert gaussian_focal_loss(logits, target).item() == pytest.approx((pos + neg) / 2, rel=1e-5)
    # no peak: divided by 1
    assert gaussian_focal_loss(logits[..., :1, :1], torch.zeros(1, 1, 1, 1)).item() == pytest.approx(
        -math.log(0.5) * 0.25, rel=1e-6
    )


def test_sigmoid_focal_loss_against_a_naive_loop():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(7, 4, generator=g) * 3
    labels = torch.tensor([0, 4, 2, 4, 3, 1, 4])  # 4 = background
    weights = torch.rand(7, generator=g)
    naive = 0.0
    for i in range(7):
        for c in range(4):
            p = _sig(logits[i, c].item())
            if labels[i] == c:
                naive += -0.25 * (1 - p) ** 2 * math.log(p) * weights[i].item()
            else:
                naive += -0.75 * p**2 * math.log(1 - p) * weights[i].item()
    out = sigmoid_focal_loss(logits, labels, weights, avg_factor=3.0)
    assert out.item() == pytest.approx(naive / 3, rel=1e-5)
    assert sigmoid_focal_loss(logits, labels, None, 1.0).item() == pytest.approx(
        sigmoid_focal_loss(logits, labels, torch.ones(7), 1.0).item(), rel=1e-6
    )


def test_l1_loss_by_hand():
    pred = torch.tensor([[1.0, -2.0], [0.5, 3.0]])
    target = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    weights = torch.tensor([[1.0, 0.2], [0.0, 1.0]])
    assert l1_loss(pred, target, weights, 2.0).item() == pytest.approx((1 + 0.4 + 0 + 2) / 2)


def _gt():
    boxes = [
        torch.tensor([[-2.3, 3.1, -0.5, 4.0, 2.0, 1.5, 0.3, 1.0, 0.0],
                      [4.2, -5.6, -1.0, 1.0, 0.8, 1.8, -1.2, 0.0, 0.5]]),
        torch.zeros(0, 9),
    ]
    labels = [torch.tensor([0, 2]), torch.zeros(0, dtype=torch.long)]
    return boxes, labels


def _output(seed: int = 0, requires_grad: bool = True) -> TransFusionOutput:
    g = torch.Generator().manual_seed(seed)
    B, (X, Y) = 2, CODER.feature_size
    leaf = lambda *s: (torch.randn(*s, generator=g) * 0.5).requires_grad_(requires_grad)  # noqa: E731
    center = (torch.rand(B, 2, Q, generator=g) * 16).requires_grad_(requires_grad)
    return TransFusionOutput(
        center=center, height=leaf(B, 1, Q), dim=leaf(B, 3, Q), rot=leaf(B, 2, Q), vel=leaf(B, 2, Q),
        heatmap=leaf(B, K, Q), query_labels=torch.zeros(B, Q, dtype=torch.long),
        query_heatmap_score=torch.rand(B, K, Q, generator=g), query_pos=torch.rand(B, Q, 2, generator=g) * 16,
        dense_heatmap=leaf(B, K, X, Y),
    )


def test_composition_follows_the_official_targets():
    out = _output()
    boxes, labels = _gt()
    res = transfusion_losses(out, boxes, labels, CODER)
    assert set(res.terms) == set(DETECTION_LOSS_NAMES)
    assert all(t.dim() == 0 and t.dtype == torch.float32 and torch.isfinite(t) for t in res.terms.values())
    # rebuild the targets by hand from the assignment of sample 0 (sample 1 has no GT: all background)
    code = out.box_code().detach()
    a = hungarian_assign(out.heatmap[0].detach().T, CODER.decode(code[0]), boxes[0], labels[0], CODER)
    pos = a.gt_index >= 0
    assert pos.sum() == 2
    cls_labels = torch.full((2, Q), K)
    cls_labels[0, pos] = labels[0][a.gt_index[pos]]
    logits = out.heatmap.detach().permute(0, 2, 1).reshape(-1, K)
    assert res.terms["det_cls"].item() == pytest.approx(
        sigmoid_focal_loss(logits, cls_labels.view(-1), None, 2.0).item(), rel=1e-6
    )
    target = CODER.encode(boxes[0][a.gt_index[pos]])
    cw = torch.tensor(OFFICIAL_CODE_WEIGHTS)
    expected_bbox = 0.25 * ((code[0][pos] - target).abs() * cw).sum() / 2
    assert res.terms["det_bbox"].item() == pytest.approx(expected_bbox.item(), rel=1e-6)
    heat = torch.stack([heatmap_targets(boxes[0], labels[0], CODER, K), torch.zeros(K, 16, 16)])
    assert heat[0, 0, 5, 11] == 1.0  # x-major peak: ((-2.3 + 8) / 1, (3.1 + 8) / 1) -> cell (5, 11)
    assert res.terms["det_heatmap"].item() == pytest.approx(
        gaussian_focal_loss(out.dense_heatmap.detach(), heat).item(), rel=1e-6
    )
    assert not res.matched_iou.requires_grad
    assert res.matched_iou.item() == pytest.approx(a.matched_iou[pos].mean().item() / 2, rel=1e-6)  # mean of 2 samples


def test_gradients_reach_every_prediction():
    out = _output()
    boxes, labels = _gt()
    res = transfusion_losses(out, boxes, labels, CODER)
    sum(res.terms.values()).backward()
    for name in ("center", "height", "dim", "rot", "vel", "heatmap", "dense_heatmap"):
        grad = getattr(out, name).grad
        assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0, name
    # regression gradients only at the positives of sample 0
    assert out.center.grad[1].abs().sum() == 0 and (out.center.grad[0].abs().sum(0) > 0).sum() == 2


def test_a_few_steps_on_the_raw_predictions_lower_every_term():
    out = _output(seed=1)
    boxes, labels = _gt()
    leaves = [out.center, out.height, out.dim, out.rot, out.vel, out.heatmap, out.dense_heatmap]
    opt = torch.optim.Adam(leaves, lr=0.05)
    first = None
    for _ in range(30):
        res = transfusion_losses(out, boxes, labels, CODER)
        if first is None:
            first = {k: v.item() for k, v in res.terms.items()}
        opt.zero_grad()
        sum(res.terms.values()).backward()
        opt.step()
    last = {k: v.item() for k, v in transfusion_losses(out, boxes, labels, CODER).terms.items()}
    for k in DETECTION_LOSS_NAMES:
        assert last[k] < 0.8 * first[k], (k, first[k], last[k])


def test_no_gt_anywhere_and_bf16_autocast():
    out = _output(seed=2)
    empty = [torch.zeros(0, 9)] * 2
    res = transfusion_losses(out, empty, [torch.zeros(0, dtype=torch.long)] * 2, CODER)
    assert res.terms["det_bbox"].item() == 0 and res.matched_iou.item() == 0
    assert res.terms["det_cls"].item() > 0 and res.terms["det_heatmap"].item() > 0
    boxes, labels = _gt()
    ref = transfusion_losses(out, boxes, labels, CODER)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        amp = transfusion_losses(out, boxes, labels, CODER)
    for k in DETECTION_LOSS_NAMES:
        assert amp.terms[k].dtype == torch.float32
        torch.testing.assert_close(amp.terms[k], ref.terms[k])


def test_bad_inputs_raise():
    out = _output()
    boxes, labels = _gt()
    with pytest.raises(ValueError, match="2 samples but 1"):
        transfusion_losses(out, boxes[:1], labels[:1], CODER)
    other = BoxCoder(VoxelGrid((-8.0, -8.0, -3.0, 8.0, 8.0, 1.0), (0.5, 0.5, 4.0)), 4, CODER.post_center_range)
    with pytest.raises(ValueError, match="dense_heatmap"):
        transfusion_losses(out, boxes, labels, other)
    with pytest.raises(ValueError, match="code weights"):
        transfusion_losses(out, boxes, labels, CODER, code_weights=(1.0,) * 8)
