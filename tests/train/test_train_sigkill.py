"""SIGKILL safety: a run killed inside a checkpoint write or inside a step resumes exactly.

A test hook (``UNIM2AE_TEST_PAUSE``, see unim2ae/train/fault_injection.py) freezes the subprocess at
the chosen place, so the kill lands there deterministically.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch
from toy_pretrain import ToyDataset, build_toy_model, toy_config

from unim2ae.train.checkpoint import list_checkpoints, load_checkpoint
from unim2ae.train.logging import read_metrics
from unim2ae.train.loop import pretrain

TOY = Path(__file__).with_name("toy_pretrain.py")


def _env(**extra):
    return {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join([str(TOY.parent), *sys.path]),
            **extra}


def _cmd(run: Path, resume: bool = False) -> list[str]:
    return [sys.executable, str(TOY), "--out", str(run), "--steps", "6", "--ckpt-interval", "2"] + (
        ["--resume"] if resume else [])


def _run_and_kill(cmd, pause: str, marker: Path) -> None:
    proc = subprocess.Popen(cmd, env=_env(UNIM2AE_TEST_PAUSE=pause, UNIM2AE_TEST_PAUSE_MARKER=str(marker)),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 90
    while not marker.exists():
        if proc.poll() is not None:
            raise AssertionError(f"run ended before the pause: {proc.stderr.read().decode()[-2000:]}")
        if time.monotonic() > deadline:
            proc.kill()
            raise AssertionError("the run never reached the pause point")
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    marker.unlink()


def test_sigkill_inside_checkpoint_write_and_inside_a_step(tmp_path):
    run, marker = tmp_path / "run", tmp_path / "paused"

    # 1. killed while writing the step-4 checkpoint (weights written, training state not yet)
    _run_and_kill(_cmd(run), "checkpoint@4", marker)
    ckroot = run / "checkpoints"
    assert [p.name for p in list_checkpoints(ckroot)] == ["step_00000002"]
    partial = [p for p in ckroot.iterdir() if p.name.startswith(".tmp-step_00000004")]
    assert len(partial) == 1 and (partial[0] / "model.safetensors").exists()
    assert not (partial[0] / "train_state.pt").exists()  # the kill really landed mid-write
    assert load_checkpoint(run).step == 2  # the half-written one is invisible

    # 2. resumed from step 2, killed inside step 5 (after its backward, before the update)
    _run_and_kill(_cmd(run, resume=True), "step@5", marker)
    assert [p.name for p in list_checkpoints(ckroot)] == ["step_00000002", "step_00000004"]
    assert not [p for p in ckroot.iterdir() if p.name.startswith(".tmp-")]  # the stale one was cleaned

    # 3. resumed from step 4 to the end
    done = subprocess.run(_cmd(run, resume=True), env=_env(), capture_output=True, text=True, timeout=90)
    assert done.returncode == 0, done.stderr[-2000:]

    # the same losses as one uninterrupted run, bit for bit
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        ref = pretrain(build_toy_model(), ToyDataset(), toy_config(ckpt_interval=2), tmp_path / "ref")
    finally:
        torch.set_num_threads(threads)
    got = [r for r in read_metrics(run) if "loss" in r]
    assert [r["step"] for r in got] == [1, 2, 3, 4, 5, 6]
    assert [r["loss"] for r in got] == [r["loss"] for r in ref.history]
    final, ref_final = load_checkpoint(run), load_checkpoint(tmp_path / "ref")
    assert final.step == 6
    for k, v in ref_final.weights.items():
        assert torch.equal(final.weights[k], v), k
