"""benchmarks/gpu_check.py: its plan (dry run) and its clean exit on a machine without CUDA."""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_check.py"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=120)


def test_dry_run_lists_every_step_within_ten_minutes():
    done = _run("--dry-run", "--device", "cuda:1")
    assert done.returncode == 0, done.stderr
    steps = re.findall(r"^step (\S+) \(limit (\d+) s.*?\): (.*)$", done.stdout, re.M)
    names = [s[0] for s in steps]
    assert names[0] == "tests" and "-m cuda" in steps[0][2]
    assert {"pretrain_step", "deform_attn", "deform_attn_compiled", "window_attention", "swin"} <= set(names)
    for _, _, cmd in steps[1:]:
        script = Path(cmd.split()[1])
        assert script.is_file(), script  # every benchmark the plan names exists
        assert "--device cuda:1" in cmd, cmd  # the device is passed through to each
    assert sum(int(s[1]) for s in steps) < 600


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA machine runs the check itself")
def test_without_cuda_it_says_so_and_runs_nothing(capsys, monkeypatch):
    spec = importlib.util.spec_from_file_location("gpu_check", SCRIPT)
    gpu_check = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "gpu_check", gpu_check)  # dataclasses look their module up
    spec.loader.exec_module(gpu_check)  # in-process: torch is already imported here
    monkeypatch.setattr(gpu_check, "run_step", lambda step: pytest.fail(f"ran {step.name} without CUDA"))
    assert gpu_check.main([]) == 0
    out = capsys.readouterr().out
    assert "no CUDA device" in out and "nothing was run" in out
    assert gpu_check.main(["--strict"]) == 1
