"""Checkpoint files: atomic commit, keep-last-K, content hashes, no pickle on load, errors that name the path."""

from __future__ import annotations

import json

import pytest
import torch

from unim2ae.train.checkpoint import (
    CheckpointError,
    list_checkpoints,
    load_checkpoint,
    load_latest_intact,
    load_weights,
    save_checkpoint,
    sha256_of,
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


def _rehash(path, name):
    """Make ``meta.json`` agree with the current bytes of ``name`` (as someone who edits on purpose would)."""
    meta = json.loads((path / "meta.json").read_text())
    meta["files"][name] = (path / name).stat().st_size
    meta["sha256"][name] = sha256_of(path / name)
    (path / "meta.json").write_text(json.dumps(meta))


def test_state_with_arbitrary_objects_is_not_unpickled_without_trust(tmp_path):
    path = _save(tmp_path, 1)
    torch.save({"evil": _Evil()}, path / "train_state.pt")
    _rehash(path, "train_state.pt")
    with pytest.raises(CheckpointError, match="train_state.pt: holds Python objects.*--trust-pickle") as e:
        load_checkpoint(path)
    assert "weights_only=False" not in str(e.value)  # torch's advice is never passed on
    assert isinstance(load_checkpoint(path, trust_pickle=True).state["evil"], _Evil)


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


# one damaged byte anywhere in a file that keeps its size: the header, the middle, the tail
_DAMAGES = [("model.safetensors", 10), ("model.safetensors", -1), ("train_state.pt", 40),
            ("train_state.pt", -3), ("config.yaml", 0)]


@pytest.mark.parametrize(("name", "at"), _DAMAGES)
def test_a_damaged_byte_is_a_checkpoint_error_naming_the_file(tmp_path, name, at):
    path = _save(tmp_path, 2)
    data = bytearray((path / name).read_bytes())
    data[at] ^= 0x5A
    (path / name).write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=f"{name}: damaged"):
        load_checkpoint(path)


def test_resume_path_falls_back_to_the_newest_intact_checkpoint(tmp_path):
    for s in (1, 2, 3):
        _save(tmp_path, s)
    (tmp_path / "step_00000003" / "meta.json").write_text("{not json")
    data = bytearray((tmp_path / "step_00000002" / "model.safetensors").read_bytes())
    data[-1] ^= 1  # the tail of the tensor data
    (tmp_path / "step_00000002" / "model.safetensors").write_bytes(bytes(data))
    found, skipped = load_latest_intact(tmp_path)
    assert found.step == 1 and len(skipped) == 2
    assert "step_00000003/meta.json" in skipped[0] and "step_00000002/model.safetensors" in skipped[1]
    (tmp_path / "step_00000001" / "config.yaml").write_text("run: 9\n")  # same size, other bytes
    assert load_latest_intact(tmp_path)[0] is None


def test_a_write_that_fails_part_way_leaves_the_previous_checkpoint(tmp_path, monkeypatch):
    _save(tmp_path, 1)
    monkeypatch.setenv("UNIM2AE_TEST_FAIL", "checkpoint@2")
    with pytest.raises(OSError, match="No space left") as e:
        _save(tmp_path, 2)
    assert e.value.filename.endswith("train_state.pt")
    assert [p.name for p in list_checkpoints(tmp_path)] == ["step_00000001"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp")]  # no half-written directory left
    assert load_checkpoint(tmp_path).step == 1
