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
from unim2ae.models.camera.config import CameraConfig
from unim2ae.models.camera.decoder import PixelDecoder
from unim2ae.models.camera.losses import camera_reconstruction_loss
from unim2ae.models.camera.masking import MaskTokenGrid, random_grid_mask
from unim2ae.models.camera.swin import CameraEncoding, MaskedSwin
from unim2ae.models.counts import parameter_counts
from unim2ae.models.fusion.camera_volume import CameraToVolume
from unim2ae.models.fusion.config import FusionConfig
from unim2ae.models.fusion.lidar_volume import LidarToVolume
from unim2ae.models.fusion.mmim import MMIM
from unim2ae.models.fusion.to_tokens import VolumeToImage, volume_to_voxels
from unim2ae.models.lidar.config import LidarConfig
from unim2ae.models.lidar.encoder import LidarEncoder, LidarTokens
from unim2ae.models.lidar.heads import LidarHeads, LidarPredictions
from unim2ae.models.lidar.losses import LIDAR_LOSS_NAMES, lidar_losses
from unim2ae.models.lidar.sst import SSTDecoder
from unim2ae.models.lidar.targets import VoxelTargets, voxel_targets
from unim2ae.ops.scatter import scatter_to_volume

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
class LidarDecoderOutput:
    """The SST decoder over all decoder voxels (real voxels in input order, then fakes), with targets.

    Attributes:
        feats: ``(N, C)`` SST decoder tokens.
        coords_bzyx: ``(N, 4)`` int64 decoder voxels.
        visible / masked / fake: ``(N,)`` bool partition.
        targets: ground truth aligned with the ``N`` voxels (fakes: count 0, all padding).
        encoder: the encoder tokens (at the visible voxels) and the voxels they come from.
    """

    feats: torch.Tensor
    coords_bzyx: torch.Tensor
    visible: torch.Tensor
    masked: torch.Tensor
    fake: torch.Tensor
    targets: VoxelTargets
    encoder: LidarTokens

    @property
    def batch_size(self) -> int:
        return self.encoder.batch_size

    def volume(self, grid_xyz: tuple[int, int, int]) -> torch.Tensor:
        """Decoder tokens in a dense ``[B, C, X, Y, Z]`` volume (zeros where there is no voxel)."""
        return scatter_to_volume(self.feats, self.coords_bzyx, grid_xyz, self.batch_size)


@dataclass(frozen=True)
class CameraState:
    """The masked camera encoder's output on the full grid."""

    encoding: CameraEncoding
    grid: torch.Tensor  # (B*Ncam, C_enc, h, w): visible tokens + mask tokens
    images: torch.Tensor  # (B*Ncam, 3, H, W)


@dataclass(frozen=True)
class Volumes:
    """The unified volumes ``[B, C_vol, X, Y, Z]`` of each modality (None where the model has none).

    MMIM takes them as levels in the order LiDAR, camera (official)."""

    lidar: torch.Tensor | None = None
    camera: torch.Tensor | None = None

    def levels(self) -> list[torch.Tensor]:
        return [v for v in (self.lidar, self.camera) if v is not None]

    def with_levels(self, levels: list[torch.Tensor]) -> Volumes:
        """The same modalities holding ``levels`` (in :meth:`levels` order)."""
        it = iter(levels)
        return Volumes(lidar=next(it) if self.lidar is not None else None,
                       camera=next(it) if self.camera is not None else None)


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


class UniM2AE(nn.Module):
    """Encoders (``lidar``: VFE + SST encoder, ``camera``: masked Swin-T) reusable downstream; the
    pre-training decoders, heads and volume transforms around them, each built once."""

    def __init__(self, cfg: UniM2AEConfig):
        super().__init__()
        self.cfg = cfg
        f = cfg.fusion
        lidar_grid = cfg.lidar.grid
        self.volume_grid = f.volume_grid(lidar_grid)
        if cfg.use_lidar:
            self.lidar = LidarEncoder(cfg.lidar)
            self.lidar_decoder = SSTDecoder(cfg.lidar)
            self.lidar_to_volume = LidarToVolume(cfg.lidar.d_model, f.volume_dim, f.norm_groups, lidar_grid,
                                                 self.volume_grid)
            # the heads read the fused volume (official ReconstructionHead in_channels = 192)
            self.lidar_heads = LidarHeads(f.volume_dim, cfg.lidar.num_chamfer_points, cfg.lidar.occupancy_prior)
        if cfg.use_camera:
            self.camera = MaskedSwin(cfg.camera)
            self.camera_grid = MaskTokenGrid(cfg.camera.out_dim, cfg.camera.mask_token_std)
            self.camera_to_volume = CameraToVolume(f, cfg.camera.out_dim, self.volume_grid, f.camera_grid(lidar_grid))
            self.volume_to_image = VolumeToImage(f.volume_dim, cfg.camera.out_dim, self.volume_grid)
            self.camera_decoder = PixelDecoder(cfg.camera)
        self.mmim = MMIM(f, int(cfg.use_lidar) + int(cfg.use_camera)) if f.mmim else None
        self.loss_weights = {k: v for k, v in to_dict(cfg.loss_weights).items() if k in cfg.loss_names}

    # ---- the figure, one arrow per call ------------------------------------------------------
    def forward(self, batch: Batch, generator: torch.Generator | None = None) -> PretrainOutput:
        """``batch`` from :func:`unim2ae.data.batch.collate`; ``generator`` seeds every mask."""
        lidar = self.encode_lidar(batch, generator) if self.cfg.use_lidar else None
        camera = self.encode_camera(batch, generator) if self.cfg.use_camera else None
        volumes = self.interact(self.to_volume(batch, lidar, camera))
        terms: dict[str, torch.Tensor] = {}
        lidar_pred = camera_pred = None
        if lidar is not None:
            lidar_pred = self.lidar_heads(self.volume_to_lidar_tokens(volumes.lidar, lidar))
            terms |= lidar_losses(lidar_pred, lidar.targets, lidar.fake, lidar.masked)
        if camera is not None:
            camera_pred = self.camera_decoder(self.volume_to_camera_tokens(volumes.camera, batch, camera))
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
        """Voxelize -> targets -> mask (+ fake voxels) -> SST encoder (visible) -> SST decoder (all, mask tokens).

        ``generator`` draws the ground-truth point subsets, then the mask and the fake voxels."""
        c = self.cfg.lidar
        voxels = self.lidar.voxelize(batch.points, batch.batch_idx, batch.batch_size)
        real_targets = voxel_targets(voxels.points[:, :3], voxels.voxelization, self.lidar.grid,
                                     c.max_points_per_voxel, generator)
        masking = self.lidar.random_mask(voxels, generator)
        tokens = self.lidar(voxels, masking)
        targets = VoxelTargets.cat(
            [real_targets, VoxelTargets.empty(masking.num_fake, c.max_points_per_voxel, batch.points.device)]
        )
        return LidarDecoderOutput(
            feats=self.lidar_decoder(tokens.feats, masking),
            coords_bzyx=masking.coords_bzyx,
            visible=masking.visible,
            masked=masking.masked,
            fake=masking.fake,
            targets=targets,
            encoder=tokens,
        )

    def encode_camera(self, batch: Batch, generator=None) -> CameraState:
        """Mask the stride-32 grid -> masked Swin over visible patches -> full grid with mask tokens."""
        images = batch.images.flatten(0, 1)
        c = self.cfg.camera
        mask = random_grid_mask(images.shape[0], self.camera.grid_hw(tuple(images.shape[2:])), c.mask_ratio,
                                shared=c.shared_mask, generator=generator, device=images.device)
        enc = self.camera(images, mask)
        return CameraState(enc, self.camera_grid(enc.tokens, enc.mask, enc.grid_hw), images)

    def to_volume(self, batch: Batch, lidar: LidarDecoderOutput | None, camera: CameraState | None) -> Volumes:
        """Both modalities into the unified volume ``[B, C_vol, X, Y, Z]``."""
        vol_lidar = vol_camera = None
        if lidar is not None:
            vol_lidar = self.lidar_to_volume(lidar.feats, lidar.coords_bzyx, batch.batch_size)
        if camera is not None:
            vol_camera = self.camera_to_volume(camera.grid, batch.lidar2img, batch.image_size)
        return Volumes(lidar=vol_lidar, camera=vol_camera)

    def interact(self, volumes: Volumes) -> Volumes:
        """MMIM over the modality volumes (levels in the order LiDAR, camera as official)."""
        if self.mmim is None:
            return volumes
        return volumes.with_levels(self.mmim(volumes.levels()))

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
        """Parameters per component (:func:`unim2ae.models.counts.parameter_counts`)."""
        return parameter_counts(self)


def replace_config(cfg: UniM2AEConfig, **changes) -> UniM2AEConfig:
    return dataclasses.replace(cfg, **changes)
