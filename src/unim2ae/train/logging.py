"""What a run tells its user: a progress bar, ``metrics.jsonl`` and (optionally) TensorBoard events.

Only rank 0 writes. ``RUN_DIR/metrics.jsonl`` holds one JSON object per logged optimizer step
(``step`` counts the steps done, so ``step`` 1 is the first) and one per event (``"event": ...``:
skipped steps, checkpoints, the end). On resume, records after the resumed step are dropped first,
so the file reads as if the run had never stopped. TensorBoard event files go to ``RUN_DIR/tb`` when
``tensorboard`` is importable (the ``log`` extra).
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

from unim2ae.train.checkpoint import write_atomic

METRICS = "metrics.jsonl"


def read_metrics(path: str | Path) -> list[dict]:
    """Records of a ``metrics.jsonl`` (a run directory or the file itself); a torn last line is ignored."""
    path = Path(path)
    if path.is_dir():
        path = path / METRICS
    records = []
    lines = path.read_text().splitlines()
    for n, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            if n == len(lines) - 1:  # a process killed mid-write leaves a partial last line
                break
            raise ValueError(f"{path}:{n + 1}: not JSON") from None
    return records


def _clean(v):
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)  # JSON has no NaN/inf; keep them readable
    return v


class RunLogger:
    """Progress bar + JSONL + TensorBoard for one run (a no-op on ranks other than 0).

    Args:
        run_dir: the run directory.
        total_steps: optimizer steps of the whole run (for the bar and the ETA).
        start_step: steps already done (0, or the resumed step).
        enabled: False on ranks other than 0.
        progress: show the tqdm bar.
    """

    def __init__(self, run_dir: str | Path, total_steps: int, start_step: int = 0, enabled: bool = True,
                 progress: bool = True) -> None:
        self.enabled = enabled
        self.total_steps = total_steps
        self.start_step = start_step
        self.path = Path(run_dir) / METRICS
        self._bar = None
        self._tb = None
        self._t0 = time.perf_counter()
        if not enabled:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists():
            keep = [r for r in read_metrics(self.path) if r.get("step", 0) <= start_step]
            write_atomic(self.path, "".join(json.dumps(r) + "\n" for r in keep))
        self._file = open(self.path, "a")
        if progress:
            from tqdm import tqdm

            self._bar = tqdm(total=total_steps, initial=start_step, unit="step", dynamic_ncols=True,
                             file=sys.stderr, smoothing=0.1)
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # tensorboard is optional (the `log` extra)
            self._tb = None
        else:
            self._tb = SummaryWriter(log_dir=str(Path(run_dir) / "tb"), purge_step=start_step + 1)

    def eta_s(self, step: int) -> float:
        """Seconds left at the average pace since this process started."""
        done = step - self.start_step
        if done <= 0:
            return float("nan")
        return (time.perf_counter() - self._t0) / done * (self.total_steps - step)

    def log_step(self, record: dict, write: bool) -> None:
        """Advance the bar; when ``write``, append ``record`` to the JSONL and TensorBoard."""
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(record["step"] - self._bar.n)
            # tqdm itself shows elapsed<remaining (the ETA) and steps/s
            self._bar.set_postfix({"loss": f"{record['loss']:.4f}", "lr": f"{record['lr']:.2e}",
                                   "samples/s": f"{record['samples_per_s']:.1f}"}, refresh=False)
        if write:
            self._write({**record, "eta_s": self.eta_s(record["step"])})
            if self._tb is not None:
                for k, v in record.items():
                    if isinstance(v, (int, float)) and k not in ("step", "epoch"):
                        self._tb.add_scalar(f"train/{k}", v, record["step"])

    def event(self, name: str, **fields) -> None:
        """A one-off event (skipped step, checkpoint, abort): JSONL + a line on stderr."""
        if not self.enabled:
            return
        self._write({"event": name, **fields})
        msg = f"[unim2ae] {name}: " + ", ".join(f"{k}={v}" for k, v in fields.items())
        if self._bar is not None:
            self._bar.write(msg, file=sys.stderr)
        else:
            print(msg, file=sys.stderr)

    def _write(self, record: dict) -> None:
        self._file.write(json.dumps({k: _clean(v) for k, v in record.items()}) + "\n")
        self._file.flush()

    def close(self) -> None:
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.close()
        if self._tb is not None:
            self._tb.close()
        self._file.close()
