"""Soak test (not a unit test): a tiny-preset run SIGKILLed at random moments and resumed, several times.

    python benchmarks/soak.py [--steps 8] [--kills 3] [--seed 0] [--work /tmp/unim2ae-soak]

1. makes a tiny synthetic dataroot (1 scene x 2 keyframes, 352 x 198 images);
2. runs ``unim2ae pretrain --preset tiny`` for ``--steps`` steps uninterrupted (checkpoint every step) and times it;
3. runs it again, sending SIGKILL at a random moment ``--kills`` times (after a random one of the steps still to
   do, or during the start-up, plus a random part of a step: in the forward, backward, or a checkpoint
   write); after each kill it continues with ``--resume`` (or, killed before the first checkpoint, starts
   again with ``--overwrite``: the directory holds only config.yaml and cannot be resumed);
4. compares the per-step losses of ``metrics.jsonl`` with the uninterrupted run's, bit for bit.

Prints ``kills_survived: N`` (kills that landed while the run was alive and after which it still finished with the
uninterrupted losses), ``steps_lost: N`` (steps whose final loss is missing or differs; 0 means nothing was lost),
``steps_redone: N`` (steps computed again because they had not reached a checkpoint) and the wall time.
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path


def _unim2ae(*args: str) -> list[str]:
    return [sys.executable, "-m", "unim2ae", *args]


def _losses(run: Path) -> dict[int, float]:
    from unim2ae.train.logging import read_metrics

    if not (run / "metrics.jsonl").exists():
        return {}
    return {r["step"]: r["loss"] for r in read_metrics(run) if "loss" in r}


def _checkpoint_step(run: Path) -> int:
    from unim2ae.train.checkpoint import latest_checkpoint

    latest = latest_checkpoint(run / "checkpoints")
    return 0 if latest is None else int(latest.name.split("_")[1])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--kills", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--work", default="/tmp/unim2ae-soak")
    a = p.parse_args(argv)
    rng = random.Random(a.seed)
    work = Path(a.work)
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    data = work / "data"
    if not data.exists():
        subprocess.run(_unim2ae("make-demo-data", str(data), "--scenes", "1", "--samples-per-scene", "2",
                                "--image-size", "352", "198", "--azimuth-steps", "256", "--quiet"),
                       env=env, check=True)
    common = ["--data", str(data), "--preset", "tiny", "--steps", str(a.steps), "--batch-size", "1",
              "--train.ckpt_interval=1", "--train.progress=false"]
    t0 = time.perf_counter()

    ref = work / "reference"  # always rerun: a reference from other code would not be comparable
    start = time.perf_counter()
    subprocess.run(_unim2ae("pretrain", *common, "--out", str(ref), "--overwrite"), env=env, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ref_s = time.perf_counter() - start
    expected = _losses(ref)
    from unim2ae.train.logging import read_metrics

    step_s = max(0.1, sum(r["step_s"] for r in read_metrics(ref) if "step_s" in r) / max(1, len(expected)))

    run = work / "soak"
    shutil.rmtree(run, ignore_errors=True)  # a fresh soak every time
    kills = redone = 0
    first = True
    while True:
        if first or _checkpoint_step(run) == 0:
            argv = _unim2ae("pretrain", *common, "--out", str(run), "--overwrite")
        else:
            argv = _unim2ae("pretrain", "--resume", str(run))
        first = False
        proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        if kills < a.kills:
            # a random moment: after a random step of what is left (the start-up included), plus part of a step
            target = rng.randint(min(_checkpoint_step(run), a.steps - 1), a.steps - 1)
            while proc.poll() is None and max(_losses(run), default=0) < target:
                time.sleep(0.05)
            deadline = time.perf_counter() + rng.uniform(0.0, 1.0) * step_s
            while proc.poll() is None and time.perf_counter() < deadline:
                time.sleep(0.02)
            if proc.poll() is None:
                proc.send_signal(signal.SIGKILL)
                proc.wait()
                kills += 1
                done, kept = max(_losses(run), default=0), _checkpoint_step(run)
                redone += max(0, done - kept)
                print(f"kill {kills}: at step {done} (newest checkpoint {kept})", flush=True)
                continue
        err = proc.communicate()[1]
        if proc.returncode != 0:
            print(f"soak: the run failed with exit code {proc.returncode}:\n{err[-2000:]}", file=sys.stderr)
            return 1
        break

    got = _losses(run)
    lost = sum(1 for s, v in expected.items() if got.get(s) != v)
    print(f"kills_survived: {kills if lost == 0 else 0}")
    print(f"steps_lost: {lost}")
    print(f"steps_redone: {redone}")
    print(f"steps: {a.steps}; reference run {ref_s:.1f} s; soak wall {time.perf_counter() - t0:.1f} s")
    return 0 if lost == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
