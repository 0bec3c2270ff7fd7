"""The downstream tasks ``unim2ae reproduce`` can fine-tune and evaluate: one entry per task in :data:`TASKS`.

A task turns (pre-training export, label fraction, seed) into the arguments of its fine-tuning command, and a
finished fine-tuning run into metrics (percent, the paper's units):

- ``detection``: TransFusion-L-SST (LiDAR only), devkit mAP / NDS / TP errors / per-class AP;
- ``detection_fusion`` / ``detection_mmim``: the camera + LiDAR detector with the conv fuser (BEVFusion-SST) or
  the MMIM fuser, the same metrics; two-stage (official ``convert_stage2``): stage 1 is the ``detection`` run of
  the same variant, fraction and seed (``--init stage1=``), the export adds the Swin (and MMIM);
- ``segmentation_camera`` / ``segmentation_fusion`` / ``segmentation_mmim``: BEV map segmentation, camera only or
  camera + LiDAR (conv / MMIM fuser), mIoU and IoU@max per class.

What transfers from a pre-training is what both the export and the task's model hold (:func:`variant_parts`,
``Task.transfers``): a row is n/a only where that is nothing.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from unim2ae.data.segmentation.rasters import SEG_CLASSES
from unim2ae.downstream.detection.classes import DETECTION_CLASSES
from unim2ae.experiments.tables import SEG_CLASS_METRICS, TP_METRICS
from unim2ae.experiments.variants import Variant, random_twin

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


def variant_parts(v: Variant) -> frozenset[str]:
    """The encoders a variant's export holds: ``lidar`` / ``camera`` / ``mmim`` (none for ``scratch``), read from
    its pre-training switches (``model.modalities=...``, ``model.fusion.mmim=false``)."""
    if not v.pretrained:
        return frozenset()
    if "model.modalities=lidar" in v.overrides:
        return frozenset({"lidar"})
    if "model.modalities=camera" in v.overrides:
        return frozenset({"camera"})
    return frozenset({"lidar", "camera"} | (set() if "model.fusion.mmim=false" in v.overrides else {"mmim"}))


def lidar_detector_overrides(overrides: tuple[str, ...]) -> tuple[str, ...]:
    """A variant's model-shape overrides (``Variant.model_overrides``) for the LiDAR-only detector, whose BEV decoder
    reads the LiDAR encoder's tokens: a ``model.lidar.d_model=N`` adds ``model.bev.in_channels=N`` (unless given)."""
    keys = {o.split("=", 1)[0] for o in overrides}
    width = [o.split("=", 1)[1] for o in overrides if o.startswith("model.lidar.d_model=")]
    return (*overrides, *([f"model.bev.in_channels={width[-1]}"] if width and "model.bev.in_channels" not in keys
                          else []))


def _init_args(init: str, stage1: str) -> list[str]:
    sources = [*([f"stage1={stage1}"] if stage1 else []), *([f"encoders={init}"] if init else [])]
    return [a for s in (sources or ["none"]) for a in ("--init", s)]


def _data_args(train: Source, preset: str, fraction: float, seed: int) -> list[str]:
    return ["--data", train.root, "--version", train.version, *(["--split", train.split] if train.split else []),
            "--preset", preset, "--label-fraction", f"{fraction:g}", f"--train.seed={seed}"]


@dataclass(frozen=True)
class DetectionLidar:
    """3-D detection (``unim2ae finetune --task detection``), devkit mAP / NDS: TransFusion-L-SST (``modalities``
    ``lidar``, the default) or the camera + LiDAR detector (``both``, with ``fuser`` conv = BEVFusion-SST or mmim).

    Attributes:
        parts: the encoders of this model that an export can fill.
        stage1_task: the task whose run of the same (variant, fraction, seed) is stage 1 (``--init stage1=``;
            ``""``: none). With it, the export gives only what stage 1 does not hold (camera, MMIM).
    """

    name: str = "detection"
    label: str = "3-D detection, LiDAR only (TransFusion-L-SST)"
    needs_lidar: bool = True
    metrics: tuple[str, ...] = ("mAP", "NDS", *TP_METRICS, *(f"AP_{c}" for c in DETECTION_CLASSES))
    modalities: str = "lidar"
    fuser: str = ""
    parts: frozenset[str] = frozenset({"lidar"})
    stage1_task: str = ""

    def transfers(self, v: Variant) -> frozenset[str]:
        """The pre-trained encoders of ``v`` that end up in this model (directly or through stage 1)."""
        return variant_parts(v) & self.parts

    def loads_export(self, v: Variant) -> bool:
        """Whether the fine-tuning run reads ``v``'s export itself (``--init encoders=``)."""
        direct = self.transfers(v) - ({"lidar"} if self.stage1_task else set())
        return bool(direct)

    def stage1_variant(self, v: Variant) -> str:
        """The variant of the stage-1 run: ``v`` itself, or the scratch model of its shape when ``v`` has no LiDAR
        encoder."""
        return v.name if "lidar" in variant_parts(v) else random_twin(v)

    def keeps_override(self, override: str) -> bool:
        """Whether a budget's fine-tuning override (``a.b=value``) applies to this task's config."""
        return True

    def model_overrides(self, overrides: tuple[str, ...]) -> tuple[str, ...]:
        """A variant's model-shape overrides for this model (the fusion detectors' BEV decoder reads the fused
        channels, the LiDAR-only one the LiDAR width: :func:`lidar_detector_overrides`)."""
        return lidar_detector_overrides(overrides) if self.modalities == "lidar" else overrides

    def finetune_args(self, *, train: Source, preset: str, init: str, fraction: float, seed: int,
                      gt_database: str = "", stage1: str = "") -> list[str]:
        """Arguments of a new fine-tuning run (after ``finetune``; the runner adds length and ``--out``);
        ``init`` the export (``""``: none), ``stage1`` the stage-1 run directory (``""``: none)."""
        args = ["--task", "detection", "--modalities", self.modalities,
                *(["--fuser", self.fuser] if self.fuser else []), *_data_args(train, preset, fraction, seed),
                *_init_args(init, stage1)]
        if gt_database and self.modalities == "lidar":  # the fusion presets never paste objects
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


@dataclass(frozen=True)
class Segmentation:
    """BEV map segmentation (``unim2ae finetune --task segmentation``): camera only (``modalities`` ``camera``) or
    camera + LiDAR with the conv or the MMIM fuser; metrics mIoU and IoU@max per class (percent)."""

    name: str
    label: str
    modalities: str = "camera"
    fuser: str = ""
    parts: frozenset[str] = frozenset({"camera"})
    metrics: tuple[str, ...] = ("mIoU", *SEG_CLASS_METRICS)
    stage1_task: str = ""

    @property
    def needs_lidar(self) -> bool:
        return self.modalities != "camera"

    def transfers(self, v: Variant) -> frozenset[str]:
        return variant_parts(v) & self.parts

    def loads_export(self, v: Variant) -> bool:
        return bool(self.transfers(v))

    def stage1_variant(self, v: Variant) -> str:
        return v.name

    def keeps_override(self, override: str) -> bool:
        """The detection head's settings (``model.head.*``) have no place in a segmentation config."""
        return not override.startswith("model.head.")

    def model_overrides(self, overrides: tuple[str, ...]) -> tuple[str, ...]:
        """A variant's model-shape overrides, as they are (the segmenter reads the LiDAR width from its config)."""
        return overrides

    def finetune_args(self, *, train: Source, preset: str, init: str, fraction: float, seed: int,
                      gt_database: str = "", stage1: str = "") -> list[str]:
        """As :meth:`DetectionLidar.finetune_args`; ``gt_database`` and ``stage1`` are ignored (segmentation never
        pastes objects and has no stage 1)."""
        return ["--task", "segmentation", "--modalities", self.modalities,
                *(["--fuser", self.fuser] if self.fuser else []), *_data_args(train, preset, fraction, seed),
                *_init_args(init, "")]

    def evaluate_args(self, run_dir: Path, val: Source, out: Path, eval_config: str = "") -> list[str]:
        """Arguments of ``unim2ae evaluate`` (the checkpoint's task picks the segmentation metric);
        ``eval_config`` is ignored (a devkit detection config)."""
        return ["--checkpoint", str(run_dir), "--data", val.root, "--version", val.version,
                *val.selection_args(), "--out", str(out)]

    def write_eval_config(self, path: Path, class_range: float) -> str:
        """Nothing to write (detection-only): ``""``."""
        return ""

    def read_metrics(self, eval_dir: Path) -> dict[str, float]:
        """``metrics_summary.json`` of ``unim2ae evaluate`` (``mIoU``, ``<class>/iou@max``, fractions) x 100."""
        s = json.loads((Path(eval_dir) / "metrics_summary.json").read_text())
        out = {"mIoU": 100 * float(s.get("mIoU", math.nan))}
        for c, name in zip(SEG_CLASSES, SEG_CLASS_METRICS):
            out[name] = 100 * float(s.get(f"{c}/iou@max", math.nan))
        return out


_BOTH = frozenset({"lidar", "camera"})
TASKS = {t.name: t for t in (
    DetectionLidar(),
    DetectionLidar("detection_fusion", "3-D detection, camera + LiDAR (BEVFusion-SST, conv fuser)", modalities="both",
                   fuser="conv", parts=_BOTH, stage1_task="detection"),
    DetectionLidar("detection_mmim", "3-D detection, camera + LiDAR (MMIM fuser)", modalities="both", fuser="mmim",
                   parts=_BOTH | {"mmim"}, stage1_task="detection"),
    Segmentation("segmentation_camera", "BEV map segmentation, camera only (BEVFusion-C)"),
    Segmentation("segmentation_fusion", "BEV map segmentation, camera + LiDAR (BEVFusion-SST, conv fuser)",
                 modalities="both", fuser="conv", parts=_BOTH),
    Segmentation("segmentation_mmim", "BEV map segmentation, camera + LiDAR (MMIM fuser)", modalities="both",
                 fuser="mmim", parts=_BOTH | {"mmim"}),
)}
