"""DDP through torchrun: 2 gloo processes give the same losses as 1 process on the same global batch."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from toy_pretrain import ToyDataset, build_toy_model, toy_config

from unim2ae.train.checkpoint import load_checkpoint
from unim2ae.train.loop import pretrain

TOY = Path(__file__).with_name("toy_pretrain.py")


def test_two_gloo_processes_match_one_process(tmp_path):
    steps = 3
    det = dict(mask_ratio=0.0, dropout=0.0)  # per-rank masks cannot match one process's masks
    one = pretrain(build_toy_model(**det), ToyDataset(), toy_config(steps=steps, batch_size=4), tmp_path / "one")
    hist = tmp_path / "two.json"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join([str(TOY.parent), *sys.path])}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(TOY),
           "--out", str(tmp_path / "two"), "--steps", str(steps), "--batch-size", "2", "--mask-ratio", "0",
           "--dropout", "0", "--history", str(hist)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    two = json.loads(hist.read_text())
    assert [r["step"] for r in two] == [1, 2, 3]
    for a, b in zip(one.history, two):
        assert b["loss"] == pytest.approx(a["loss"], abs=1e-5)
        assert b["grad_norm"] == pytest.approx(a["grad_norm"], rel=1e-4, abs=1e-5)
    assert b["samples_per_s"] > 0
    w1 = load_checkpoint(tmp_path / "one", with_state=False).weights
    ck2 = load_checkpoint(tmp_path / "two")
    assert ck2.state["world_size"] == 2 and len(ck2.state["rng"]) == 2  # both ranks' RNG states saved
    for k, v in w1.items():
        torch.testing.assert_close(ck2.weights[k], v, atol=1e-5, rtol=1e-5)
