"""The BEV map-segmentation models of the paper (official-downstream §6, §7.1). One arrow per call::

    camera: images -> Swin-T (dense, stages /8 /16 /32) -> GeneralizedLSSFPN -> LSSTransform (no LiDAR depth)
            -> [B, 80, X, Y] (Z folded into C; [B, 80, X, Y, Z] for MMIM)
    LiDAR:  points -> LidarEncoder.encode (DynamicVFE, SST; 0.2 m pillars over +-51.2 m, 512 x 512)
            -> [B, 128, X, Y] (or the volume for MMIM) -> 3 attached convs
    fuse:   camera only: nothing | ConvFuser(cat camera, LiDAR) | VolumeDeblock x 2 -> MMIM -> DeblockFusion
    decode: camera only: GeneralizedResNet + LSSFPN -> [B, 256, 128, 128]
            | SECOND + SECONDFPN -> [B, 384, 128, 128] (0.8 m cells over +-51.2 m either way)
    head:   BEVSegmentationHead (grid_sample to the 200 x 200 raster, convs, 6 logits) -> focal loss per class

Encoders are named as in pre-training and in :class:`~unim2ae.downstream.detection.model.Detector` (``camera.*``,
``lidar.vfe.*``, ``lidar.encoder.*``, ``mmim.*``), so a pre-training export loads by name.

Axis names: ``B`` batch, ``N`` cameras, ``C`` channels, ``K`` classes, ``X, Y, Z`` BEV / volume cells (x-major),
``X', Y'`` raster cells.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import nn

from unim2ae.data.batch import Batch
from unim2ae.data.segmentation.rasters import OFFICIAL_GRID, SEG_CLASSES, MapGrid
from unim2ae.downstream.bev import AttachedConvs, BEVDecoder, BEVDecoderConfig, tokens_to_bev, tokens_to_volume
from unim2ae.downstream.camera.config import LSSConfig
from unim2ae.downstream.camera.fpn import GeneralizedLSSFPN
from unim2ae.downstream.camera.lss import LSSTransform
from unim2ae.downstream.detection.model import detection_camera_paper, detection_lidar_tiny
from unim2ae.downstream.fuser import ConvFuser, DeblockFusion, VolumeDeblock
from unim2ae.downstream.segmentation.decoder import ResNetDecoder, ResNetDecoderConfig
from unim2ae.downstream.segmentation.head import BEVSegmentationHead
from unim2ae.downstream.segmentation.losses import loss_names, segmentation_losses
from unim2ae.geometry.voxel_grid import VoxelGrid
from unim2ae.losses import weighted_sum
from unim2ae.models.camera.config import CameraConfig
from unim2ae.models.camera.swin import MaskedSwin
from unim2ae.models.counts import parameter_counts
from unim2ae.models.fusion.config import FusionConfig
from unim2ae.models.fusion.mmim import MMIM
from unim2ae.models.lidar.config import LidarConfig
from unim2ae.models.lidar.encoder import LidarEncoder

SEG_RANGE = (-51.2, -51.2, -10.0, 51.2, 51.2, 10.0)  # the official seg xbound / ybound and zbound (camera)


def segmentation_camera_paper() -> CameraConfig:
    """The detection Swin-T (dense, stages /8 /16 /32) with the segmentation configs' drop-path 0.3 (§7.1)."""
    return dataclasses.replace(detection_camera_paper(), drop_path=0.3)


def segmentation_lidar_paper() -> LidarConfig:
    """``fusion-sst.yaml``: dynamic pillars 0.2 x 0.2 x 8 m over +-51.2 m (512 x 512 x 1), the detection SST
    (8 blocks of d 128) with its window cap 250 / 256."""
    return dataclasses.replace(LidarConfig.paper(), point_cloud_range=(-51.2, -51.2, -5.0, 51.2, 51.2, 3.0),
                               voxel_size=(0.2, 0.2, 8.0), max_window_tokens=(250, 256))


def segmentation_fusion_lss() -> LSSConfig:
    """LSSTransform of ``fusion-sst.yaml``: 0.1 m cells over +-51.2 m (1024 x 1024), one z bin, downsample 2 ->
    ``[B, 80, 512, 512]`` (the LiDAR grid)."""
    return LSSConfig(grid=VoxelGrid(SEG_RANGE, (0.1, 0.1, 20.0)), downsample=2)


def _halve_z(lidar: LidarConfig) -> LidarConfig:
    lo, hi = lidar.point_cloud_range[2], lidar.point_cloud_range[5]
    return dataclasses.replace(lidar, voxel_size=(*lidar.voxel_size[:2], (hi - lo) / 2))


def _mmim_lss(vt: LSSConfig, z_bins: int) -> LSSConfig:
    g = vt.grid
    z = (g.point_cloud_range[5] - g.point_cloud_range[2]) / z_bins
    return dataclasses.replace(vt, keep_z=True, grid=VoxelGrid(g.point_cloud_range, (*g.voxel_size[:2], z)))


@dataclass(frozen=True)
class SegmentationLossWeights:
    """Weight of each named term (official: 1 each, summed)."""

    seg_drivable_area: float = 1.0
    seg_ped_crossing: float = 1.0
    seg_walkway: float = 1.0
    seg_stop_line: float = 1.0
    seg_carpark_area: float = 1.0
    seg_divider: float = 1.0


@dataclass(frozen=True)
class SegmentationConfig:
    """The whole segmentation model.

    ``modalities="camera"`` (``camera-bev256d2.yaml``): camera path -> ``resnet`` decoder. ``"both"``: adds the LiDAR
    encoder and a ``fuser``: ``"conv"`` (``fusion-sst.yaml``: ConvFuser to ``fused_channels``) or ``"mmim"``
    (``unim2ae_MMIM.yaml``: two z cells in both modalities, 3-D attached convs, volume deblocks, MMIM, DeblockFusion);
    then the ``bev`` decoder (SECOND + SECONDFPN). Fields of the unused path are ignored. ``output_grid`` is the
    raster the head predicts (that of the ground truth).
    """

    modalities: Literal["camera", "both"] = "camera"
    fuser: Literal["conv", "mmim"] = "conv"
    camera: CameraConfig = field(default_factory=segmentation_camera_paper)
    camera_neck: int = 256
    vtransform: LSSConfig = field(default_factory=LSSConfig.segmentation_camera)
    resnet: ResNetDecoderConfig = field(default_factory=ResNetDecoderConfig.paper)
    lidar: LidarConfig = field(default_factory=segmentation_lidar_paper)
    attached_convs: int = 3
    attached_bn_momentum: float = 0.01
    bev: BEVDecoderConfig = field(default_factory=BEVDecoderConfig.paper)
    fusion: FusionConfig = field(default_factory=FusionConfig.paper)
    fused_channels: int = 128
    output_grid: MapGrid = OFFICIAL_GRID
    classes: tuple[str, ...] = SEG_CLASSES
    focal_gamma: float = 2.0
    head_bn_momentum: float = 0.1
    loss_weights: SegmentationLossWeights = field(default_factory=SegmentationLossWeights)

    def __post_init__(self) -> None:
        vt = self.vtransform
        if self.modalities not in ("camera", "both") or self.fuser not in ("conv", "mmim"):
            raise ValueError(f"SegmentationConfig: modalities {self.modalities!r} / fuser {self.fuser!r} unknown "
                             "(camera|both, conv|mmim)")
        if not self.camera.out_stages:
            raise ValueError("SegmentationConfig: the camera path needs camera.out_stages (e.g. (1, 2, 3))")
        if set(dataclasses.asdict(self.loss_weights)) != set(loss_names(self.classes)):
            raise ValueError(f"SegmentationConfig: loss_weights {sorted(dataclasses.asdict(self.loss_weights))} do "
                             f"not name the terms of the classes {self.classes}")
        XY = self.camera_bev_size
        if self.modalities == "camera":
            if vt.keep_z or self.resnet.in_channels != vt.bev_channels:
                raise ValueError(f"SegmentationConfig: the camera-only decoder reads [B, {vt.bev_channels}, X, Y] "
                                 f"(no keep_z), got resnet.in_channels {self.resnet.in_channels}, keep_z {vt.keep_z}")
            return
        if self.bev.in_channels != self.fused_channels:
            raise ValueError(f"SegmentationConfig: bev.in_channels {self.bev.in_channels} != fused_channels "
                             f"{self.fused_channels}")
        X, Y, Z = self.lidar.grid.grid_size
        if XY != (X, Y):
            raise ValueError(f"SegmentationConfig: the camera BEV ({XY} after downsample) must cover the LiDAR grid "
                             f"{(X, Y)} cell for cell")
        if self.fuser == "conv" and (Z != 1 or vt.keep_z):
            raise ValueError(f"SegmentationConfig: ConvFuser needs pillars (one z cell) and no keep_z, got "
                             f"{self.lidar.grid.grid_size}, keep_z {vt.keep_z}")
        if self.fuser == "mmim":
            z_cam = vt.grid.grid_size[2] // vt.downsample
            if Z != 2 or not vt.keep_z or z_cam != 2:
                raise ValueError(f"SegmentationConfig: MMIM needs two z cells in the LiDAR grid and a keep_z camera "
                                 f"volume of two z cells, got {Z} and {z_cam} (keep_z={vt.keep_z})")

    # ---- derived geometry --------------------------------------------------------------------------------
    @property
    def camera_bev_size(self) -> tuple[int, int]:
        """``(X, Y)`` of the view transform's output (after its downsample)."""
        X, Y, _ = self.vtransform.grid.grid_size
        return X // self.vtransform.downsample, Y // self.vtransform.downsample

    @property
    def decoder_grid(self) -> VoxelGrid:
        """The grid of the decoder output, the head's input (official 128 x 128 cells of 0.8 m over +-51.2 m)."""
        if self.modalities == "camera":
            f = self.vtransform.downsample * self.resnet.out_stride
            return self.vtransform.grid.scaled((f, f, 1.0))
        f = float(self.bev.out_size_factor)
        return self.lidar.grid.scaled((f, f, 1.0))

    @property
    def decoder_channels(self) -> int:
        return self.resnet.out_channels if self.modalities == "camera" else self.bev.out_channels_total

    # ---- presets -----------------------------------------------------------------------------------------
    @classmethod
    def paper(cls, modalities: str = "camera", fuser: str = "conv") -> SegmentationConfig:
        """``camera``: UniM²AE-C (``camera-bev256d2.yaml``); ``both`` + ``conv``: ``fusion-sst.yaml``; ``both`` +
        ``mmim``: ``unim2ae_MMIM.yaml`` (LSS 0.1 m with four 5 m z bins, Conv3d downsample -> 512 x 512 x 2)."""
        if modalities == "camera":
            return cls()
        if fuser == "conv":
            return cls(modalities="both", fuser="conv", vtransform=segmentation_fusion_lss())
        return cls(modalities="both", fuser="mmim", vtransform=_mmim_lss(segmentation_fusion_lss(), 4),
                   lidar=_halve_z(segmentation_lidar_paper()))

    @classmethod
    def tiny(cls, modalities: str = "camera", fuser: str = "conv") -> SegmentationConfig:
        """CPU-sized, same structure: 128 x 352 images, the tiny Swin and LSS (8 depth bins, 8 channels), the tiny
        LiDAR encoder (0.4 m pillars over +-25.6 m), a +-25 m raster at 0.5 m (100 x 100); BN momentum 0.1."""
        base = dict(camera=dataclasses.replace(CameraConfig.tiny(), out_stages=(1, 2, 3)), camera_neck=16,
                    output_grid=MapGrid((-25.0, 25.0), (-25.0, 25.0), 0.5), attached_bn_momentum=0.1,
                    bev=dataclasses.replace(BEVDecoderConfig.tiny(), bn_momentum=0.1), fusion=FusionConfig.tiny(),
                    fused_channels=32, lidar=detection_lidar_tiny())
        vt = LSSConfig.tiny()
        if modalities == "camera":  # 0.4 m (128 x 128) -> downsample 2 -> 64 x 64 of 0.8 m, as official
            return cls(vtransform=dataclasses.replace(vt, downsample=2), resnet=ResNetDecoderConfig.tiny(), **base)
        fine = dataclasses.replace(vt, grid=VoxelGrid(vt.grid.point_cloud_range, (0.2, 0.2, 20.0)), downsample=2)
        if fuser == "conv":
            return cls(modalities="both", fuser="conv", vtransform=fine, **base)
        return cls(modalities="both", fuser="mmim", vtransform=_mmim_lss(fine, 4),
                   **{**base, "lidar": _halve_z(detection_lidar_tiny())})


@dataclass(frozen=True)
class SegmentationOutput:
    """Attributes: loss (scalar fp32, weighted sum of ``terms``); terms (named, unweighted, fp32); logits
    ``[B, K, X', Y']`` (x-major, the raster grid)."""

    loss: torch.Tensor
    terms: dict[str, torch.Tensor]
    logits: torch.Tensor


def batch_masks(batch: Batch) -> torch.Tensor:
    """The ground-truth rasters of a batch, ``[B, K, X', Y']`` bool (``batch.masks``)."""
    masks = batch.masks
    if masks is None:
        raise ValueError("Segmenter: training needs the ground-truth map rasters (batch.masks [B, 6, X, Y] bool, "
                         "from unim2ae.data.segmentation.MapGroundTruth); pass masks= or use a segmentation dataset")
    return masks


class Segmenter(nn.Module):
    """``forward(batch, masks=None) -> SegmentationOutput`` (``masks`` default ``batch.masks``);
    :meth:`predict` -> per-class probabilities ``[B, K, X', Y']``."""

    def __init__(self, cfg: SegmentationConfig):
        super().__init__()
        self.cfg = cfg
        self.camera = MaskedSwin(cfg.camera)
        self.camera_neck = GeneralizedLSSFPN(tuple(cfg.camera.stage_dim(s) for s in cfg.camera.out_stages),
                                             cfg.camera_neck)
        self.vtransform = LSSTransform(dataclasses.replace(cfg.vtransform, in_channels=cfg.camera_neck))
        if cfg.modalities == "camera":
            self.decoder = ResNetDecoder(cfg.resnet)
        else:
            self.grid = cfg.lidar.grid
            volume = cfg.fuser == "mmim"
            self.lidar = LidarEncoder(cfg.lidar)
            self.attached = AttachedConvs(cfg.lidar.d_model, cfg.attached_convs, dims=3 if volume else 2,
                                          bn_momentum=cfg.attached_bn_momentum)
            if cfg.fuser == "conv":
                self.fuser = ConvFuser(cfg.vtransform.bev_channels, cfg.lidar.d_model, cfg.fused_channels)
            else:
                f = cfg.fusion
                self.deblock_lidar = VolumeDeblock(cfg.lidar.d_model, f.volume_dim, f.norm_groups)
                self.deblock_camera = VolumeDeblock(cfg.vtransform.out_channels, f.volume_dim, f.norm_groups)
                self.mmim = MMIM(f, 2)
                self.deblock_fusion = DeblockFusion(f.volume_dim, 1, cfg.fused_channels)
            self.decoder = BEVDecoder(cfg.bev)
        self.head = BEVSegmentationHead(cfg.decoder_channels, cfg.decoder_grid, cfg.output_grid, len(cfg.classes),
                                        cfg.head_bn_momentum)
        self.loss_weights = dataclasses.asdict(cfg.loss_weights)

    # ---- the figure, one arrow per call ----------------------------------------------------------------
    def forward(self, batch: Batch, masks: torch.Tensor | None = None) -> SegmentationOutput:
        logits = self.head(self.decoder(self.features(batch)))
        masks = batch_masks(batch) if masks is None else masks
        terms = segmentation_losses(logits, masks.to(logits.device), self.cfg.classes, self.cfg.focal_gamma)
        return SegmentationOutput(weighted_sum(terms, self.loss_weights), terms, logits)

    @torch.no_grad()
    def predict(self, batch: Batch) -> torch.Tensor:
        """``[B, K, X', Y']`` fp32 class probabilities (sigmoid of the logits; threshold with :class:`MapIoU`)."""
        return torch.sigmoid(self.head(self.decoder(self.features(batch))).float())

    def features(self, batch: Batch) -> torch.Tensor:
        """The BEV map the decoder reads, ``[B, C, X, Y]``: the camera map, or both modalities fused."""
        camera = self.camera_map(batch)
        if self.cfg.modalities == "camera":
            return camera
        lidar = self.attached(self.lidar_map(batch))
        if self.cfg.fuser == "conv":
            return self.fuser(camera, lidar)
        fused_lidar, fused_camera = self.mmim([self.deblock_lidar(lidar), self.deblock_camera(camera)])
        return self.deblock_fusion(fused_lidar, fused_camera)

    # ---- steps -----------------------------------------------------------------------------------------
    def camera_map(self, batch: Batch) -> torch.Tensor:
        """Images ``[B, N, 3, H, W]`` -> Swin-T (dense) -> FPN -> LSS -> ``[B, C_cam, X, Y]`` (``[B, C, X, Y, Z]``
        with ``keep_z``)."""
        B, N = batch.images.shape[:2]
        if N == 0:
            raise ValueError("Segmenter: the segmentation models need camera images (data.load_images=true)")
        feats = self.camera_neck(self.camera(batch.images.flatten(0, 1)).features)  # [B*N, C, fH, fW]
        return self.vtransform(feats.view(B, N, *feats.shape[1:]), batch.lidar2img)

    def lidar_map(self, batch: Batch) -> torch.Tensor:
        """Points -> SST encoder tokens -> dense ``[B, C, X, Y]`` (``[B, C, X, Y, Z]`` for MMIM), zeros where empty."""
        tokens = self.lidar.encode(batch.points, batch.batch_idx, batch.batch_size)
        scatter = tokens_to_bev if self.grid.grid_size[2] == 1 else tokens_to_volume
        return scatter(tokens.feats, tokens.coords_bzyx, self.grid.grid_size, batch.batch_size)

    def parameter_counts(self) -> dict[str, int]:
        """Parameters per component (:func:`unim2ae.models.counts.parameter_counts`)."""
        return parameter_counts(self)
