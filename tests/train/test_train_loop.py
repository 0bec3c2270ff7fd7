"""The pre-training loop on a test-only model: exact resume, accumulation, NaN guard, learning."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from toy_pretrain import ToyDataset, build_toy_model, toy_config

from unim2ae.train.checkpoint import list_checkpoints, load_checkpoint
from unim2ae.train.logging import read_metrics
from unim2ae.train.loop import NonFiniteLossError, pretrain


def _losses(result):
    return [r["loss"] for r in result.history]


def _model(**kw):
    return build_toy_model(**kw)  # the same init in every run


def _run(tmp_path, name, model=None, dataset=None, **kw):
    stop_at = kw.pop("stop_at", None)
    resume = kw.pop("resume", False)
    model = model or _model()
    return pretrain(model, dataset or ToyDataset(), toy_config(**kw), tmp_path / name, config_yaml="toy: 1\n",
                    stop_at=stop_at, resume=resume), model


def test_resume_is_bit_exact(tmp_path):
    full, m_full = _run(tmp_path, "full", steps=6)
    first, _ = _run(tmp_path, "split", steps=6, stop_at=3)
    assert [r["step"] for r in first.history] == [1, 2, 3]
    second, m_split = _run(tmp_path, "split", steps=6, resume=True)
    assert [r["step"] for r in second.history] == [4, 5, 6]
    assert _losses(full) == _losses(first) + _losses(second)  # bit-exact, RNG and data order included
    for (k, a), b in zip(m_full.state_dict().items(), m_split.state_dict().values()):
        assert torch.equal(a, b), k
    # the metrics file reads as one uninterrupted run
    recs = [r for r in read_metrics(tmp_path / "split") if "loss" in r]
    assert [r["step"] for r in recs] == [1, 2, 3, 4, 5, 6]


def test_resume_crosses_an_epoch_boundary(tmp_path):
    # 10 samples, batch 2 → 5 steps per epoch; stop inside epoch 1 after crossing the boundary
    full, _ = _run(tmp_path, "full", dataset=ToyDataset(n=10), steps=8)
    a, _ = _run(tmp_path, "split", dataset=ToyDataset(n=10), steps=8, stop_at=6)
    b, _ = _run(tmp_path, "split", dataset=ToyDataset(n=10), steps=8, resume=True)
    assert _losses(full) == _losses(a) + _losses(b)
    assert [r["epoch"] for r in full.history] == [0] * 5 + [1] * 3


def test_workers_do_not_change_the_run(tmp_path):
    a, _ = _run(tmp_path, "w0", steps=3, num_workers=0)
    b, _ = _run(tmp_path, "w2", steps=3, num_workers=2)
    assert _losses(a) == _losses(b)


def test_accumulation_equals_a_bigger_batch(tmp_path):
    det = dict(mask_ratio=0.0, dropout=0.0)
    big, _ = _run(tmp_path, "big", model=_model(**det), steps=4, batch_size=4)
    acc, _ = _run(tmp_path, "acc", model=_model(**det), steps=4, batch_size=2, accum_steps=2)
    for x, y in zip(_losses(big), _losses(acc)):
        assert x == pytest.approx(y, rel=1e-5, abs=1e-6)


def test_nan_guard_skips_and_logs(tmp_path):
    model = _model(nan_calls=(2, 4))
    result, model = _run(tmp_path, "nan", model=model, steps=6, max_skipped_fraction=0.5)
    skipped = [r["step"] for r in result.history if r["skipped"]]
    assert skipped == [2, 4]
    assert all(math.isfinite(r["loss"]) for r in result.history if not r["skipped"])
    events = [r for r in read_metrics(tmp_path / "nan") if r.get("event") == "skipped_step"]
    assert [e["step"] for e in events] == [2, 4]
    assert all(torch.isfinite(p).all() for p in model.parameters())


def test_nan_guard_skipped_step_leaves_weights_untouched(tmp_path):
    _, m1 = _run(tmp_path, "a", model=_model(), steps=1)
    _, m2 = _run(tmp_path, "b", model=_model(nan_calls=(2,)), steps=2, max_skipped_fraction=1.0)
    for a, b in zip(m1.state_dict().values(), m2.state_dict().values()):
        assert torch.equal(a, b)


def test_nan_guard_aborts_after_several_in_a_row(tmp_path):
    model = _model(nan_calls=(2, 3, 4))
    with pytest.raises(NonFiniteLossError, match="3 consecutive"):
        _run(tmp_path, "abort", model=model, steps=6, max_bad_steps=3, ckpt_interval=1)
    events = [r.get("event") for r in read_metrics(tmp_path / "abort")]
    assert "abort" in events
    # the last checkpoint is the last good step's, not a NaN one
    ck = load_checkpoint(tmp_path / "abort")
    assert ck.step == 3 and all(torch.isfinite(v).all() for v in ck.weights.values())


def test_a_run_with_no_finite_step_or_too_many_skipped_fails(tmp_path):
    """Shorter than max_bad_steps, so only the end-of-run rule can catch it (it used to end with rc 0)."""
    with pytest.raises(NonFiniteLossError, match="no step had a finite loss"):
        _run(tmp_path, "all", model=_model(nan_calls=(1, 2)), steps=2)
    with pytest.raises(NonFiniteLossError, match="2 of 6 steps were skipped"):
        _run(tmp_path, "many", model=_model(nan_calls=(2, 4)), steps=6, max_skipped_fraction=0.2)
    _run(tmp_path, "few", model=_model(nan_calls=(2,)), steps=6, max_skipped_fraction=0.2)  # 1/6 < 0.2: fine


def test_loss_goes_down_and_checkpoints_are_pruned(tmp_path):
    det = dict(mask_ratio=0.0, dropout=0.0)
    result, _ = _run(tmp_path, "learn", model=_model(**det), steps=30, ckpt_interval=5, keep_last=2,
                     lr=3e-2)
    losses = _losses(result)
    assert sum(losses[-5:]) / 5 < 0.7 * sum(losses[:5]) / 5
    assert [p.name for p in list_checkpoints(tmp_path / "learn" / "checkpoints")] == ["step_00000025",
                                                                                     "step_00000030"]
    rec = result.history[-1]
    assert rec["samples_per_s"] > 0 and rec["lr"] > 0 and rec["grad_norm"] >= 0


def test_grad_clip_clips_the_gradient_the_optimizer_sees(tmp_path):
    result, m = _run(tmp_path, "clip", steps=1, clip_grad_norm=1e-3)
    # the last step's gradients stay on the parameters: clipped to the max norm; the log has the raw norm
    clipped = torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in m.parameters()]))
    assert clipped == pytest.approx(1e-3, rel=1e-3)
    assert result.history[0]["grad_norm"] > 1e-2
    result, m = _run(tmp_path, "noclip", steps=1, clip_grad_norm=0.0)
    raw = torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in m.parameters()]))
    assert float(raw) == pytest.approx(result.history[0]["grad_norm"], rel=1e-5)


def test_resume_without_checkpoint_is_an_error(tmp_path):
    from unim2ae.train.checkpoint import CheckpointError

    with pytest.raises(CheckpointError, match="no checkpoint"):
        _run(tmp_path, "none", resume=True)


class _SelfTerminating(torch.nn.Module):
    """Wraps the toy; sends itself SIGTERM during forward call ``at``."""

    def __init__(self, at: int):
        super().__init__()
        self.toy, self.at, self.calls = build_toy_model(), at, 0

    def forward(self, batch):
        self.calls += 1
        if self.calls == self.at:
            import os
            import signal

            os.kill(os.getpid(), signal.SIGTERM)
        return self.toy(batch)


def test_sigterm_checkpoints_after_the_step_and_resumes_exactly(tmp_path):
    full, _ = _run(tmp_path, "full", steps=5)
    cut = pretrain(_SelfTerminating(at=2), ToyDataset(), toy_config(steps=5, ckpt_interval=10), tmp_path / "cut")
    assert cut.interrupted and cut.steps == 2 and cut.checkpoint.name == "step_00000002"
    rest = pretrain(_SelfTerminating(at=0), ToyDataset(), toy_config(steps=5, ckpt_interval=10), tmp_path / "cut",
                    resume=True)
    assert not rest.interrupted
    assert _losses(full) == _losses(cut) + _losses(rest)


@pytest.mark.parametrize("amp", ["bf16", "fp16"])
def test_amp_modes_run_and_resume_exactly_on_cpu(tmp_path, amp):
    full, _ = _run(tmp_path, "full", steps=4, amp=amp)
    assert all(math.isfinite(r["loss"]) for r in full.history)
    if amp == "fp16":  # GradScaler active: its scale is logged and restored on resume
        assert all(r["loss_scale"] > 0 for r in full.history)
    a, _ = _run(tmp_path, "split", steps=4, amp=amp, stop_at=2)
    b, _ = _run(tmp_path, "split", steps=4, amp=amp, resume=True)
    assert _losses(full) == _losses(a) + _losses(b)


def test_resolve_amp():
    from unim2ae.train.loop import resolve_amp

    cpu = torch.device("cpu")
    assert resolve_amp("auto", cpu).name == "fp32" and not resolve_amp("auto", cpu).scaler
    assert resolve_amp("bf16", cpu).name == "bf16" and not resolve_amp("bf16", cpu).scaler
    assert resolve_amp("fp16", cpu).scaler and resolve_amp("off", cpu).dtype is None


class _EpochDataset(ToyDataset):
    """Like ``PretrainDataset``: its own per-(seed, epoch, index) generator, set through ``set_epoch``
    (which runs inside the worker process that loads the sample)."""

    def __init__(self, n: int = 4) -> None:
        super().__init__(n=n, augment=False)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __getitem__(self, i: int):
        s = super().__getitem__(i)
        rng = np.random.default_rng((7, self.epoch, i))
        points = s.points * float(rng.uniform(0.5, 1.5))
        return replace(s, points=points, token=f"e{self.epoch}/i{i}/{float(points.sum()):.6f}")


class _Recorder(torch.nn.Module):
    """The toy model, remembering the sample tokens of every batch it sees (in the main process)."""

    def __init__(self) -> None:
        super().__init__()
        self.inner, self.seen = _model(), []

    def forward(self, batch):
        self.seen.append(list(batch.tokens))
        return self.inner(batch)


def test_persistent_workers_get_each_epoch_and_fresh_augmentation(tmp_path):
    # 4 samples, batch 2 -> 2 steps per epoch; 6 steps = 3 epochs through the same 2 persistent workers
    runs = {}
    for name, kw in {"w0": dict(num_workers=0), "persistent": dict(num_workers=2, persistent_workers=True)}.items():
        model = _Recorder()
        result, _ = _run(tmp_path, name, model=model, dataset=_EpochDataset(), steps=6, **kw)
        runs[name] = (_losses(result), model.seen)
    assert runs["w0"] == runs["persistent"]  # same samples, same augmentation, same losses
    seen = runs["persistent"][1]
    epochs = [{tok.split("/")[0] for batch in seen[2 * e:2 * e + 2] for tok in batch} for e in range(3)]
    assert epochs == [{"e0"}, {"e1"}, {"e2"}]  # the epoch reached the workers every epoch
    by_index = {}
    for batch in seen:
        for tok in batch:
            _, i, value = tok.split("/")
            by_index.setdefault(i, []).append(value)
    assert len(by_index) == 4 and all(len(set(v)) == 3 for v in by_index.values())  # fresh every epoch


def test_resume_passes_over_a_damaged_newest_checkpoint_and_replays_exactly(tmp_path):
    full, _ = _run(tmp_path, "full", steps=6, ckpt_interval=2)
    _run(tmp_path, "dmg", steps=6, ckpt_interval=2, stop_at=4)  # checkpoints 2 and 4
    state = tmp_path / "dmg" / "checkpoints" / "step_00000004" / "train_state.pt"
    data = bytearray(state.read_bytes())
    data[len(data) // 2] ^= 0xFF  # the optimizer state, same size
    state.write_bytes(bytes(data))
    second, _ = _run(tmp_path, "dmg", steps=6, ckpt_interval=2, resume=True)
    assert [r["step"] for r in second.history] == [3, 4, 5, 6]  # from step 2
    assert _losses(second) == _losses(full)[2:]
    fallback = [r for r in read_metrics(tmp_path / "dmg") if r.get("event") == "resume_fallback"]
    assert len(fallback) == 1 and "step_00000004/train_state.pt: damaged" in fallback[0]["damaged"]
    assert fallback[0]["resuming_from"].endswith("step_00000002")


def test_rng_state_holds_only_its_own_device_and_reads_the_old_layout():
    from unim2ae.train.distributed import get_rng_state, set_rng_state

    cpu = torch.device("cpu")
    state = get_rng_state(cpu)
    assert state["cuda"] is None
    a = torch.rand(3)
    set_rng_state({**state, "cuda": [torch.zeros(8, dtype=torch.uint8)] * 3}, cpu)  # old: every visible GPU's
    assert torch.equal(torch.rand(3), a)


def test_compile_falls_back_to_eager_with_one_warning(monkeypatch):
    from unim2ae.train import loop

    def broken(*args, **kwargs):
        raise RuntimeError("no C compiler found\nmore text")

    net = torch.nn.Linear(2, 2)
    monkeypatch.setattr(loop.torch, "compile", broken)
    with pytest.warns(RuntimeWarning, match="train.compile=true but torch.compile does not work here.*no C compiler"):
        assert loop.compile_or_eager(net) is net


def test_compile_flag_reaches_the_step(tmp_path, monkeypatch):
    from unim2ae.train import loop

    wrapped = []

    def fake_compile(net, **kwargs):  # the probe gets a lambda; the model gets wrapped (recorded, run eagerly)
        if isinstance(net, torch.nn.Module):
            wrapped.append(net)
        return net

    monkeypatch.setattr(loop.torch, "compile", fake_compile)
    result, model = _run(tmp_path, "compiled", steps=1, compile=True)
    assert wrapped == [model] and result.steps == 1
