"""One unattended GPU check: the CUDA tests, then every benchmark with ``--device cuda``, as ``name: value`` lines.

From a fresh checkout on a CUDA machine (about 10 minutes; each step has its own time limit)::

    make test TORCH_SPEC="torch==2.5.1 --index-url https://download.pytorch.org/whl/cu124"   # CUDA build + suite
    .venv/bin/python benchmarks/gpu_check.py --strict | tee gpu_check.txt

Steps (``--dry-run`` lists them with their commands): the CUDA-marked tests (``pytest -m cuda``); the paper-
preset pre-training step (samples/s, peak memory, model FLOP utilisation against the GPU's dense bf16/fp16
peak); one MMIM deformable-attention layer, gather path vs ``grid_sample`` (eager and compiled); window
attention vs the per-window loop; masked vs dense Swin; SST; voxelisation; the LSS BEV pool; the detection
ops. Each benchmark's ``name: value`` lines are printed prefixed by the step name (``swin.speedup_vs_dense``);
a failed or timed-out step prints ``<step>.status: failed (...)`` and the run goes on. The steps that read
the real nuScenes frame (pre-training step) are skipped when ``UNIM2AE_REAL_FRAME`` / the default dataroot is
missing. Without a CUDA device the script says so and exits 0 (``--strict``: exits 1), running nothing.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

# dense tensor-core peaks (TFLOP/s) of common cards, for the model FLOP utilisation: bf16 where native, else fp16
PEAK_TFLOPS = {"H200": 989.0, "H100": 989.0, "A100": 312.0, "A10": 125.0, "L4": 121.0, "L40": 181.0,
               "RTX 4090": 165.0, "RTX 3090": 71.0, "V100": 125.0, "T4": 65.0}


@dataclass(frozen=True)
class Step:
    name: str
    argv: tuple[str, ...]
    timeout_s: int
    needs_real_frame: bool = False


def plan(device: str) -> list[Step]:
    py, b = sys.executable, str(HERE)
    return [
        Step("tests", (py, "-m", "pytest", "-q", "-m", "cuda", "-p", "no:cacheprovider", str(ROOT / "tests")), 90),
        Step("pretrain_step", (py, f"{b}/pretrain_step.py", "--preset", "paper", "--ops", "ours", "--device", device,
                               "--amp", "bf16", "--warmup"), 120, needs_real_frame=True),
        Step("deform_attn", (py, f"{b}/deform_attn.py", "--full", "--device", device, "--reps", "3"), 50),
        Step("deform_attn_compiled", (py, f"{b}/deform_attn.py", "--full", "--device", device, "--reps", "3",
                                      "--impl", "compiled"), 100),
        Step("window_attention", (py, f"{b}/window_attention.py", "--voxels", "60000", "--batch", "2",
                                  "--device", device), 30),
        Step("swin", (py, f"{b}/swin.py", "--images", "6", "--repeats", "3", "--device", device), 50),
        Step("sst", (py, f"{b}/sst.py", "--voxels", "30000", "--batch", "2", "--device", device), 30),
        Step("voxelize", (py, f"{b}/voxelize.py", "--points", "1000000", "--device", device), 20),
        Step("bev_pool", (py, f"{b}/bev_pool.py", "--paper", "--repeats", "10", "--device", device), 30),
        Step("detection_ops", (py, f"{b}/detection_ops.py", "--repeats", "20", "--device", device), 20),
    ]


def real_frame_present() -> bool:
    default = ROOT.parent / "shared" / "data" / "nuscenes-real-frame"
    return Path(os.environ.get("UNIM2AE_REAL_FRAME", default)).is_dir()


LINE = re.compile(r"^([A-Za-z][\w.]*):\s+(\S.*)$")


def run_step(step: Step) -> dict[str, str]:
    """Run one step, print its ``name: value`` lines prefixed by the step name; return them."""
    t0 = time.perf_counter()
    try:
        done = subprocess.run(step.argv, capture_output=True, text=True, timeout=step.timeout_s, cwd=ROOT)
    except subprocess.TimeoutExpired:
        print(f"{step.name}.status: failed (timed out after {step.timeout_s} s)", flush=True)
        return {}
    values = {}
    for line in done.stdout.splitlines():
        m = LINE.match(line.strip())
        if m:
            values[m.group(1)] = m.group(2)
            print(f"{step.name}.{m.group(1)}: {m.group(2)}")
    if step.name == "tests":
        tail = done.stdout.strip().splitlines()[-1:] or ["(no output)"]
        print(f"tests.summary: {tail[0]}")
    status = "ok" if done.returncode == 0 else f"failed (exit {done.returncode}): {done.stderr.strip()[-300:]!r}"
    print(f"{step.name}.status: {status}")
    print(f"{step.name}.wall_s: {time.perf_counter() - t0:.1f}", flush=True)
    return values


def model_flop_utilisation(values: dict[str, str], device_name: str) -> str | None:
    """``step_gflop / step_seconds`` over the card's dense peak, when both are known."""
    peak = next((v for k, v in PEAK_TFLOPS.items() if k in device_name), None)
    try:
        gflop, seconds = float(values["step_gflop"]), float(values["step_seconds"])
    except (KeyError, ValueError):
        return None
    if peak is None:
        return None
    return f"{gflop / seconds / 1e3 / peak:.3f} (of {peak:.0f} TFLOP/s dense)"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda", help="the CUDA device to check (cuda, cuda:1, ...)")
    p.add_argument("--dry-run", action="store_true", help="list the steps and their commands, run nothing")
    p.add_argument("--strict", action="store_true", help="exit 1 when no CUDA device is present")
    p.add_argument("--only", help="comma-separated step names to run")
    args = p.parse_args(argv)
    steps = plan(args.device)
    if args.only:
        keep = set(args.only.split(","))
        steps = [s for s in steps if s.name in keep]
    if args.dry_run:
        for s in steps:
            extra = ", needs the real nuScenes frame" if s.needs_real_frame else ""
            print(f"step {s.name} (limit {s.timeout_s} s{extra}): {' '.join(s.argv)}")
        print(f"total_limit_s: {sum(s.timeout_s for s in steps)}")
        return 0

    import torch  # after --dry-run: listing the plan needs no torch

    if not torch.cuda.is_available():
        print(f"gpu_check: no CUDA device (torch {torch.__version__}, built with CUDA {torch.version.cuda}); "
              "nothing was run. Install a CUDA build (make test TORCH_SPEC=...) on a GPU machine; "
              "--dry-run lists the steps.")
        return 1 if args.strict else 0
    dev = torch.device(args.device)
    name = torch.cuda.get_device_name(dev)
    cap = torch.cuda.get_device_capability(dev)
    print(f"device: {name}")
    print(f"compute_capability: {cap[0]}.{cap[1]}")
    print(f"torch: {torch.__version__} (CUDA {torch.version.cuda})")
    t0 = time.perf_counter()
    for step in steps:
        if step.needs_real_frame and not real_frame_present():
            print(f"{step.name}.status: skipped (no real nuScenes frame; set UNIM2AE_REAL_FRAME)")
            continue
        values = run_step(step)
        if step.name == "pretrain_step" and values:
            if "step_seconds" in values:
                print(f"pretrain_step.samples_per_s: {1.0 / float(values['step_seconds']):.3f}")
            mfu = model_flop_utilisation(values, name)
            if mfu:
                print(f"pretrain_step.model_flop_utilisation: {mfu}")
    print(f"gpu_check_total_s: {time.perf_counter() - t0:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
