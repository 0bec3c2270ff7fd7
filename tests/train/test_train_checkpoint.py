"""Checkpoint files: atomic commit, keep-last-K, no pickle on load, errors that name the path."""

from __future__ import annotations

import json

import pytest
import torch

from unim2ae.train.checkpoint import (
    CheckpointError,
    list_checkpoints,
    load_checkpoint,
    load_weights,
    save_checkpoint,
    state_dict_for_saving,
    write_atomic,
)


def _save(root, step, keep=3):
    w = {"a.weight": torch.full((2, 3), float(step)), "b": torch.arange(4)}
    state = {"step": step, "optimizer": {"state": {0: {"exp_avg": torch.ones(2)}}, "param_groups": []}}
    return save_checkpoint(root, step, w, state, f"run: {step}\n", keep_last=keep)


def test_round_trip_and_keep_last(tmp_path):
    root = tmp_path / "checkpoints"
    for s in (1, 2, 3, 4, 5):
        _save(root, s)
    assert [p.name for p in list_checkpoints(root)] == ["step_00000003", "step_00000004", "step_00000005"]
    ck = load_checkpoint(tmp_path)  # a run directory resolves to the newest
    assert ck.step == 5 and ck.config_yaml == "run: 5\n"
    assert torch.equal(ck.weights["a.weight"], torch.full((2, 3), 5.0))
    assert torch.equal(ck.state["optimizer"]["state"][0]["exp_avg"], torch.ones(2))
    assert load_checkpoint(root / "step_00000004").step == 4
    assert not [p for p in root.iterdir() if p.name.startswith((".tmp", ".trash"))]


def test_truncated_file_is_detected(tmp_path):
    path = _save(tmp_path, 7)
    data = (path / "train_state.pt").read_bytes()
    (path / "train_state.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="train_state.pt: missing or truncated"):
        load_checkpoint(path)


def test_state_with_arbitrary_objects_cannot_be_loaded(tmp_path):
    path = _save(tmp_path, 1)
    torch.save({"evil": _Evil()}, path / "train_state.pt")
    meta = json.loads((path / "meta.json").read_text())
    meta["files"]["train_state.pt"] = (path / "train_state.pt").stat().st_size
    (path / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(Exception, match="(?i)weights only|weights_only|unsupported global"):
        load_checkpoint(path)


class _Evil:
    pass


def test_half_written_directory_is_ignored(tmp_path):
    _save(tmp_path, 1)
    (tmp_path / ".tmp-step_00000002-999").mkdir()
    (tmp_path / ".tmp-step_00000002-999" / "model.safetensors").write_bytes(b"partial")
    assert load_checkpoint(tmp_path).step == 1
    _save(tmp_path, 3)  # the next save cleans it up
    assert not (tmp_path / ".tmp-step_00000002-999").exists()


def test_weights_with_shared_tensors_and_strict_loading(tmp_path):
    net = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.Linear(2, 2))
    net[1].weight = net[0].weight  # tied
    path = save_checkpoint(tmp_path, 1, state_dict_for_saving(net), {}, "", keep_last=1)
    fresh = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.Linear(2, 2))
    load_weights(fresh, load_checkpoint(path).weights, path)
    assert torch.equal(fresh[0].weight, net[0].weight)
    with pytest.raises(CheckpointError, match="missing"):
        load_weights(torch.nn.Sequential(torch.nn.Linear(2, 2)), {}, path)


def test_missing_checkpoint_names_the_path(tmp_path):
    with pytest.raises(CheckpointError, match=str(tmp_path)):
        load_checkpoint(tmp_path)


def test_write_atomic_replaces(tmp_path):
    write_atomic(tmp_path / "x.txt", "one")
    write_atomic(tmp_path / "x.txt", b"two")
    assert (tmp_path / "x.txt").read_text() == "two"
    assert [p.name for p in tmp_path.iterdir()] == ["x.txt"]
