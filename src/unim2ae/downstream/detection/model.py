"""The 3-D detectors of the paper: TransFusion-L-SST (UniM²AE-L when initialised from pre-training), BEVFusion-SST
(UniM²AE) and UniM²AE w/MMIM. One arrow per call, as the official fine-tuning models (official-downstream §3-§6)::

    LiDAR:  points -> LidarEncoder.encode (DynamicVFE, SST encoder; the pre-training modules)
            -> tokens_to_bev [B, C, X, Y] (or the volume [B, C, X, Y, Z] for MMIM) -> 3 attached convs (2-D / 3-D)
    camera: images -> Swin-T (the pre-training MaskedSwin, dense, stages /8 /16 /32) -> GeneralizedLSSFPN
            -> DepthLSSTransform (the LiDAR depth image + 118 depth bins, BEV pooling) -> [B, 80, X, Y] (or Z = 2)
    fuse:   LiDAR only: nothing | ConvFuser(cat camera, LiDAR) | VolumeDeblock x 2 -> MMIM -> DeblockFusion
    then:   SECOND + SECONDFPN [B, 384, X/4, Y/4] -> TransFusion head -> Hungarian targets + losses

The encoders' parameters are named as in :class:`~unim2ae.models.unim2ae.UniM2AE` (``lidar.vfe.*``,
``lidar.encoder.*``, ``camera.*``, ``mmim.*``), so a pre-training export loads by name whatever the grid.

Axis names: ``B`` batch, ``N`` cameras, ``C`` channels, ``X, Y, Z`` BEV / volume axes (x-major), ``Q`` proposals.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import nn

from unim2ae.data.batch import Batch
from unim2ae.downstream.bev import AttachedConvs, BEVDecoder, BEVDecoderConfig, tokens_to_bev, tokens_to_volume
from unim2ae.downstream.camera.config import LSSConfig
from unim2ae.downstream.camera.depth_lss import DepthLSSTransform
from unim2ae.downstream.camera.fpn import GeneralizedLSSFPN
from unim2ae.downstream.detection.box_coder import BoxCoder
from unim2ae.downstream.detection.head import TransFusionHead, TransFusionHeadConfig
from unim2ae.downstream.detection.losses import OFFICIAL_CODE_WEIGHTS, transfusion_losses
from unim2ae.downstream.detection.outputs import Detections, TransFusionOutput
from unim2ae.downstream.fuser import ConvFuser, DeblockFusion, VolumeDeblock
from unim2ae.losses import weighted_sum
from unim2ae.models.camera.config import CameraConfig
from unim2ae.models.camera.swin import MaskedSwin
from unim2ae.models.counts import parameter_counts
from unim2ae.models.fusion.config import FusionConfig
from unim2ae.models.fusion.mmim import MMIM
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


def detection_camera_paper() -> CameraConfig:
    """Swin-T, dense, with the stage 2-4 outputs (/8, /16, /32 at 192/384/768) for the FPN, drop-path 0.2 (§5.2)."""
    return dataclasses.replace(CameraConfig.paper(), out_stages=(1, 2, 3), drop_path=0.2)


@dataclass(frozen=True)
class DetectorConfig:
    """The whole detector. ``post_center_range`` is the official +-61.2 m (the grid +- 7.2 m) x [-10, 10] m.

    ``modalities="lidar"`` is TransFusion-L-SST (pillars: one z cell). ``"both"`` adds the camera path
    (``camera`` -> ``camera_neck`` channels -> ``vtransform``) and a ``fuser``: ``"conv"`` (BEVFusion-SST: pillars,
    ConvFuser to ``fused_channels``) or ``"mmim"`` (UniM²AE w/MMIM: two z cells in both modalities, 3-D attached
    convs, volume deblocks to ``fusion.volume_dim``, MMIM, DeblockFusion to ``fused_channels``). The camera fields
    are unused by the LiDAR-only detector.
    """

    lidar: LidarConfig = field(default_factory=detection_lidar_paper)
    attached_convs: int = 3
    attached_bn_momentum: float = 0.01  # the attached convs' and the MMIM deblock_fusion's BatchNorm (official)
    bev: BEVDecoderConfig = field(default_factory=BEVDecoderConfig.paper)
    head: TransFusionHeadConfig = field(default_factory=TransFusionHeadConfig.paper)
    post_center_range: tuple[float, float, float, float, float, float] = (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0)
    code_weights: tuple[float, ...] = OFFICIAL_CODE_WEIGHTS
    loss_bbox_weight: float = 0.25
    min_radius: int = 2
    gaussian_overlap: float = 0.1
    loss_weights: DetectionLossWeights = field(default_factory=DetectionLossWeights)
    modalities: Literal["lidar", "both"] = "lidar"
    fuser: Literal["conv", "mmim"] = "conv"
    camera: CameraConfig = field(default_factory=detection_camera_paper)
    camera_neck: int = 256
    vtransform: LSSConfig = field(default_factory=LSSConfig.paper)
    fusion: FusionConfig = field(default_factory=FusionConfig.paper)
    fused_channels: int = 128

    def __post_init__(self) -> None:
        Z = self.lidar.grid.grid_size[2]
        if self.modalities == "lidar" or self.fuser == "conv":
            if Z != 1:
                raise ValueError(f"DetectorConfig: this detector needs pillars (one z cell), got grid "
                                 f"{self.lidar.grid.grid_size}")
        elif Z != 2 or not self.vtransform.keep_z or self.vtransform.grid.grid_size[2] != 2:
            raise ValueError("DetectorConfig: the MMIM detector needs two z cells in the LiDAR grid and a keep_z "
                             f"view transform with two z bins, got {self.lidar.grid.grid_size} and "
                             f"{self.vtransform.grid.grid_size} (keep_z={self.vtransform.keep_z})")
        bev_in = self.lidar.d_model if self.modalities == "lidar" else self.fused_channels
        if self.bev.in_channels != bev_in:
            raise ValueError(f"DetectorConfig: bev.in_channels {self.bev.in_channels} != {bev_in} (the "
                             f"{'LiDAR width' if self.modalities == 'lidar' else 'fused channels'})")
        X, Y, _ = self.lidar.grid.grid_size
        f = self.bev.out_size_factor
        if X % f or Y % f:
            raise ValueError(f"DetectorConfig: grid {X} x {Y} is not divisible by the BEV stride {f}")
        if self.modalities == "both":
            if tuple(self.vtransform.grid.grid_size[:2]) != (X, Y) or self.vtransform.downsample != 1:
                raise ValueError(f"DetectorConfig: the camera BEV grid {self.vtransform.grid.grid_size} must cover the "
                                 f"LiDAR grid {self.lidar.grid.grid_size} cell for cell")
            if not self.camera.out_stages:
                raise ValueError("DetectorConfig: the camera path needs camera.out_stages (e.g. (1, 2, 3))")

    @property
    def coder(self) -> BoxCoder:
        return BoxCoder(self.lidar.grid, self.bev.out_size_factor, self.post_center_range)

    @classmethod
    def paper(cls) -> DetectorConfig:
        return cls()

    @classmethod
    def tiny(cls) -> DetectorConfig:
        """Same structure, CPU-sized: 128 x 128 pillars, narrow SECOND, a 20-query head on 32 x 32 cells; BatchNorm
        momentum 0.1 everywhere (see :func:`detection_lidar_tiny`); tiny camera path for the fusion variants."""
        return cls(
            lidar=detection_lidar_tiny(),
            attached_bn_momentum=0.1,
            bev=dataclasses.replace(BEVDecoderConfig.tiny(), bn_momentum=0.1),
            head=TransFusionHeadConfig.tiny(),
            post_center_range=(-32.8, -32.8, -10.0, 32.8, 32.8, 10.0),
            camera=dataclasses.replace(CameraConfig.tiny(), out_stages=(1, 2, 3)),
            camera_neck=16,
            vtransform=LSSConfig.tiny(),
            fusion=FusionConfig.tiny(),
            fused_channels=32,
        )


FUSERS = ("conv", "mmim")


def with_camera(cfg: DetectorConfig, fuser: str) -> DetectorConfig:
    """The fusion detector built on the LiDAR-only ``cfg`` (same LiDAR encoder widths, decoder and head):
    ``"conv"`` = BEVFusion-SST (``bevfusion_sst.yaml``), ``"mmim"`` = UniM²AE w/MMIM (``unim2ae_MMIM.yaml``: the
    LiDAR voxels and the camera z bins halved to two z cells, 3-D attached convs)."""
    if fuser not in FUSERS:
        raise ValueError(f"with_camera: unknown fuser {fuser!r}; known: {FUSERS}")
    g = cfg.lidar.grid
    lo, hi = g.point_cloud_range[2], g.point_cloud_range[5]
    lidar = cfg.lidar
    vt = cfg.vtransform
    if fuser == "mmim":
        lidar = dataclasses.replace(lidar, voxel_size=(*lidar.voxel_size[:2], (hi - lo) / 2))
        vg = vt.grid
        vt = dataclasses.replace(vt, keep_z=True, grid=type(vg)(vg.point_cloud_range, (
            *vg.voxel_size[:2], (vg.point_cloud_range[5] - vg.point_cloud_range[2]) / 2)))
    return dataclasses.replace(cfg, modalities="both", fuser=fuser, lidar=lidar, vtransform=vt,
                               bev=dataclasses.replace(cfg.bev, in_channels=cfg.fused_channels))


@dataclass(frozen=True)
class DetectionOutput:
    """Attributes: loss (scalar fp32, weighted sum of ``terms``); terms (named, unweighted); matched_iou
    (detached, logged); head: the head's predictions (decode with :meth:`Detector.predict`)."""

    loss: torch.Tensor
    terms: dict[str, torch.Tensor]
    matched_iou: torch.Tensor
    head: TransFusionOutput


class Detector(nn.Module):
    """``forward(batch) -> DetectionOutput`` (training: needs ``batch.boxes`` / ``batch.labels``);
    :meth:`detect` -> one :class:`Detections` per sample."""

    def __init__(self, cfg: DetectorConfig):
        super().__init__()
        self.cfg = cfg
        self.grid = cfg.lidar.grid
        self.coder = cfg.coder
        self.lidar = LidarEncoder(cfg.lidar)
        volume = cfg.modalities == "both" and cfg.fuser == "mmim"
        self.attached = AttachedConvs(cfg.lidar.d_model, cfg.attached_convs, dims=3 if volume else 2,
                                      bn_momentum=cfg.attached_bn_momentum)
        if cfg.modalities == "both":
            self.camera = MaskedSwin(cfg.camera)
            self.camera_neck = GeneralizedLSSFPN(tuple(cfg.camera.stage_dim(s) for s in cfg.camera.out_stages),
                                                 cfg.camera_neck)
            self.vtransform = DepthLSSTransform(dataclasses.replace(cfg.vtransform, in_channels=cfg.camera_neck))
            C_cam = cfg.vtransform.out_channels
            if cfg.fuser == "conv":
                self.fuser = ConvFuser(cfg.vtransform.bev_channels, cfg.lidar.d_model, cfg.fused_channels)
            else:
                f = cfg.fusion
                self.deblock_lidar = VolumeDeblock(cfg.lidar.d_model, f.volume_dim, f.norm_groups)
                self.deblock_camera = VolumeDeblock(C_cam, f.volume_dim, f.norm_groups)
                self.mmim = MMIM(f, 2)
                self.deblock_fusion = DeblockFusion(f.volume_dim, 1, cfg.fused_channels,
                                                    bn_momentum=cfg.attached_bn_momentum)  # official 0.01
        self.decoder = BEVDecoder(cfg.bev)
        self.head = TransFusionHead(cfg.head, cfg.bev.out_channels_total, self.coder)
        self.loss_weights = dataclasses.asdict(cfg.loss_weights)

    # ---- the figure, one arrow per call ----------------------------------------------------------
    def forward(self, batch: Batch) -> DetectionOutput:
        out = self.head(self.decoder(self.features(batch)))
        losses = self.losses(out, batch)
        return DetectionOutput(weighted_sum(losses.terms, self.loss_weights), losses.terms, losses.matched_iou, out)

    @torch.no_grad()
    def detect(self, batch: Batch) -> list[Detections]:
        """Boxes in the key LiDAR frame of each sample (official score rule, no NMS, post-centre range)."""
        return self.head.predict(self.head(self.decoder(self.features(batch))))

    def features(self, batch: Batch) -> torch.Tensor:
        """The BEV map the decoder reads, ``[B, C, X, Y]``: the LiDAR map, or both modalities fused."""
        lidar = self.attached(self.lidar_map(batch))
        if self.cfg.modalities == "lidar":
            return lidar
        return self.fuse(lidar, self.camera_map(batch))

    def fuse(self, lidar: torch.Tensor, camera: torch.Tensor) -> torch.Tensor:
        """The two modality maps (volumes for MMIM) -> the fused ``[B, fused_channels, X, Y]``."""
        if self.cfg.fuser == "conv":
            return self.fuser(camera, lidar)
        fused_lidar, fused_camera = self.mmim([self.deblock_lidar(lidar), self.deblock_camera(camera)])
        return self.deblock_fusion(fused_lidar, fused_camera)

    # ---- steps -----------------------------------------------------------------------------------
    def lidar_map(self, batch: Batch) -> torch.Tensor:
        """Points -> SST encoder tokens -> dense ``[B, C, X, Y]`` (``[B, C, X, Y, Z]`` for MMIM), zeros where empty."""
        tokens = self.lidar.encode(batch.points, batch.batch_idx, batch.batch_size)
        scatter = tokens_to_bev if self.grid.grid_size[2] == 1 else tokens_to_volume
        return scatter(tokens.feats, tokens.coords_bzyx, self.grid.grid_size, batch.batch_size)

    def camera_map(self, batch: Batch) -> torch.Tensor:
        """Images ``[B, N, 3, H, W]`` -> Swin-T (dense) -> FPN -> DepthLSS with the LiDAR depth image ->
        ``[B, C_cam, X, Y]`` (``[B, C_cam, X, Y, Z]`` with ``keep_z``)."""
        B, N = batch.images.shape[:2]
        if N == 0:
            raise ValueError("Detector: the fusion detector needs camera images (data.load_images=true)")
        feats = self.camera_neck(self.camera(batch.images.flatten(0, 1)).features)  # [B*N, C, fH, fW]
        feats = feats.view(B, N, *feats.shape[1:])
        return self.vtransform(feats, batch.points[:, :3], batch.batch_idx, batch.lidar2img)

    def losses(self, out: TransFusionOutput, batch: Batch):
        if len(batch.boxes) != batch.batch_size:
            raise ValueError(f"Detector: training needs GT boxes for all {batch.batch_size} samples "
                             f"(got {len(batch.boxes)}); use a DetectionDataset")
        c = self.cfg
        return transfusion_losses(out, batch.boxes, batch.labels, self.coder, c.code_weights, c.loss_bbox_weight,
                                  min_radius=c.min_radius, gaussian_overlap=c.gaussian_overlap)

    def parameter_counts(self) -> dict[str, int]:
        """Parameters per component (:func:`unim2ae.models.counts.parameter_counts`)."""
        return parameter_counts(self)
