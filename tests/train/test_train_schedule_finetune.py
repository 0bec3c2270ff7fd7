"""Fine-tuning schedules (official-downstream §8.2): mmcv cyclic lr + cyclic β1, CosineAnnealing by epoch."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch
from torch.optim.optimizer import register_optimizer_step_pre_hook
from toy_pretrain import ToyDataset, build_toy_model, toy_config

from unim2ae.config import ConfigError, apply_overrides
from unim2ae.train.checkpoint import latest_checkpoint, load_checkpoint
from unim2ae.train.config import TrainConfig
from unim2ae.train.loop import pretrain
from unim2ae.train.schedule import (
    cosine_epoch_lr_at,
    cyclic_lr_at,
    cyclic_momentum_at,
    lr_at,
    schedule_at,
    set_beta1,
)

T = 1000  # T_up = int(0.4 T) = 400


# ----------------------------------------------------------------------------------------- cyclic lr
@pytest.mark.parametrize(
    "step, expected",
    [
        (0, 1e-4),  # base
        (200, 5.5e-4),  # half way up: mean of b and 10 b
        (400, 1e-3),  # the peak at 40 %
        (700, 0.5 * (1e-3 + 1e-8)),  # half way down: mean of 10 b and 1e-4 b
        (T, 1e-8),  # the end: 1e-4 b
        (2 * T, 1e-8),  # past the end: held (mmcv would start a second cycle)
    ],
)
def test_cyclic_lr_replayed_values(step, expected):
    assert cyclic_lr_at(step, base_lr=1e-4, total_steps=T) == pytest.approx(expected, rel=1e-12)


def test_cyclic_lr_last_step_is_near_the_end_value():
    last = cyclic_lr_at(T - 1, base_lr=1e-4, total_steps=T)
    assert 1e-8 < last < 2e-8


def test_cyclic_lr_up_phase_is_int_of_the_ratio():
    # T = 1003: T_up = int(401.2) = 401 — the peak is at 401, not 401.2 rounded elsewhere
    lrs = [cyclic_lr_at(t, base_lr=1.0, total_steps=1003) for t in range(1003)]
    assert lrs.index(max(lrs)) == 401 and lrs[401] == pytest.approx(10.0, rel=1e-12)
    assert lrs[400] < 10.0


def test_cyclic_lr_and_momentum_monotone_pieces():
    lrs = [cyclic_lr_at(t, base_lr=1e-4, total_steps=T) for t in range(T + 1)]
    b1s = [cyclic_momentum_at(t, base_beta1=0.9, total_steps=T) for t in range(T + 1)]
    assert all(a < b for a, b in zip(lrs[:400], lrs[1:401]))  # up to the peak
    assert all(a > b for a, b in zip(lrs[400:T], lrs[401:]))  # down to the end
    assert all(a > b for a, b in zip(b1s[:400], b1s[1:401]))  # β1 goes the other way
    assert all(a < b for a, b in zip(b1s[400:T], b1s[401:]))


@pytest.mark.parametrize("step, expected", [(0, 0.9), (400, 0.9 * 0.85 / 0.95), (T, 0.9)])
def test_cyclic_momentum_replayed_values(step, expected):
    assert cyclic_momentum_at(step, base_beta1=0.9, total_steps=T) == pytest.approx(expected, rel=1e-12)


def test_cyclic_momentum_trough_is_the_replayed_number():
    assert round(cyclic_momentum_at(400, base_beta1=0.9, total_steps=T), 5) == 0.80526


@pytest.mark.parametrize(
    "fn, kw",
    [
        (cyclic_lr_at, dict(step=-1)),
        (cyclic_lr_at, dict(total_steps=0)),
        (cyclic_lr_at, dict(step_ratio_up=1.0)),
        (cyclic_lr_at, dict(target_ratio=(10.0, 0.0))),
        (cyclic_momentum_at, dict(target_ratio=(0.85 / 0.95, 1.2))),  # β1 = 1.08
    ],
)
def test_cyclic_bad_arguments(fn, kw):
    base = "base_lr" if fn is cyclic_lr_at else "base_beta1"
    args = {base: 0.9, "total_steps": T, **kw}
    step = args.pop("step", 0 if "target_ratio" not in kw else T)
    with pytest.raises(ValueError, match=fn.__name__):
        fn(step, **args)


# -------------------------------------------------------------------------------------- cosine_epoch
EPOCH = dict(base_lr=2e-4, steps_per_epoch=1000, epochs=6)


def test_cosine_epoch_replayed_values_constant_within_each_epoch():
    replayed = [2.000e-4, 1.866e-4, 1.501e-4, 1.001e-4, 5.015e-5, 1.358e-5]
    for e, want in enumerate(replayed):
        first = 500 if e == 0 else e * 1000  # epoch 0 is warm-up until step 500
        values = {cosine_epoch_lr_at(t, **EPOCH) for t in range(first, (e + 1) * 1000)}
        assert len(values) == 1  # one value per epoch
        got = values.pop()
        assert got == pytest.approx(2e-7 + 0.5 * (2e-4 - 2e-7) * (1 + math.cos(math.pi * e / 6)), rel=1e-12)
        assert f"{got:.3e}" == f"{want:.3e}"
    assert cosine_epoch_lr_at(10 * 6000, **EPOCH) == cosine_epoch_lr_at(5999, **EPOCH)  # past the end: held


def test_cosine_epoch_ten_epochs_endpoints():
    kw = dict(base_lr=1e-4, steps_per_epoch=1000, epochs=10)
    assert cosine_epoch_lr_at(500, **kw) == pytest.approx(1e-4)
    assert f"{cosine_epoch_lr_at(9000, **kw):.3e}" == "2.545e-06"


@pytest.mark.parametrize("t, factor", [(0, 1 / 3), (250, 2 / 3), (499, 1 - (1 / 500) * (2 / 3)), (500, 1.0)])
def test_cosine_epoch_warmup_formula(t, factor):
    assert cosine_epoch_lr_at(t, **EPOCH) == pytest.approx(2e-4 * factor, rel=1e-12)


def test_cosine_epoch_warmup_spans_epochs_on_the_epoch_value():
    kw = dict(base_lr=1.0, steps_per_epoch=100, epochs=4, warmup_steps=500, warmup_ratio=0.5, min_lr_ratio=0.0)
    epoch2 = 0.5 * (1 + math.cos(math.pi * 2 / 4))
    assert cosine_epoch_lr_at(250, **kw) == pytest.approx(epoch2 * (1 - 0.5 * 0.5), rel=1e-12)
    assert cosine_epoch_lr_at(0, base_lr=1.0, steps_per_epoch=10, epochs=2, warmup_steps=0) == 1.0


@pytest.mark.parametrize("bad", [dict(step=-1), dict(steps_per_epoch=0), dict(epochs=0), dict(warmup_ratio=2.0),
                                 dict(min_lr_ratio=-1.0), dict(warmup_steps=-1)])
def test_cosine_epoch_bad_arguments(bad):
    kw = {**EPOCH, **bad}
    step = kw.pop("step", 0)
    with pytest.raises(ValueError, match="cosine_epoch_lr_at"):
        cosine_epoch_lr_at(step, **kw)


# ------------------------------------------------------------------------------- config + dispatch
def test_default_config_is_the_pretraining_cosine_unchanged():
    cfg = TrainConfig()
    assert (cfg.lr_policy, cfg.momentum_policy) == ("cosine", "constant")
    for step in (0, 10, 999, 1000, 5000, 10_000):
        lr, beta1 = schedule_at(cfg, step, total_steps=10_000, steps_per_epoch=123)
        assert beta1 is None
        assert lr == lr_at(step, base_lr=cfg.lr, total_steps=10_000, warmup_steps=1000, warmup_ratio=0.1,
                           min_lr_ratio=1e-7)


def test_every_lr_policy_combines_with_cyclic_momentum():
    for policy in ("cosine", "cyclic", "cosine_epoch"):
        cfg = TrainConfig(lr_policy=policy, momentum_policy="cyclic", betas=(0.9, 0.999))
        _, beta1 = schedule_at(cfg, 400, total_steps=T, steps_per_epoch=100)
        assert beta1 == pytest.approx(0.9 * 0.85 / 0.95, rel=1e-12)


def test_cosine_epoch_counts_epochs_of_the_run():
    cfg = TrainConfig(lr_policy="cosine_epoch", warmup_steps=0, min_lr_ratio=0.0, lr=1.0)
    # 12 steps of 5 per epoch: 3 epochs (the last one short) → epoch e uses cos(π e / 3)
    lrs = [schedule_at(cfg, t, total_steps=12, steps_per_epoch=5)[0] for t in range(12)]
    assert lrs == [pytest.approx(0.5 * (1 + math.cos(math.pi * (t // 5) / 3)), rel=1e-12) for t in range(12)]


@pytest.mark.parametrize(
    "kw",
    [
        dict(lr_policy="linear"),
        dict(momentum_policy="cosine"),
        dict(cyclic_step_ratio_up=1.0),
        dict(cyclic_step_ratio_up=-0.1),
        dict(cyclic_lr_target_ratio=(10.0, 0.0)),
        dict(cyclic_lr_target_ratio=(10.0,)),
        dict(cyclic_momentum_target_ratio=(-1.0, 1.0)),
        dict(cyclic_momentum_target_ratio=(0.85 / 0.95, 1.2)),  # with betas[0] = 0.95: 1.14
    ],
)
def test_config_rejects_bad_policies_and_ratios(kw):
    with pytest.raises(ConfigError, match="train\\."):
        TrainConfig(**kw)


def test_config_overrides_parse_and_reject_unknown_names():
    cfg = apply_overrides(TrainConfig(), ["lr_policy=cyclic", "momentum_policy=cyclic",
                                          "cyclic_lr_target_ratio=[5, 0.001]"])
    assert (cfg.lr_policy, cfg.momentum_policy, cfg.cyclic_lr_target_ratio) == ("cyclic", "cyclic", (5.0, 0.001))
    with pytest.raises(ConfigError, match="lr_policy"):
        apply_overrides(TrainConfig(), ["lr_policy=step"])


def test_set_beta1_keeps_each_groups_beta2():
    w = [torch.nn.Parameter(torch.zeros(2)), torch.nn.Parameter(torch.zeros(2))]
    opt = torch.optim.AdamW([{"params": [w[0]]}, {"params": [w[1]], "betas": (0.5, 0.9)}], betas=(0.9, 0.999))
    set_beta1(opt, 0.8)
    assert [g["betas"] for g in opt.param_groups] == [(0.8, 0.999), (0.8, 0.9)]


# ----------------------------------------------------------------------------------------- the loop
def _cyclic_cfg(**kw):
    base = dict(steps=10, lr=1e-3, betas=(0.9, 0.999), lr_policy="cyclic", momentum_policy="cyclic",
                ckpt_interval=100)
    return toy_config(**{**base, **kw})


def _run(run_dir, cfg, dataset=None, **kw):
    return pretrain(build_toy_model(), dataset or ToyDataset(), cfg, run_dir, config_yaml="toy: 1\n", **kw)


def test_loop_applies_cyclic_lr_and_beta1_every_step(tmp_path):
    seen = []  # (lr, betas) of every group, as the optimizer sees them when it steps

    def hook(optimizer, args, kwargs):
        seen.append([(g["lr"], g["betas"]) for g in optimizer.param_groups])

    handle = register_optimizer_step_pre_hook(hook)
    try:
        result = _run(tmp_path / "run", _cyclic_cfg())
    finally:
        handle.remove()
    lrs = [cyclic_lr_at(t, base_lr=1e-3, total_steps=10) for t in range(10)]
    b1s = [cyclic_momentum_at(t, base_beta1=0.9, total_steps=10) for t in range(10)]
    assert [r["lr"] for r in result.history] == lrs
    assert [r["beta1"] for r in result.history] == b1s
    assert len(seen) == 10
    for groups, lr, b1 in zip(seen, lrs, b1s):
        assert groups and all(g == (lr, (b1, 0.999)) for g in groups)
    assert lrs.index(max(lrs)) == 4 and b1s.index(min(b1s)) == 4  # T_up = int(0.4 · 10)
    # the saved optimizer holds the last step's values
    groups = load_checkpoint(latest_checkpoint(tmp_path / "run" / "checkpoints")).state["optimizer"]["param_groups"]
    assert all(g["lr"] == lrs[-1] and tuple(g["betas"]) == (b1s[-1], 0.999) for g in groups)


def test_loop_default_logs_no_beta1_and_keeps_betas(tmp_path):
    result = _run(tmp_path / "run", toy_config(steps=2))
    assert all("beta1" not in r for r in result.history)
    groups = load_checkpoint(latest_checkpoint(tmp_path / "run" / "checkpoints")).state["optimizer"]["param_groups"]
    assert all(tuple(g["betas"]) == (0.95, 0.99) for g in groups)


def test_loop_cosine_epoch_is_constant_within_an_epoch(tmp_path):
    # 10 samples, batch 2 → 5 steps per epoch; 15 steps = 3 epochs; warm-up over the first 2 steps
    cfg = toy_config(steps=15, lr=1e-3, lr_policy="cosine_epoch", warmup_steps=2, warmup_ratio=1 / 3,
                     min_lr_ratio=1e-3, ckpt_interval=100)
    result = _run(tmp_path / "run", cfg, dataset=ToyDataset(n=10))
    want = [cosine_epoch_lr_at(t, base_lr=1e-3, steps_per_epoch=5, epochs=3, warmup_steps=2,
                               warmup_ratio=1 / 3, min_lr_ratio=1e-3) for t in range(15)]
    assert [r["lr"] for r in result.history] == want
    assert want[0] == pytest.approx(1e-3 / 3) and len(set(want[2:5])) == 1 and len(set(want[5:10])) == 1
    assert want[4] > want[5] > want[10]
    assert [r["epoch"] for r in result.history] == [0] * 5 + [1] * 5 + [2] * 5


def test_resume_across_the_cyclic_peak_replays_exactly(tmp_path):
    full = _run(tmp_path / "full", _cyclic_cfg(ckpt_interval=3))
    first = _run(tmp_path / "split", _cyclic_cfg(ckpt_interval=3), stop_at=3)  # before the peak at step 4
    second = _run(tmp_path / "split", _cyclic_cfg(ckpt_interval=3), resume=True)
    assert [r["step"] for r in second.history] == list(range(4, 11))
    keys = ("loss", "lr", "beta1", "grad_norm")
    assert [[r[k] for k in keys] for r in full.history] == [[r[k] for k in keys]
                                                            for r in first.history + second.history]
    a = load_checkpoint(latest_checkpoint(tmp_path / "full" / "checkpoints")).weights
    b = load_checkpoint(latest_checkpoint(tmp_path / "split" / "checkpoints")).weights
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_resume_cosine_epoch_across_an_epoch_replays_exactly(tmp_path):
    cfg = replace(toy_config(steps=10, lr=1e-3, ckpt_interval=100), lr_policy="cosine_epoch",
                  momentum_policy="cyclic", betas=(0.9, 0.999))
    data = ToyDataset(n=10)
    full = _run(tmp_path / "full", cfg, dataset=data)
    first = _run(tmp_path / "split", cfg, dataset=data, stop_at=3)
    second = _run(tmp_path / "split", cfg, dataset=data, resume=True)
    assert [(r["loss"], r["lr"], r["beta1"]) for r in full.history] == [
        (r["loss"], r["lr"], r["beta1"]) for r in first.history + second.history]
