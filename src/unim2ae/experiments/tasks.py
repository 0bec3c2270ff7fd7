"""The downstream tasks ``unim2ae reproduce`` can fine-tune and evaluate: one entry per task in :data:`TASKS`.

A task turns (pre-training export, label fraction, seed) into the arguments of its fine-tuning command, and a
finished fine-tuning run into metrics (percent, the paper's units). Only LiDAR-only detection exists today;
fusion detection and BEV segmentation add an entry here (and their tables in :mod:`.tables`) when they land.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from unim2ae.downstream.detection.classes import DETECTION_CLASSES
from unim2ae.experiments.tables import TP_METRICS

# devkit TP error -> the paper's column
_TP_NAMES = dict(zip(("trans_err", "scale_err", "orient_err", "vel_err", "attr_err"), TP_METRICS))


@dataclass(frozen=True)
class Source:
    """Where a task reads data: a dataroot, its table version, and an official split or named scenes."""

    root: str
    version: str
    split: str = ""
    scenes: tuple[str, ...] = ()

    def selection_args(self) -> list[str]:
        """``--split S`` or ``--scenes a,b`` for ``unim2ae evaluate``."""
        if self.split:
            return ["--split", self.split]
        return ["--scenes", ",".join(self.scenes)]


@dataclass(frozen=True)
class DetectionLidar:
    """TransFusion-L-SST (``unim2ae finetune --task detection --modalities lidar``), devkit mAP / NDS."""

    name: str = "detection"
    label: str = "3-D detection, LiDAR only (TransFusion-L-SST)"
    needs_lidar: bool = True
    metrics: tuple[str, ...] = ("mAP", "NDS", *TP_METRICS, *(f"AP_{c}" for c in DETECTION_CLASSES))

    def finetune_args(self, *, train: Source, preset: str, init: str, fraction: float, seed: int,
                      gt_database: str = "") -> list[str]:
        """Arguments of a new fine-tuning run (after ``finetune``; the runner adds length and ``--out``)."""
        args = ["--task", "detection", "--modalities", "lidar", "--data", train.root, "--version", train.version,
                "--preset", preset, "--init", init or "none", "--label-fraction", f"{fraction:g}",
                f"--train.seed={seed}"]
        if train.split:
            args += ["--split", train.split]
        if gt_database:
            args += ["--gt-database", gt_database]
        return args

    def evaluate_args(self, run_dir: Path, val: Source, out: Path, eval_config: str = "") -> list[str]:
        """Arguments of ``unim2ae evaluate``; ``eval_config`` a devkit config JSON (``""``: the default one)."""
        return ["--checkpoint", str(run_dir), "--data", val.root, "--version", val.version,
                *val.selection_args(), "--out", str(out), *(["--config", eval_config] if eval_config else [])]

    def write_eval_config(self, path: Path, class_range: float) -> str:
        """A devkit detection config (``detection_cvpr_2019``) with every class range capped at ``class_range`` m,
        written to ``path``; its path."""
        from nuscenes.eval.common.config import config_factory

        cfg = config_factory("detection_cvpr_2019").serialize()
        cfg["class_range"] = {k: min(float(v), class_range) for k, v in cfg["class_range"].items()}
        Path(path).write_text(json.dumps(cfg, indent=1) + "\n")
        return str(path)

    def read_metrics(self, eval_dir: Path) -> dict[str, float]:
        """The devkit's ``metrics_summary.json`` as the paper's columns (x 100)."""
        s = json.loads((Path(eval_dir) / "metrics_summary.json").read_text())
        out = {"mAP": 100 * s["mean_ap"], "NDS": 100 * s["nd_score"]}
        for k, name in _TP_NAMES.items():
            out[name] = 100 * float(s["tp_errors"].get(k, math.nan))
        for c in DETECTION_CLASSES:
            out[f"AP_{c}"] = 100 * float(s["mean_dist_aps"].get(c, math.nan))
        return out


TASKS = {t.name: t for t in (DetectionLidar(),)}
