"""Swin drop-path (stochastic depth): mmdet's linear rates, per image, training only, expectation kept."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from unim2ae.models.camera.config import CameraConfig
from unim2ae.models.camera.swin import MaskedSwin, drop_path_rates, drop_path_tokens


def _tiny(drop_path: float, **kw) -> MaskedSwin:
    torch.manual_seed(0)
    return MaskedSwin(replace(CameraConfig.tiny(), drop_path=drop_path, **kw))


def test_rates_are_mmdet_linspace():
    rates = drop_path_rates(0.2, (2, 2, 6, 2))
    flat = [r for stage in rates for r in stage]
    assert [len(s) for s in rates] == [2, 2, 6, 2]
    assert flat == pytest.approx([0.2 * k / 11 for k in range(12)], abs=1e-12)
    assert flat[0] == 0.0 and flat[-1] == pytest.approx(0.2)
    model = MaskedSwin(replace(CameraConfig.paper(), drop_path=0.3))
    built = [b.drop_path for stage in model.layers for b in stage.blocks]
    assert built == pytest.approx([0.3 * k / 11 for k in range(12)], abs=1e-12)
    assert drop_path_rates(0.5, (1,)) == ((0.0,),)


def test_bad_rate_raises():
    with pytest.raises(ValueError, match="drop_path"):
        CameraConfig(drop_path=1.0)
    with pytest.raises(ValueError, match="drop_path"):
        CameraConfig(drop_path=-0.1)


def test_eval_mode_is_unchanged_by_drop_path():
    imgs = torch.randn(3, 3, 64, 128)
    plain, dropped = _tiny(0.0).eval(), _tiny(0.5).eval()
    dropped.load_state_dict(plain.state_dict())
    torch.manual_seed(1)
    a = plain(imgs)
    torch.manual_seed(2)
    b = dropped(imgs)
    assert torch.equal(a.tokens, b.tokens)


def test_zero_rate_training_draws_nothing_and_equals_eval():
    model = _tiny(0.0)
    imgs = torch.randn(2, 3, 64, 128)
    with torch.no_grad():
        want = model.eval()(imgs).tokens
        state = torch.get_rng_state()
        got = model.train()(imgs).tokens
    assert torch.equal(torch.get_rng_state(), state)
    assert torch.equal(got, want)


def test_training_drops_whole_images_and_differs():
    model = _tiny(0.6).train()
    imgs = torch.randn(4, 3, 64, 128)
    with torch.no_grad():
        want = model.eval()(imgs).tokens
        model.train()
        outs = [model(imgs).tokens for _ in range(3)]
    assert all(not torch.allclose(o, want) for o in outs)
    assert not torch.equal(outs[0], outs[1])


def _stage2_input(model: MaskedSwin, n: int):
    """Random stage-2 tokens and layout of ``n`` unmasked 8×8 grids (256×256 images)."""
    grid = (8, 8)
    coords = torch.nonzero(torch.ones(n, *grid, dtype=torch.bool))
    return torch.randn(coords.shape[0], model.cfg.stage_dim(2)), model._layout(coords, n, grid)


def test_block_output_expectation_is_kept_per_image():
    """With the MLP branch zeroed a block is x + s·attn(x), s ∈ {0, 1/(1−p)} per image: each image's output
    is one of the two, and the mean over many draws is the eval output (within 5 standard errors)."""
    model = _tiny(0.0)
    block = model.layers[2].blocks[1]  # a shifted block
    torch.nn.init.zeros_(block.mlp.fc2.weight)
    torch.nn.init.zeros_(block.mlp.fc2.bias)
    p, n, draws = 0.5, 3, 500
    block.drop_path = p
    with torch.no_grad():
        x, layout = _stage2_input(model, n)
        image = layout.coords_nyx[:, 0]
        want = block.eval()(x, layout)
        branch = (want - x).double()
        block.train()
        total = torch.zeros_like(branch)
        kept = torch.zeros(n, dtype=torch.float64)
        for seed in range(draws):
            torch.manual_seed(seed)
            d = (block(x, layout) - x).double()
            total += d
            # the branch's scale in each image (least squares); the whole image must share it
            scale = torch.zeros(n, dtype=torch.float64).index_add_(0, image, (d * branch).sum(1))
            scale /= torch.zeros(n, dtype=torch.float64).index_add_(0, image, branch.square().sum(1))
            torch.testing.assert_close(d, branch * scale[image][:, None], atol=1e-5, rtol=0)
            assert set(torch.round(scale, decimals=3).tolist()) <= {0.0, 1 / (1 - p)}
            kept += scale > 0
    mean = total / draws
    # s − 1 = ±1 (p = 0.5), shared by an image: the mean's error is branch · (2·kept/draws − 1), standard
    # error |branch| / √draws; a missing 1 / (1 − p) would leave half the branch
    assert ((mean - branch).abs() <= 5 * branch.abs() / draws**0.5 + 1e-5).all()
    assert ((kept / draws - (1 - p)).abs() < 0.1).all()


def test_drop_path_tokens_expectation_and_scale():
    x = torch.randn(50, 8)
    image = torch.arange(50) % 5
    mean = torch.zeros_like(x)
    draws = 4000
    torch.manual_seed(0)
    for _ in range(draws):
        out = drop_path_tokens(x, image, 5, 0.2)
        scale = out[:5, 0] / x[:5, 0]  # rows 0..4 are images 0..4
        assert set(torch.round(scale, decimals=4).tolist()) <= {0.0, 1.25}
        torch.testing.assert_close(out, x * scale[image][:, None])
        mean += out
    mean /= draws
    # scale has variance p / (1 − p) = 0.25: standard error of the mean 0.5 |x| / √draws
    assert ((mean - x).abs() <= 5 * 0.5 * x.abs() / draws**0.5 + 1e-6).all()
    assert drop_path_tokens(x, image, 5, 0.0) is x


def test_checkpointed_training_matches_plain_under_the_same_seed():
    """Activation checkpointing replays the same drop draws (torch preserves the RNG state on recompute)."""
    plain, ckpt = _tiny(0.5), _tiny(0.5, checkpoint=True)
    ckpt.load_state_dict(plain.state_dict())
    imgs = torch.randn(2, 3, 64, 128)
    grads = []
    for model in (plain, ckpt):
        model.train().zero_grad()
        torch.manual_seed(3)
        model(imgs).tokens.square().sum().backward()
        grads.append(model.patch_embed.proj.weight.grad.clone())
    torch.testing.assert_close(grads[0], grads[1])
