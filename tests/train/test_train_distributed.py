"""Resumable sampler, per-sample seeding, RNG state round trip, torchrun environment."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch

from unim2ae.train.distributed import (
    ResumableSampler,
    SeededSamples,
    derive_seed,
    get_rng_state,
    init_distributed,
    set_rng_state,
)


def test_ranks_partition_each_global_batch_like_one_big_batch():
    one = list(ResumableSampler(23, batch_size=4, world_size=1, seed=3))
    ranks = [list(ResumableSampler(23, batch_size=2, world_size=2, rank=r, seed=3)) for r in range(2)]
    assert len(one) == 20  # 5 whole steps of 4; the 3 left over are dropped
    for step in range(5):
        big = {i for _, i in one[4 * step:4 * step + 4]}
        split = {i for r in ranks for _, i in r[2 * step:2 * step + 2]}
        assert big == split
    assert not {i for _, i in ranks[0]} & {i for _, i in ranks[1]}


def test_permutation_depends_on_seed_and_epoch_only():
    s = ResumableSampler(50, batch_size=5, seed=1)
    p0 = s.permutation(0)
    assert torch.equal(p0, ResumableSampler(50, batch_size=2, seed=1).permutation(0))
    assert not torch.equal(p0, s.permutation(1))
    assert not torch.equal(p0, ResumableSampler(50, batch_size=5, seed=2).permutation(0))
    assert sorted(p0.tolist()) == list(range(50))


def test_set_position_skips_consumed_steps():
    s = ResumableSampler(30, batch_size=3, accum_steps=2, seed=0)  # 6 samples per step, 5 steps
    s.set_position(epoch=2, step_in_epoch=0)
    full = list(s)
    s.set_position(epoch=2, step_in_epoch=3)
    assert list(s) == full[18:] and len(s) == 12
    assert all(e == 2 for e, _ in full)


def test_too_small_dataset_is_an_error():
    with pytest.raises(ValueError, match="fewer than one optimizer step"):
        ResumableSampler(3, batch_size=2, world_size=2)


class _Noisy(torch.utils.data.Dataset):
    def __len__(self):
        return 10

    def __getitem__(self, i):
        return torch.rand(3), np.random.rand(), random.random()


def test_seeded_samples_are_pure_and_leave_the_caller_rng_alone():
    ds = SeededSamples(_Noisy(), seed=5)
    torch.manual_seed(0)
    before = torch.get_rng_state()
    a = ds[(1, 4)]
    assert torch.equal(torch.get_rng_state(), before)
    torch.rand(100)  # whatever happened in between
    b = ds[(1, 4)]
    assert torch.equal(a[0], b[0]) and a[1:] == b[1:]
    c = ds[(2, 4)]
    assert not torch.equal(a[0], c[0])  # another epoch, another augmentation


def test_rng_state_round_trip_through_weights_only_load(tmp_path):
    torch.manual_seed(1)
    np.random.seed(2)
    random.seed(3)
    np.random.randn()  # leaves a cached gaussian in numpy's state
    state = get_rng_state()
    torch.save(state, tmp_path / "rng.pt")
    expect = torch.rand(4), np.random.rand(4), random.random(), np.random.randn()
    set_rng_state(torch.load(tmp_path / "rng.pt", weights_only=True))
    got = torch.rand(4), np.random.rand(4), random.random(), np.random.randn()
    assert torch.equal(expect[0], got[0]) and np.array_equal(expect[1], got[1]) and expect[2:] == got[2:]


def test_derive_seed_is_stable_and_mixed():
    assert derive_seed(0, 1) == derive_seed(0, 1)
    assert len({derive_seed(0, r) for r in range(100)}) == 100
    assert 0 <= derive_seed(7, 7, 7) < 2**63


def test_without_torchrun_runs_single_process(monkeypatch):
    for k in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
        monkeypatch.delenv(k, raising=False)
    info = init_distributed("cpu")
    assert (info.rank, info.world_size, info.distributed, info.device.type) == (0, 1, False, "cpu")
