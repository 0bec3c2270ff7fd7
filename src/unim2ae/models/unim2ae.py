"""UniM2AE pre-training model: the two branches joined through the unified 3-D volume (paper Fig. 2).

``forward`` reads like the figure: voxelize + mask + encode + decode (LiDAR), mask + encode (camera)
-> both to the volume -> MMIM -> back to tokens -> heads / pixel decoder -> named losses -> one
weighted sum. The order of the LiDAR side is the official one (SST decoder before the volume,
reference §0.1); see docs/fidelity.md F-rows for every difference.

Axis names: ``B`` batch, ``Ncam`` cameras, ``N`` decoder voxels, ``h, w`` the camera stride-32 grid.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import nn

from unim2ae.config import to_dict
from unim2ae.data.batch import Batch
from unim2ae.losses import weighted_sum
from unim2ae.models.camera.branch import CameraBranch
from unim2ae.models.camera.config import CameraConfig
from unim2ae.models.camera.losses import camera_reconstruction_loss
from unim2ae.models.camera.swin import CameraEncoding
from unim2ae.models.fusion.camera_volume import CameraToVolume
from unim2ae.models.fusion.config import FusionConfig
from unim2ae.models.fusion.lidar_volume import LidarToVolume
from unim2ae.models.fusion.mmim import MMIM
from unim2ae.models.fusion.to_tokens import VolumeToImage, volume_to_voxels
from unim2ae.models.lidar.branch import LidarBranch, LidarDecoderOutput
from unim2ae.models.lidar.config import LidarConfig
from unim2ae.models.lidar.heads import LidarHeads, LidarPredictions
from unim2ae.models.lidar.losses import LIDAR_LOSS_NAMES, lidar_losses

CAMERA_LOSS_NAMES: tuple[str, ...] = ("camera_pixel",)


@dataclass(frozen=True)
class LossWeights:
    """Weight of every named loss term (official: all 1, reference §7)."""

    lidar_occupancy: float = 1.0
    lidar_num_points: float = 1.0
    lidar_chamfer_src: float = 1.0
    lidar_chamfer_dst: float = 1.0
    camera_pixel: float = 1.0


@dataclass(frozen=True)
class UniM2AEConfig:
    """The whole pre-training model. ``modalities`` and ``fusion.mmim`` / ``fusion.volume_z`` give the
    paper's ablations (single-modality pre-training, MMIM off, BEV = 1 z layer)."""

    lidar: LidarConfig = field(default_factory=LidarConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    modalities: Literal["both", "lidar", "camera"] = "both"
    loss_weights: LossWeights = field(default_factory=LossWeights)

    @property
    def use_lidar(self) -> bool:
        return self.modalities in ("both", "lidar")

    @property
    def use_camera(self) -> bool:
        return self.modalities in ("both", "camera")

    @property
    def loss_names(self) -> tuple[str, ...]:
        return (LIDAR_LOSS_NAMES if self.use_lidar else ()) + (CAMERA_LOSS_NAMES if self.use_camera else ())


@dataclass(frozen=True)
class PretrainOutput:
    """Attributes:
    loss: scalar fp32, the weighted sum of ``terms``.
    terms: named scalar loss terms (unweighted).
    lidar: decoder voxels with their visible / masked / fake partition and targets (None: no LiDAR).
    lidar_predictions: heads on the fused volume at the decoder voxels.
    camera_mask: ``(B*Ncam, h*w)`` bool, True = removed patch (None: no camera).
    camera_pred: ``(B*Ncam, h*w, p*p*3)`` pixel predictions (norm-pix space when enabled).
    """

    loss: torch.Tensor
    terms: dict[str, torch.Tensor]
    lidar: LidarDecoderOutput | None = None
    lidar_predictions: LidarPredictions | None = None
    camera_mask: torch.Tensor | None = None
    camera_pred: torch.Tensor | None = None


@dataclass(frozen=True)
class CameraState:
    encoding: CameraEncoding
    grid: torch.Tensor  # (B*Ncam, C_enc, h, w): visible tokens + mask tokens
    images: torch.Tensor  # (B*Ncam, 3, H, W)


class UniM2AE(nn.Module):
    def __init__(self, cfg: UniM2AEConfig):
        super().__init__()
        self.cfg = cfg
        f = cfg.fusion
        lidar_grid = cfg.lidar.grid
        self.volume_grid = f.volume_grid(lidar_grid)
        if cfg.use_lidar:
            self.lidar = LidarBranch(cfg.lidar)
            # the heads read the fused volume (official ReconstructionHead in_channels = 192)
            self.lidar.heads = LidarHeads(f.volume_dim, cfg.lidar.num_chamfer_points, cfg.lidar.occupancy_prior)
            self.lidar_to_volume = LidarToVolume(cfg.lidar.d_model, f.volume_dim, f.norm_groups, lidar_grid,
                                                 self.volume_grid)
        if cfg.use_camera:
            self.camera = CameraBranch(cfg.camera)
            self.camera_to_volume = CameraToVolume(f, cfg.camera.out_dim, self.volume_grid, f.camera_grid(lidar_grid))
            self.volume_to_image = VolumeToImage(f.volume_dim, cfg.camera.out_dim, self.volume_grid)
        self.mmim = MMIM(f, int(cfg.use_lidar) + int(cfg.use_camera)) if f.mmim else None
        self.loss_weights = {k: v for k, v in to_dict(cfg.loss_weights).items() if k in cfg.loss_names}

    # ---- the figure, one arrow per call ------------------------------------------------------
    def forward(self, batch: Batch, generator: torch.Generator | None = None) -> PretrainOutput:
        """``batch`` from :func:`unim2ae.data.batch.collate`; ``generator`` seeds every mask."""
        lidar = self.encode_lidar(batch, generator) if self.cfg.use_lidar else None
        camera = self.encode_camera(batch, generator) if self.cfg.use_camera else None
        volumes = self.to_volume(batch, lidar, camera)
        volumes = self.interact(volumes)
        terms: dict[str, torch.Tensor] = {}
        lidar_pred = camera_pred = None
        if lidar is not None:
            lidar_pred = self.lidar.heads(self.volume_to_lidar_tokens(volumes["lidar"], lidar))
            terms |= lidar_losses(lidar_pred, lidar.targets, lidar.fake, lidar.masked)
        if camera is not None:
            camera_pred = self.camera.decoder(self.volume_to_camera_tokens(volumes["camera"], batch, camera))
            terms["camera_pixel"] = self.camera_loss(camera_pred, camera)
        return PretrainOutput(
            loss=weighted_sum(terms, self.loss_weights),
            terms=terms,
            lidar=lidar,
            lidar_predictions=lidar_pred,
            camera_mask=camera.encoding.mask if camera is not None else None,
            camera_pred=camera_pred,
        )

    # ---- steps -------------------------------------------------------------------------------
    def encode_lidar(self, batch: Batch, generator=None) -> LidarDecoderOutput:
        """Voxelize -> mask (+ fake voxels) -> SST encoder (visible) -> SST decoder (all, mask tokens)."""
        return self.lidar.encode_decode(batch.points, batch.batch_idx, batch.batch_size, generator)

    def encode_camera(self, batch: Batch, generator=None) -> CameraState:
        """Mask the stride-32 grid -> masked Swin over visible patches -> full grid with mask tokens."""
        images = batch.images.flatten(0, 1)
        mask = self.camera.random_mask(images, generator)
        enc = self.camera.encoder(images, mask)
        return CameraState(enc, self.camera.grid(enc.tokens, enc.mask, enc.grid_hw), images)

    def to_volume(self, batch: Batch, lidar: LidarDecoderOutput | None, camera: CameraState | None):
        """Both modalities into the unified volume ``[B, C_vol, X, Y, Z]``."""
        volumes = {}
        if lidar is not None:
            volumes["lidar"] = self.lidar_to_volume(lidar.feats, lidar.coords_bzyx, batch.batch_size)
        if camera is not None:
            volumes["camera"] = self.camera_to_volume(camera.grid, batch.lidar2img, batch.image_size)
        return volumes

    def interact(self, volumes: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """MMIM over the modality volumes (levels in the order LiDAR, camera as official)."""
        if self.mmim is None:
            return volumes
        names = list(volumes)
        return dict(zip(names, self.mmim([volumes[n] for n in names])))

    def volume_to_lidar_tokens(self, volume: torch.Tensor, lidar: LidarDecoderOutput) -> torch.Tensor:
        return volume_to_voxels(volume, lidar.coords_bzyx, self.cfg.lidar.grid, self.volume_grid)

    def volume_to_camera_tokens(self, volume: torch.Tensor, batch: Batch, camera: CameraState) -> torch.Tensor:
        return self.volume_to_image(volume, batch.lidar2img, batch.image_size, camera.grid)

    def camera_loss(self, pred: torch.Tensor, camera: CameraState) -> torch.Tensor:
        c = self.cfg.camera
        return camera_reconstruction_loss(pred, camera.images, camera.encoding.mask, c.stride, c.norm_pix_loss,
                                          c.norm_pix_eps)

    # ---- introspection -----------------------------------------------------------------------
    def parameter_counts(self) -> dict[str, int]:
        """Parameters per component (the top two levels of the module tree)."""
        counts: dict[str, int] = {}
        for name, p in self.named_parameters():
            parts = name.split(".")
            key = ".".join(parts[:2]) if parts[0] in ("lidar", "camera") else parts[0]
            counts[key] = counts.get(key, 0) + p.numel()
        return counts


def replace_config(cfg: UniM2AEConfig, **changes) -> UniM2AEConfig:
    return dataclasses.replace(cfg, **changes)
