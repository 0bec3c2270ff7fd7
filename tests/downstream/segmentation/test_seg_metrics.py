"""Map IoU (official evaluate_map): hand counts per threshold, pooling over frames (not a mean of per-frame IoUs),
the best threshold per class and the mIoU, ground truth as prediction, counts that sum across ranks."""

from __future__ import annotations

import pytest
import torch

from unim2ae.downstream.segmentation.metrics import MAP_THRESHOLDS, MapIoU, confusion_counts


def _one_class(probs, gt):
    """A [1, 1, 1, n] map of the given pixels."""
    return torch.tensor(probs, dtype=torch.float32).view(1, 1, 1, -1), torch.tensor(gt).bool().view(1, 1, 1, -1)


def test_hand_counts_at_each_threshold():
    # pixels:       p = 0.30  0.40  0.50  0.60  0.70 ; gt = 1 0 1 0 1
    p, gt = _one_class([0.30, 0.40, 0.50, 0.60, 0.70], [1, 0, 1, 0, 1])
    tp, fp, fn = confusion_counts(p, gt, MAP_THRESHOLDS)[:, 0]
    # tau:              0.35 0.40 0.45 0.50 0.55 0.60 0.65  (p >= tau is predicted)
    assert tp.tolist() == [2, 2, 2, 2, 1, 1, 1]
    assert fp.tolist() == [2, 2, 1, 1, 1, 1, 0]
    assert fn.tolist() == [1, 1, 1, 1, 2, 2, 2]
    m = MapIoU(classes=("a",))
    m.update(p, gt)
    r = m.compute()
    want = [2 / 5, 2 / 5, 2 / 4, 2 / 4, 1 / 4, 1 / 4, 1 / 3]
    torch.testing.assert_close(r.iou[0], torch.tensor(want, dtype=torch.float64), atol=1e-6, rtol=0)
    assert r.best_threshold == (0.45,) and r.miou == pytest.approx(0.5, abs=1e-6)
    assert r.as_dict()["a/iou@0.65"] == pytest.approx(1 / 3, abs=1e-6)


def test_frames_are_pooled_and_the_miou_is_the_mean_of_per_class_maxima():
    m = MapIoU(classes=("a", "b"), thresholds=(0.5,))
    # frame 1: a: 1 TP; b: 1 TP 1 FP.  frame 2: a: 1 TP, 3 FN; b: 1 FN.
    f1 = (torch.tensor([[[[0.9, 0.1, 0.1, 0.1]], [[0.9, 0.9, 0.1, 0.1]]]]),
          torch.tensor([[[[1, 0, 0, 0]], [[1, 0, 0, 0]]]]).bool())
    f2 = (torch.tensor([[[[0.9, 0.1, 0.1, 0.1]], [[0.1, 0.1, 0.1, 0.1]]]]),
          torch.tensor([[[[1, 1, 1, 1]], [[0, 0, 0, 1]]]]).bool())
    m.update(*f1)
    m.update(*f2)
    r = m.compute()
    # pooled: a = 2 / (2 + 0 + 3) = 0.4 (the mean of the frames' IoUs would be (1 + 0.25) / 2); b = 1 / 3
    torch.testing.assert_close(r.best, torch.tensor([0.4, 1 / 3], dtype=torch.float64), atol=1e-6, rtol=0)
    assert r.miou == pytest.approx((0.4 + 1 / 3) / 2, abs=1e-6)
    # one batch of both frames = two updates; counts of two "ranks" sum to the pooled counts
    both = MapIoU(classes=("a", "b"), thresholds=(0.5,))
    both.update(torch.cat([f1[0], f2[0]]), torch.cat([f1[1], f2[1]]))
    assert torch.equal(both.counts, m.counts)
    r1, r2 = MapIoU(("a", "b"), (0.5,)), MapIoU(("a", "b"), (0.5,))
    r1.update(*f1)
    r2.update(*f2)
    r1.counts += r2.counts  # what all_reduce(SUM) does across ranks
    assert torch.equal(r1.counts, m.counts)
    m.all_reduce()  # no process group: a no-op
    m.reset()
    assert int(m.counts.sum()) == 0


def test_ground_truth_as_prediction_gives_iou_one_for_every_class_present():
    g = torch.Generator().manual_seed(0)
    masks = torch.rand(2, 6, 20, 20, generator=g) > 0.6
    masks[:, 3] = False  # a class absent from the split
    m = MapIoU()
    m.update(masks.float(), masks)
    r = m.compute()
    present = [k for k in range(6) if k != 3]
    torch.testing.assert_close(r.best[present], torch.ones(5, dtype=torch.float64), atol=1e-6, rtol=0)
    assert float(r.best[3]) == 0.0  # 0 / (0 + eps), as official
    with pytest.raises(ValueError, match=r"\[B, 6, X, Y\]"):
        m.update(masks[:, :5].float(), masks[:, :5])
