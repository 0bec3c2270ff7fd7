"""DDP through torchrun: 2 gloo processes give the losses of 1 process on the same global batch, and when
one of them is SIGKILLed the other exits with a clear message (no hang) and ``--resume`` continues exactly."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from toy_pretrain import ToyDataset, build_toy_model, toy_config

from unim2ae.train.checkpoint import list_checkpoints, load_checkpoint
from unim2ae.train.logging import read_metrics
from unim2ae.train.loop import pretrain

TOY = Path(__file__).with_name("toy_pretrain.py")


def test_a_killed_rank_stops_the_other_and_two_gloo_processes_resume_to_one_process(tmp_path):
    steps = 4
    det = dict(mask_ratio=0.0, dropout=0.0)  # per-rank masks cannot match one process's masks
    one = pretrain(build_toy_model(**det), ToyDataset(), toy_config(steps=steps, batch_size=4), tmp_path / "one")
    run, marker = tmp_path / "two", tmp_path / "paused"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join([str(TOY.parent), *sys.path])}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(TOY),
           "--out", str(run), "--steps", str(steps), "--batch-size", "2", "--ckpt-interval", "2",
           "--mask-ratio", "0", "--dropout", "0"]

    # rank 1 freezes inside step 3 (after its backward); rank 0 runs on into the step's all-reduce; kill rank 1
    paused = {**env, "UNIM2AE_TEST_PAUSE": "step@3", "UNIM2AE_TEST_PAUSE_RANK": "1",
              "UNIM2AE_TEST_PAUSE_MARKER": str(marker)}
    proc = subprocess.Popen(cmd, env=paused, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 120
    while not marker.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise AssertionError(f"rank 1 never reached the pause: {proc.communicate()[0][-3000:]}")
        time.sleep(0.05)
    time.sleep(0.2)  # the marker's text is written right after the file appears
    os.kill(int(marker.read_text().split("pid=")[1]), signal.SIGKILL)
    try:
        out, _ = proc.communicate(timeout=90)  # a hang fails here instead of blocking the suite
    except subprocess.TimeoutExpired:
        proc.kill()
        raise AssertionError("the surviving rank hung after its peer was killed") from None
    assert proc.returncode != 0
    # a clear message either way: rank 0 says what happened when its collective fails first; when torchrun's
    # monitor sees the dead child first it stops rank 0 itself (SIGTERM) and names rank 1's SIGKILL as the cause
    own = "another process of the run died or stopped answering" in out
    by_torchrun = "Root Cause" in out and "Signal 9 (SIGKILL)" in out and "rank      : 1" in out
    assert own or by_torchrun, out[-3000:]
    assert [p.name for p in list_checkpoints(run / "checkpoints")] == ["step_00000002"]

    done = subprocess.run([*cmd, "--resume"], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    two = {r["step"]: r for r in read_metrics(run) if "loss" in r}
    assert sorted(two) == [1, 2, 3, 4]
    for a in one.history:
        b = two[a["step"]]
        assert b["loss"] == pytest.approx(a["loss"], abs=1e-5)
        assert b["grad_norm"] == pytest.approx(a["grad_norm"], rel=1e-4, abs=1e-5)
    w1 = load_checkpoint(tmp_path / "one", with_state=False).weights
    ck2 = load_checkpoint(run)
    assert ck2.step == steps and ck2.state["world_size"] == 2 and len(ck2.state["rng"]) == 2  # per rank
    assert all(r["cuda"] is None for r in ck2.state["rng"])  # a CPU run saves no GPU generator
    for k, v in w1.items():
        torch.testing.assert_close(ck2.weights[k], v, atol=1e-5, rtol=1e-5)
