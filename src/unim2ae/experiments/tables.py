"""The paper's tables as data: rows (a variant fine-tuned at a label fraction), the paper's numbers, the claims.

Implemented: the LiDAR-only detection tables (task ``detection``: TransFusion-L-SST fine-tuned from each
variant's LiDAR encoder), fusion detection (tasks ``detection_fusion`` / ``detection_mmim``: BEVFusion-SST with
the conv or the MMIM fuser) and BEV map segmentation (``segmentation_camera`` / ``segmentation_fusion`` /
``segmentation_mmim``), and tables that are not the paper's: the LiDAR loss of the pre-training, the paper's
against the official code's, judged by detection and by segmentation, the module ablation with the paper's loss,
and the LiDAR encoder's width. The paper's module-ablation, masking-ratio and z-layer tables are fusion (C+L)
detection results; here they are measured with the LiDAR-only detector (only the LiDAR encoder transfers, but each
row is still its own pre-training), so only their directions compare.

A row's ``task`` (default: its table's) lets one table hold the paper's rows of several models (the MMIM row of
the fusion tables is another detector than the conv rows); a claim names the task of each side the same way.

Paper numbers are in percent (mAP, NDS, AP, TP errors, IoU x 100), as the paper prints them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from unim2ae.data.segmentation.rasters import SEG_CLASSES
from unim2ae.downstream.detection.classes import DETECTION_CLASSES
from unim2ae.experiments.variants import VARIANTS

CLASS_SHORT = ("Car", "Truck", "C.V.", "Bus", "Trailer", "Barrier", "Motor", "Bike", "Ped.", "T.C.")
TP_METRICS = ("mATE", "mASE", "mAOE", "mAVE", "mAAE")
CLASS_METRICS = tuple(f"AP_{c}" for c in DETECTION_CLASSES)
SEG_CLASS_METRICS = tuple(f"IoU_{c}" for c in SEG_CLASSES)  # IoU@max per class (percent)


@dataclass(frozen=True)
class Row:
    """One line of a table: ``variant`` fine-tuned on ``fraction`` of the labels.

    Attributes:
        marks: the paper's layout cells left of the metrics (checkmarks, masking ratios, z layers).
        paper: metric -> the paper's number (percent); missing = the paper has none.
        not_applicable: why this row cannot be measured on this task (e.g. nothing transfers); ``""`` = run it.
        task: the downstream task of this row (``""``: the table's).
    """

    label: str
    variant: str
    fraction: float = 1.0
    marks: tuple[str, ...] = ()
    paper: dict[str, float] = field(default_factory=dict)
    not_applicable: str = ""
    task: str = ""


@dataclass(frozen=True)
class Claim:
    """``better`` > ``worse`` on ``metric`` at ``fraction`` (paired by fine-tuning seed); ``better_task`` /
    ``worse_task`` the task of each side (``""``: the table's)."""

    text: str
    better: str
    worse: str
    metric: str = "NDS"
    fraction: float = 1.0
    better_task: str = ""
    worse_task: str = ""


@dataclass(frozen=True)
class Table:
    name: str
    title: str
    task: str
    note: str
    layout: tuple[str, ...]
    metrics: tuple[str, ...]
    rows: tuple[Row, ...]
    claims: tuple[Claim, ...]

    @property
    def runnable_rows(self) -> tuple[Row, ...]:
        return tuple(r for r in self.rows if not r.not_applicable)

    def row_task(self, row: Row) -> str:
        return row.task or self.task

    def claim_tasks(self, claim: Claim) -> tuple[str, str]:
        """The tasks of the ``better`` and the ``worse`` side of ``claim``."""
        return claim.better_task or self.task, claim.worse_task or self.task


def _paper(names: tuple[str, ...], values: tuple[float, ...]) -> dict[str, float]:
    return dict(zip(names, values))


# --------------------------------------------------------------------------- Table 1 (LiDAR rows)
DETECTION = Table(
    name="detection",
    title="3-D detection on the held-out scenes (paper Table: nuScenes val, LiDAR rows)",
    task="detection",
    note="TransFusion-L-SST from scratch vs initialised with the UniM2AE LiDAR encoder, 100 % labels.",
    layout=("Method",),
    metrics=("NDS", "mAP", *TP_METRICS),
    rows=(
        Row("TransFusion-L-SST", "scratch", marks=("TransFusion-L-SST",),
            paper=_paper(("NDS", "mAP", *TP_METRICS), (69.9, 65.0, 28.0, 25.3, 30.1, 24.1, 19.0))),
        Row("+UniM2AE-L", "unim2ae", marks=("TransFusion-L-SST+UniM2AE-L",),
            paper=_paper(("NDS", "mAP", *TP_METRICS), (70.4, 65.7, 28.0, 25.2, 29.5, 23.5, 18.6))),
    ),
    claims=(
        Claim("UniM2AE-L > scratch (NDS, 100 % labels)", "unim2ae", "scratch", "NDS"),
        Claim("UniM2AE-L > scratch (mAP, 100 % labels)", "unim2ae", "scratch", "mAP"),
    ),
)

# --------------------------------------------------------------------------- data efficiency (L rows)
_DE_PAPER = {  # fraction -> (Random, UniM2AE): mAP, NDS, then the ten classes
    0.2: ((44.3, 56.3, 78.8, 41.1, 13.1, 50.7, 18.8, 52.8, 46.1, 17.3, 75.7, 49.1),
          (50.0, 60.0, 81.0, 47.8, 12.0, 57.3, 24.0, 62.3, 51.2, 26.8, 81.4, 55.8)),
    0.4: ((50.9, 60.5, 81.4, 47.6, 13.7, 58.0, 24.5, 61.3, 57.7, 30.1, 80.4, 54.4),
          (52.9, 62.6, 82.7, 49.2, 15.8, 60.1, 23.7, 65.5, 58.4, 31.2, 83.8, 58.9)),
    0.6: ((51.9, 61.7, 82.2, 49.0, 15.6, 61.2, 24.9, 62.9, 56.3, 32.1, 81.6, 53.1),
          (54.7, 63.8, 83.1, 51.0, 17.3, 62.5, 26.9, 65.1, 62.2, 35.7, 83.4, 59.9)),
    0.8: ((52.7, 62.5, 82.3, 49.6, 16.0, 63.3, 25.8, 60.7, 58.6, 31.6, 82.0, 56.7),
          (55.6, 64.6, 83.4, 52.9, 18.2, 64.2, 29.4, 64.7, 63.1, 36.1, 84.5, 58.8)),
    1.0: ((53.6, 63.0, 82.3, 49.8, 16.7, 64.0, 26.2, 60.9, 61.7, 33.0, 82.2, 58.9),
          (55.8, 64.6, 83.3, 51.3, 17.6, 63.7, 28.6, 65.4, 62.8, 40.8, 83.9, 60.3)),
}
_DE_METRICS = ("mAP", "NDS", *CLASS_METRICS)


def _pct(f: float) -> str:
    return f"{round(f * 100)} %"


DATA_EFFICIENCY = Table(
    name="data_efficiency",
    title="Data-efficient detection, LiDAR (paper Table: data efficiency, L rows)",
    task="detection",
    note="Each fraction keeps keyframes by the official rule (timestamp order, index mod 5); every variant of a "
         "fraction trains the same epochs over the same keyframes. The paper's L rows use an anchor-based "
         "detector (Voxel-MAE protocol); here the TransFusion-L-SST of the detection table.",
    layout=("Data amount", "Initialization"),
    metrics=_DE_METRICS,
    rows=tuple(
        Row(f"{_pct(f)} {init}", v, fraction=f, marks=(_pct(f), init), paper=_paper(_DE_METRICS, _DE_PAPER[f][k]))
        for f in sorted(_DE_PAPER) for k, (init, v) in enumerate((("Random", "scratch"), ("UniM2AE", "unim2ae")))
    ),
    claims=tuple(
        Claim(f"pre-trained > scratch at {_pct(f)} labels ({m})", "unim2ae", "scratch", m, f)
        for f in sorted(_DE_PAPER) for m in ("NDS", "mAP")
    ),
)

# --------------------------------------------------------------------------- module ablation
_Y = "\u2713"
MODULE_ABLATION = Table(
    name="module_ablation",
    title="Input modality and interaction space of the pre-training (paper Table: module ablation)",
    task="detection",
    note="The paper fine-tunes a C+L detector; here the LiDAR-only detector, so only the LiDAR encoder of each "
         "pre-training transfers (camera-only pre-training has none: not applicable). The paper's row "
         "'C+L without interaction' combines two uni-modal pre-trainings; here it is one joint C+L pre-training "
         "in the 3-D volume with MMIM off.",
    layout=("Camera", "LiDAR", "BEV", "3D Volume"),
    metrics=("mAP", "NDS"),
    rows=(
        Row("scratch", "scratch", marks=("", "", "", ""), paper={"mAP": 59.0, "NDS": 61.8}),
        Row("camera only", "camera_only", marks=(_Y, "", "", ""), paper={"mAP": 59.7, "NDS": 62.6},
            not_applicable="no LiDAR encoder to transfer into the LiDAR-only detector"),
        Row("LiDAR only", "lidar_only", marks=("", _Y, "", ""), paper={"mAP": 60.1, "NDS": 62.6}),
        Row("C+L, no interaction", "cl_volume_no_mmim", marks=(_Y, _Y, "", ""), paper={"mAP": 60.7, "NDS": 63.1}),
        Row("C+L, BEV", "cl_bev", marks=(_Y, _Y, _Y, ""), paper={"mAP": 62.0, "NDS": 64.3}),
        Row("C+L, 3-D volume (UniM2AE)", "unim2ae", marks=(_Y, _Y, "", _Y), paper={"mAP": 62.8, "NDS": 65.2}),
    ),
    claims=(
        Claim("LiDAR-only pre-training > scratch (NDS)", "lidar_only", "scratch"),
        Claim("C+L pre-training > LiDAR-only (NDS)", "cl_volume_no_mmim", "lidar_only"),
        Claim("MMIM in the volume > no interaction (NDS)", "unim2ae", "cl_volume_no_mmim"),
        Claim("3-D volume > BEV interaction space (NDS)", "unim2ae", "cl_bev"),
        Claim("UniM2AE > scratch (NDS)", "unim2ae", "scratch"),
    ),
)


def _paper_loss_name(name: str) -> str:
    """The paper-loss twin of a pre-training variant (scratch and camera-only, which has no LiDAR loss, stay)."""
    return f"{name}_paper_loss" if f"{name}_paper_loss" in VARIANTS else name


_PAPER_LOSS_FRACTION = 0.2  # where the lidar_loss table measures the paper loss's gain
MODULE_ABLATION_PAPER_LOSS = Table(
    name="module_ablation_paper_loss",
    title="Input modality and interaction space of the pre-training, the paper's LiDAR loss, 20 % labels "
          "(not a paper table)",
    task="detection",
    note="The module-ablation table with the paper's LiDAR loss (Chamfer + occupancy, no point-count term; fidelity "
         "L10) in every pre-training, at the label fraction where the lidar_loss table measures the paper loss's "
         "gain (20 %). The official loss collapses every variant's LiDAR features (docs/reproduce.md); this table "
         "asks which module matters when the pre-training does not. No paper numbers: the paper's module ablation "
         "is at 100 % labels with one loss (the module_ablation table).",
    layout=MODULE_ABLATION.layout,
    metrics=MODULE_ABLATION.metrics,
    rows=tuple(dataclasses.replace(r, variant=_paper_loss_name(r.variant), fraction=_PAPER_LOSS_FRACTION, paper={})
               for r in MODULE_ABLATION.rows),
    claims=tuple(dataclasses.replace(c, text=c.text.replace("(NDS)", f"({m})"), better=_paper_loss_name(c.better),
                                     worse=_paper_loss_name(c.worse), metric=m, fraction=_PAPER_LOSS_FRACTION)
                 for c in MODULE_ABLATION.claims for m in ("NDS", "mAP")),
)

MASKING_RATIO = Table(
    name="masking_ratio",
    title="Masking ratio of the pre-training (paper Table: masking ratio)",
    task="detection",
    note="Paper: C+L detection; here the LiDAR-only detector.",
    layout=("Camera", "LiDAR"),
    metrics=("mAP", "NDS"),
    rows=(
        Row("60/60", "mask_60_60", marks=("60 %", "60 %"), paper={"mAP": 63.6, "NDS": 66.5}),
        Row("70/70", "mask_70_70", marks=("70 %", "70 %"), paper={"mAP": 64.2, "NDS": 67.3}),
        Row("75/70", "unim2ae", marks=("75 %", "70 %"), paper={"mAP": 64.5, "NDS": 67.3}),
        Row("80/80", "mask_80_80", marks=("80 %", "80 %"), paper={"mAP": 63.3, "NDS": 66.4}),
    ),
    claims=(
        Claim("masks 75/70 > 60/60 (NDS)", "unim2ae", "mask_60_60"),
        Claim("masks 75/70 > 80/80 (NDS)", "unim2ae", "mask_80_80"),
    ),
)

Z_LAYERS = Table(
    name="z_layers",
    title="Layers of the volume along z (paper Table: z layers)",
    task="detection",
    note="Paper: C+L detection (and FLOPs / GPU memory, not measured here); here the LiDAR-only detector. "
         "1 z layer is the BEV variant of the module ablation.",
    layout=("Z-layers",),
    metrics=("NDS", "mAP"),
    rows=(
        Row("1", "cl_bev", marks=("1",), paper={"NDS": 56.6, "mAP": 54.9}),
        Row("2", "unim2ae", marks=("2",), paper={"NDS": 58.3, "mAP": 55.0}),
        Row("4", "z4", marks=("4",), paper={"NDS": 58.2, "mAP": 55.0}),
        Row("8", "z8", marks=("8",), paper={"NDS": 58.4, "mAP": 55.0}),
    ),
    claims=(Claim("2 z layers > 1 (BEV) (NDS)", "unim2ae", "cl_bev"),),
)

# --------------------------------------------------------------------------- Table 1 (C+L rows)
_DET = ("NDS", "mAP", *TP_METRICS)
_FUSION_NOTE = ("BEVFusion-SST (conv fuser) and, for the \u2020 row, the detector with the MMIM fuser. Both follow the "
                "two-stage recipe (official convert_stage2): stage 1 is this variant's LiDAR-only detector of the "
                "detection table (same fraction and seed), stage 2 adds the camera branch: scratch = a random Swin, "
                "UniM2AE = the pre-trained Swin (and MMIM). The MMIM fuser from scratch is not a paper row: the "
                "control that separates the fuser from its pre-training. 100 % labels.")
DETECTION_FUSION = Table(
    name="detection_fusion",
    title="3-D detection, camera + LiDAR (paper Table: nuScenes val, C+L rows)",
    task="detection_fusion",
    note=_FUSION_NOTE,
    layout=("Method",),
    metrics=_DET,
    rows=(
        Row("BEVFusion-SST", "scratch", marks=("BEVFusion-SST",),
            paper=_paper(_DET, (71.5, 68.2, 27.8, 25.3, 30.2, 23.6, 18.9))),
        Row("+UniM2AE", "unim2ae", marks=("BEVFusion-SST+UniM2AE",),
            paper=_paper(_DET, (71.9, 68.4, 27.2, 25.2, 28.8, 23.2, 18.7))),
        Row("MMIM fuser, scratch", "scratch", marks=("MMIM fuser, scratch (control)",), task="detection_mmim"),
        Row("+UniM2AE\u2020 (MMIM)", "unim2ae", marks=("BEVFusion-SST+UniM2AE\u2020",), task="detection_mmim",
            paper=_paper(_DET, (72.7, 69.7, 26.9, 25.2, 27.3, 23.2, 18.9))),
    ),
    claims=(
        Claim("UniM2AE > scratch, BEVFusion-SST (NDS)", "unim2ae", "scratch", "NDS"),
        Claim("UniM2AE > scratch, BEVFusion-SST (mAP)", "unim2ae", "scratch", "mAP"),
        Claim("UniM2AE\u2020 (pre-trained MMIM) > BEVFusion-SST scratch (NDS)", "unim2ae", "scratch", "NDS",
              better_task="detection_mmim"),
        Claim("UniM2AE\u2020 (pre-trained MMIM) > UniM2AE with the conv fuser (NDS)", "unim2ae", "unim2ae", "NDS",
              better_task="detection_mmim"),
        Claim("UniM2AE\u2020 (pre-trained MMIM) > the MMIM fuser from scratch (NDS)", "unim2ae", "scratch", "NDS",
              better_task="detection_mmim", worse_task="detection_mmim"),
    ),
)

# --------------------------------------------------------------------------- BEV map segmentation
_SEG = (*SEG_CLASS_METRICS, "mIoU")
SEGMENTATION = Table(
    name="segmentation",
    title="BEV map segmentation (paper Table: nuScenes val, BEV map segmentation)",
    task="segmentation_camera",
    note="IoU (%) at the best threshold per class (0.35 ... 0.65, chosen on the evaluated scenes, as official), "
         "pooled over every cell of the held-out keyframes; mIoU their mean. Camera rows: BEVFusion (camera only) "
         "from scratch vs the pre-trained Swin (UniM2AE-C); C+L rows: BEVFusion-SST (conv fuser) from scratch vs "
         "the pre-trained Swin and LiDAR encoder, and the \u2020 row with the MMIM fuser and the pre-trained MMIM. "
         "The MMIM fuser from scratch (random Swin, LiDAR encoder and MMIM) is not a paper row: the control that "
         "separates the fuser from its pre-training. 100 % labels.",
    layout=("Method", "Modality"),
    metrics=_SEG,
    rows=(
        Row("BEVFusion-C", "scratch", marks=("BEVFusion-C", "C"),
            paper=_paper(_SEG, (78.2, 48.0, 53.5, 40.4, 45.3, 41.7, 51.2))),
        Row("+UniM2AE-C", "unim2ae", marks=("BEVFusion-C+UniM2AE-C", "C"),
            paper=_paper(_SEG, (79.5, 50.5, 54.9, 42.4, 47.3, 42.9, 52.9))),
        Row("BEVFusion-SST", "scratch", marks=("BEVFusion-SST", "C+L"), task="segmentation_fusion",
            paper=_paper(_SEG, (84.9, 59.2, 66.3, 48.7, 56.0, 52.7, 61.3))),
        Row("+UniM2AE", "unim2ae", marks=("BEVFusion-SST+UniM2AE", "C+L"), task="segmentation_fusion",
            paper=_paper(_SEG, (85.1, 59.7, 66.6, 48.7, 56.0, 52.6, 61.4))),
        Row("MMIM fuser, scratch", "scratch", marks=("MMIM fuser, scratch (control)", "C+L"), task="segmentation_mmim"),
        Row("+UniM2AE\u2020 (MMIM)", "unim2ae", marks=("BEVFusion-SST+UniM2AE\u2020", "C+L"), task="segmentation_mmim",
            paper=_paper(_SEG, (88.7, 67.4, 72.9, 59.0, 59.0, 59.7, 67.8))),
    ),
    claims=(
        Claim("UniM2AE-C > scratch, camera only (mIoU)", "unim2ae", "scratch", "mIoU"),
        Claim("UniM2AE > scratch, BEVFusion-SST (mIoU)", "unim2ae", "scratch", "mIoU",
              better_task="segmentation_fusion", worse_task="segmentation_fusion"),
        Claim("UniM2AE\u2020 (pre-trained MMIM) > BEVFusion-SST scratch (mIoU)", "unim2ae", "scratch", "mIoU",
              better_task="segmentation_mmim", worse_task="segmentation_fusion"),
        Claim("UniM2AE\u2020 (pre-trained MMIM) > the MMIM fuser from scratch (mIoU)", "unim2ae", "scratch", "mIoU",
              better_task="segmentation_mmim", worse_task="segmentation_mmim"),
    ),
)

# --------------------------------------------------------------------------- LiDAR loss (not a paper table)
_LOSS_ROWS = (("none (scratch)", "scratch"), ("official: occupancy + point count + Chamfer", "unim2ae"),
              ("paper: occupancy + Chamfer", "unim2ae_paper_loss"))  # (layout cell, variant)
LIDAR_LOSS = Table(
    name="lidar_loss",
    title="LiDAR reconstruction loss of the pre-training: the official code's vs the paper's (not a paper table)",
    task="detection",
    note="The paper's LiDAR loss is Chamfer + occupancy; the official code adds a smooth-L1 term on each masked "
         "voxel's point count (fidelity L10). Both pre-trainings are otherwise the UniM2AE row; the LiDAR-only "
         "detector of the detection table, the fractions of the data-efficiency table. No paper numbers: the "
         "paper reports one loss.",
    layout=("Data amount", "Pre-training loss"),
    metrics=("mAP", "NDS"),
    rows=tuple(
        Row(f"{_pct(f)} {loss}", v, fraction=f, marks=(_pct(f), loss)) for f in (0.2, 1.0) for loss, v in _LOSS_ROWS
    ),
    claims=tuple(
        c for f in (0.2, 1.0) for c in (
            Claim(f"paper-loss pre-training > scratch at {_pct(f)} labels (mAP)", "unim2ae_paper_loss", "scratch",
                  "mAP", f),
            Claim(f"paper-loss pre-training > scratch at {_pct(f)} labels (NDS)", "unim2ae_paper_loss", "scratch",
                  "NDS", f),
            Claim(f"paper loss > official loss at {_pct(f)} labels (mAP)", "unim2ae_paper_loss", "unim2ae", "mAP", f),
        )
    ),
)

_SEG_MODELS = (("BEVFusion-C", "C", "segmentation_camera"), ("BEVFusion-SST", "C+L", "segmentation_fusion"),
               ("MMIM fuser", "C+L", "segmentation_mmim"))  # (layout cell, modality, task)
LIDAR_LOSS_SEGMENTATION = Table(
    name="lidar_loss_segmentation",
    title="LiDAR reconstruction loss of the pre-training, BEV map segmentation (not a paper table)",
    task="segmentation_fusion",
    note="The pre-trainings of the LiDAR-loss table, fine-tuned for BEV map segmentation with the three models of "
         "the segmentation table: camera only (the pre-trained Swin: the LiDAR loss reaches it only through the "
         "joint pre-training), BEVFusion-SST (conv fuser: the Swin and the LiDAR encoder) and the MMIM fuser (the "
         "Swin, the LiDAR encoder and MMIM); scratch = the same model from random weights. 100 % labels.",
    layout=("Model", "Modality", "Pre-training loss"),
    metrics=_SEG,
    rows=tuple(Row(f"{model}, {loss}", v, marks=(model, modality, loss), task=task)
               for model, modality, task in _SEG_MODELS for loss, v in _LOSS_ROWS),
    claims=(
        Claim("paper-loss pre-training > scratch, BEVFusion-SST (mIoU)", "unim2ae_paper_loss", "scratch", "mIoU"),
        Claim("paper loss > official loss, BEVFusion-SST (mIoU)", "unim2ae_paper_loss", "unim2ae", "mIoU"),
        *(c for model, _, task in _SEG_MODELS if task != "segmentation_fusion" for c in (
            Claim(f"paper-loss pre-training > scratch, {model} (mIoU)", "unim2ae_paper_loss", "scratch", "mIoU",
                  better_task=task, worse_task=task),
            Claim(f"paper loss > official loss, {model} (mIoU)", "unim2ae_paper_loss", "unim2ae", "mIoU",
                  better_task=task, worse_task=task),
        )),
    ),
)

# --------------------------------------------------------------------------- LiDAR width (not a paper table)
_WIDTH_FRACTION = _PAPER_LOSS_FRACTION  # the paper loss's gain is measured at 20 % labels
# (phrase, layout cell, scratch variant, pre-trained variant)
_WIDTH_ROWS = (("the preset's width", "preset", "scratch", "unim2ae_paper_loss"),
               ("width 64", "64", "scratch_lidar64", "unim2ae_paper_loss_lidar64"))
LIDAR_WIDTH = Table(
    name="lidar_width",
    title="Width of the LiDAR encoder, judged by fine-tuning, 20 % labels (not a paper table)",
    task="detection",
    note="Is the model too small for pre-training to help? The scratch and the paper-loss UniM2AE rows of the "
         "lidar_loss table at the preset's LiDAR width (32 for tiny / small, 128 for paper) and at width 64 (the "
         "VFE's last layer and the SST tokens 64 wide, the feed-forward layer 128: twice the tiny and small "
         "presets', half the paper preset's), given to the pre-training, the fine-tuning and the frozen probe "
         "alike. The LiDAR-only detector, 20 % labels. No paper numbers.",
    layout=("LiDAR width", "Initialization"),
    metrics=("mAP", "NDS"),
    rows=tuple(Row(f"{phrase}, {init}", v, fraction=_WIDTH_FRACTION, marks=(cell, init))
               for phrase, cell, scratch, pre in _WIDTH_ROWS for init, v in (("Random", scratch), ("UniM2AE", pre))),
    claims=(
        *(Claim(f"paper-loss pre-training > scratch at {phrase} ({m})", pre, scratch, m, _WIDTH_FRACTION)
          for phrase, _, scratch, pre in _WIDTH_ROWS for m in ("NDS", "mAP")),
        *(Claim(f"width 64 > the preset's width, {init} (NDS)", wide, narrow, "NDS", _WIDTH_FRACTION)
          for init, narrow, wide in zip(("scratch", "paper-loss pre-training"), _WIDTH_ROWS[0][2:],
                                        _WIDTH_ROWS[1][2:])),
    ),
)

TABLES: dict[str, Table] = {t.name: t for t in (
    DETECTION, DATA_EFFICIENCY, MODULE_ABLATION, MASKING_RATIO, Z_LAYERS, DETECTION_FUSION, SEGMENTATION, LIDAR_LOSS,
    LIDAR_LOSS_SEGMENTATION, MODULE_ABLATION_PAPER_LOSS, LIDAR_WIDTH)}


def table(name: str) -> Table:
    if name not in TABLES:
        raise ValueError(f"unknown table {name!r}; known: {', '.join(TABLES)}")
    return TABLES[name]
