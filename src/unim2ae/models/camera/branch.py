"""The standalone camera branch: mask → masked Swin → full grid with mask tokens → pixel decoder → loss.

In the full UniM2AE model the fusion replaces the middle arrow (the decoder is fed the grid plus the
projected volume features); this module is the camera-only MAE and the pieces it composes.

Axis names: ``N`` images (``B·Ncam``), ``h, w`` the final-stride grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from unim2ae.models.camera.config import CameraConfig
from unim2ae.models.camera.decoder import PixelDecoder
from unim2ae.models.camera.losses import camera_reconstruction_loss
from unim2ae.models.camera.masking import MaskTokenGrid, random_grid_mask
from unim2ae.models.camera.swin import CameraEncoding, MaskedSwin


@dataclass(frozen=True)
class CameraBranchOutput:
    """Attributes: loss () fp32; pred (N, h·w, p²·C) per-cell pixels (norm-pix space if enabled);
    encoding: the encoder output (tokens, mask, grid)."""

    loss: torch.Tensor
    pred: torch.Tensor
    encoding: CameraEncoding


class CameraBranch(nn.Module):
    """Camera-only masked autoencoder built from the camera parts."""

    def __init__(self, cfg: CameraConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = MaskedSwin(cfg)
        self.grid = MaskTokenGrid(cfg.out_dim, cfg.mask_token_std)
        self.decoder = PixelDecoder(cfg)

    def random_mask(self, imgs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """imgs (N, C, H, W) → mask (N, h·w) bool, True = removed."""
        grid = self.encoder.grid_hw((imgs.shape[2], imgs.shape[3]))
        return random_grid_mask(imgs.shape[0], grid, self.cfg.mask_ratio, shared=self.cfg.shared_mask,
                                generator=generator, device=imgs.device)

    def forward(self, imgs: torch.Tensor, mask: torch.Tensor | None = None,
                generator: torch.Generator | None = None) -> CameraBranchOutput:
        """imgs (N, C, H, W) ImageNet-normalised; mask (N, h·w) or None (drawn with ``generator``)."""
        if mask is None:
            mask = self.random_mask(imgs, generator)
        enc = self.encoder(imgs, mask)
        pred = self.decoder(self.grid(enc.tokens, enc.mask, enc.grid_hw))
        loss = camera_reconstruction_loss(pred, imgs, enc.mask, self.cfg.stride, self.cfg.norm_pix_loss,
                                          self.cfg.norm_pix_eps)
        return CameraBranchOutput(loss=loss, pred=pred, encoding=enc)
