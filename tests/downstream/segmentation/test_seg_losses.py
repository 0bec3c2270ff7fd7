"""Segmentation focal losses: the value against a naive formula, one named term per class, fp32 under autocast."""

from __future__ import annotations

import pytest
import torch

from unim2ae.data.segmentation.rasters import SEG_CLASSES
from unim2ae.downstream.segmentation.losses import SEGMENTATION_LOSS_NAMES, segmentation_losses, sigmoid_focal_loss
from unim2ae.losses import weighted_sum


def _naive_focal(x: torch.Tensor, t: torch.Tensor, gamma: float = 2.0) -> torch.Tensor:
    p = 1 / (1 + torch.exp(-x.double()))
    t = t.double()
    per = -(t * (1 - p) ** gamma * torch.log(p) + (1 - t) * p**gamma * torch.log(1 - p))
    return per.mean()


def test_focal_loss_matches_the_naive_formula():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 6, 7, 9, generator=g) * 3
    t = torch.rand(2, 6, 7, 9, generator=g) > 0.7
    torch.testing.assert_close(sigmoid_focal_loss(x, t).double(), _naive_focal(x, t), atol=1e-6, rtol=1e-5)
    # gamma 0 is plain BCE; a confident right answer costs far less than under BCE
    bce = torch.nn.functional.binary_cross_entropy_with_logits(x, t.float())
    torch.testing.assert_close(sigmoid_focal_loss(x, t, gamma=0.0), bce)
    easy = torch.full((4,), 4.0)
    assert sigmoid_focal_loss(easy, torch.ones(4)) < 1e-3 * torch.nn.functional.softplus(-easy).mean()


def test_segmentation_losses_are_one_named_term_per_class_and_sum():
    g = torch.Generator().manual_seed(1)
    logits = torch.randn(3, 6, 10, 10, generator=g)
    masks = torch.rand(3, 6, 10, 10, generator=g) > 0.5
    terms = segmentation_losses(logits, masks)
    assert tuple(terms) == SEGMENTATION_LOSS_NAMES == tuple(f"seg_{c}" for c in SEG_CLASSES)
    for k, name in enumerate(terms):  # each is the mean over B * X * Y of its own class
        torch.testing.assert_close(terms[name].double(), _naive_focal(logits[:, k], masks[:, k]), atol=1e-6,
                                   rtol=1e-5)
    total = weighted_sum(terms, dict.fromkeys(terms, 1.0))
    torch.testing.assert_close(total, sum(terms.values()))


def test_losses_run_in_fp32_under_autocast():
    g = torch.Generator().manual_seed(2)
    logits = torch.randn(1, 6, 8, 8, generator=g)
    masks = torch.rand(1, 6, 8, 8, generator=g) > 0.5
    ref = segmentation_losses(logits, masks)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        low = segmentation_losses(logits.bfloat16(), masks)
    for name in ref:
        assert low[name].dtype == torch.float32
        torch.testing.assert_close(low[name], ref[name], atol=2e-2, rtol=2e-2)


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="masks"):
        segmentation_losses(torch.zeros(1, 6, 4, 4), torch.zeros(1, 6, 4, 5, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"\[B, 6, X, Y\]"):
        segmentation_losses(torch.zeros(1, 5, 4, 4), torch.zeros(1, 5, 4, 4, dtype=torch.bool))
