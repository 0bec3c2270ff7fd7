"""TransFusion-L-SST (UniM²AE-L when initialised from pre-training): the LiDAR-only 3-D detector.

One arrow per call, as in the official ``sstv2.yaml`` (official-downstream §3-§4)::

    points -> LidarEncoder.encode (pillars, DynamicVFE, SST encoder; the pre-training modules)
           -> tokens_to_bev [B, C, X, Y] (x-major, official recover_bev) -> 3 attached convs
           -> SECOND + SECONDFPN [B, 384, X/4, Y/4] -> TransFusion head -> Hungarian targets + losses

The LiDAR encoder's parameters are named ``lidar.vfe.*`` and ``lidar.encoder.*`` exactly as in
:class:`~unim2ae.models.unim2ae.UniM2AE`, so a pre-training export loads with no renaming whatever the grid.

Axis names: ``B`` batch, ``C`` channels, ``X, Y`` BEV axes (x-major), ``Q`` proposals.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import nn

from unim2ae.data.batch import Batch
from unim2ae.downstream.bev import AttachedConvs, BEVDecoder, BEVDecoderConfig, tokens_to_bev
from unim2ae.downstream.detection.box_coder import BoxCoder
from unim2ae.downstream.detection.head import TransFusionHead, TransFusionHeadConfig
from unim2ae.downstream.detection.losses import OFFICIAL_CODE_WEIGHTS, transfusion_losses
from unim2ae.downstream.detection.outputs import Detections, TransFusionOutput
from unim2ae.losses import weighted_sum
from unim2ae.models.lidar.config import LidarConfig
from unim2ae.models.lidar.encoder import LidarEncoder

DETECTION_LOSS_NAMES: tuple[str, ...] = ("det_heatmap", "det_cls", "det_bbox")


@dataclass(frozen=True)
class DetectionLossWeights:
    """Weight of each named detection term (official: all 1; the L1 term carries its 0.25 inside)."""

    det_heatmap: float = 1.0
    det_cls: float = 1.0
    det_bbox: float = 1.0


def detection_lidar_paper() -> LidarConfig:
    """The official fine-tuning LiDAR encoder (``sstv2.yaml``, §3.1-§3.4): dynamic pillars 0.15 x 0.15 x 8 m over
    +-54 m (720 x 720 x 1), DynamicVFE 5 -> 64 -> 128, SST v2 8 blocks of d 128, 8 heads, FFN 256, windows
    16 x 16 shifted by 8, at most 250 voxels per window in training and 256 in eval (the official ``drop_info``; a
    16 x 16 pillar window holds 256). The pre-training fields (masking, decoder, heads) are unused by the detector."""
    return dataclasses.replace(
        LidarConfig.paper(), point_cloud_range=(-54.0, -54.0, -5.0, 54.0, 54.0, 3.0), voxel_size=(0.15, 0.15, 8.0),
        max_window_tokens=(250, 256),
    )


def detection_lidar_tiny() -> LidarConfig:
    """The tiny pre-training encoder (same widths, so tiny exports load) on pillars of 0.4 x 0.4 x 8 m over
    +-25.6 m (128 x 128 x 1); BatchNorm momentum 0.1 so that the running statistics of a run of a few hundred
    CPU steps settle (the official 0.01 needs thousands of iterations; the weights do not depend on it)."""
    return dataclasses.replace(
        LidarConfig.tiny(), point_cloud_range=(-25.6, -25.6, -5.0, 25.6, 25.6, 3.0), voxel_size=(0.4, 0.4, 8.0),
        bn_momentum=0.1,
    )


@dataclass(frozen=True)
class DetectorConfig:
    """The whole detector. ``post_center_range`` is the official +-61.2 m (the grid +- 7.2 m) x [-10, 10] m."""

    lidar: LidarConfig = field(default_factory=detection_lidar_paper)
    attached_convs: int = 3
    attached_bn_momentum: float = 0.01
    bev: BEVDecoderConfig = field(default_factory=BEVDecoderConfig.paper)
    head: TransFusionHeadConfig = field(default_factory=TransFusionHeadConfig.paper)
    post_center_range: tuple[float, float, float, float, float, float] = (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0)
    code_weights: tuple[float, ...] = OFFICIAL_CODE_WEIGHTS
    loss_bbox_weight: float = 0.25
    min_radius: int = 2
    gaussian_overlap: float = 0.1
    loss_weights: DetectionLossWeights = field(default_factory=DetectionLossWeights)
    modalities: Literal["lidar"] = "lidar"

    def __post_init__(self) -> None:
        if self.lidar.grid.grid_size[2] != 1:
            raise ValueError(f"DetectorConfig: the LiDAR-only detector needs pillars (one z cell), got grid "
                             f"{self.lidar.grid.grid_size}")
        if self.bev.in_channels != self.lidar.d_model:
            raise ValueError(f"DetectorConfig: bev.in_channels {self.bev.in_channels} != lidar.d_model "
                             f"{self.lidar.d_model}")
        X, Y, _ = self.lidar.grid.grid_size
        f = self.bev.out_size_factor
        if X % f or Y % f:
            raise ValueError(f"DetectorConfig: grid {X} x {Y} is not divisible by the BEV stride {f}")

    @property
    def coder(self) -> BoxCoder:
        return BoxCoder(self.lidar.grid, self.bev.out_size_factor, self.post_center_range)

    @classmethod
    def paper(cls) -> DetectorConfig:
        return cls()

    @classmethod
    def tiny(cls) -> DetectorConfig:
        """Same structure, CPU-sized: 128 x 128 pillars, narrow SECOND, a 20-query head on 32 x 32 cells; BatchNorm
        momentum 0.1 everywhere (see :func:`detection_lidar_tiny`)."""
        return cls(
            lidar=detection_lidar_tiny(),
            attached_bn_momentum=0.1,
            bev=dataclasses.replace(BEVDecoderConfig.tiny(), bn_momentum=0.1),
            head=TransFusionHeadConfig.tiny(),
            post_center_range=(-32.8, -32.8, -10.0, 32.8, 32.8, 10.0),
        )


@dataclass(frozen=True)
class DetectionOutput:
    """Attributes: loss (scalar fp32, weighted sum of ``terms``); terms (named, unweighted); matched_iou
    (detached, logged); head: the head's predictions (decode with :meth:`TransFusionL.predict`)."""

    loss: torch.Tensor
    terms: dict[str, torch.Tensor]
    matched_iou: torch.Tensor
    head: TransFusionOutput


class TransFusionL(nn.Module):
    """``forward(batch) -> DetectionOutput`` (training: needs ``batch.boxes`` / ``batch.labels``);
    :meth:`detect` -> one :class:`Detections` per sample."""

    def __init__(self, cfg: DetectorConfig):
        super().__init__()
        self.cfg = cfg
        self.grid = cfg.lidar.grid
        self.coder = cfg.coder
        self.lidar = LidarEncoder(cfg.lidar)
        self.attached = AttachedConvs(cfg.lidar.d_model, cfg.attached_convs, dims=2,
                                      bn_momentum=cfg.attached_bn_momentum)
        self.decoder = BEVDecoder(cfg.bev)
        self.head = TransFusionHead(cfg.head, cfg.bev.out_channels_total, self.coder)
        self.loss_weights = dataclasses.asdict(cfg.loss_weights)

    # ---- the figure, one arrow per call ----------------------------------------------------------
    def forward(self, batch: Batch) -> DetectionOutput:
        out = self.head(self.decoder(self.attached(self.bev(batch))))
        losses = self.losses(out, batch)
        return DetectionOutput(weighted_sum(losses.terms, self.loss_weights), losses.terms, losses.matched_iou, out)

    @torch.no_grad()
    def detect(self, batch: Batch) -> list[Detections]:
        """Boxes in the key LiDAR frame of each sample (official score rule, no NMS, post-centre range)."""
        return self.head.predict(self.head(self.decoder(self.attached(self.bev(batch)))))

    # ---- steps -----------------------------------------------------------------------------------
    def bev(self, batch: Batch) -> torch.Tensor:
        """Points -> SST encoder tokens at every pillar -> dense ``[B, C, X, Y]`` (zeros at empty pillars)."""
        tokens = self.lidar.encode(batch.points, batch.batch_idx, batch.batch_size)
        return tokens_to_bev(tokens.feats, tokens.coords_bzyx, self.grid.grid_size, batch.batch_size)

    def losses(self, out: TransFusionOutput, batch: Batch):
        if len(batch.boxes) != batch.batch_size:
            raise ValueError(f"TransFusionL: training needs GT boxes for all {batch.batch_size} samples "
                             f"(got {len(batch.boxes)}); use a DetectionDataset")
        c = self.cfg
        return transfusion_losses(out, batch.boxes, batch.labels, self.coder, c.code_weights, c.loss_bbox_weight,
                                  min_radius=c.min_radius, gaussian_overlap=c.gaussian_overlap)

    def parameter_counts(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for name, p in self.named_parameters():
            parts = name.split(".")
            key = ".".join(parts[:2]) if parts[0] == "lidar" else parts[0]
            counts[key] = counts.get(key, 0) + p.numel()
        return counts
