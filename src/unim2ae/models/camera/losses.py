"""Norm-pix MSE of the camera branch (official ``forward_loss``), as pure functions in fp32.

Axis names: ``N`` images (``B·Ncam``), ``h, w`` the final-stride grid, ``p`` its patch side (32).
"""

from __future__ import annotations

import torch


def patchify(imgs: torch.Tensor, patch: int) -> torch.Tensor:
    """imgs (N, C, H, W) → (N, h·w, p·p·C), each patch flattened in (p, q, c) order (MAE)."""
    n, c, hh, ww = imgs.shape
    if hh % patch or ww % patch:
        raise ValueError(f"patchify: image size {hh}×{ww} is not divisible by {patch}")
    h, w = hh // patch, ww // patch
    x = imgs.reshape(n, c, h, patch, w, patch)
    return torch.einsum("nchpwq->nhwpqc", x).reshape(n, h * w, patch * patch * c)


def unpatchify(patches: torch.Tensor, grid_hw: tuple[int, int], patch: int) -> torch.Tensor:
    """Inverse of :func:`patchify`: (N, h·w, p·p·C) → (N, C, h·p, w·p)."""
    n, _, d = patches.shape
    h, w = grid_hw
    c = d // (patch * patch)
    x = patches.reshape(n, h, w, patch, patch, c)
    return torch.einsum("nhwpqc->nchpwq", x).reshape(n, c, h * patch, w * patch)


def norm_pix_target(target: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Per-patch standardisation ``(t − mean) / sqrt(var + eps)``, var unbiased (as torch's ``var``).

    target (N, L, D) → (N, L, D).
    """
    mean = target.mean(dim=-1, keepdim=True)
    var = target.var(dim=-1, keepdim=True, unbiased=True)
    return (target - mean) / (var + eps).sqrt()


def masked_patch_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Squared error averaged per patch, then over the removed patches of all images.

    Args:
        pred, target (N, L, D); mask (N, L) bool, True = removed (the patches that count).
    Returns:
        scalar fp32.
    """
    if pred.shape != target.shape or mask.shape != pred.shape[:2]:
        raise ValueError(f"masked_patch_mse: pred {tuple(pred.shape)}, target {tuple(target.shape)}, "
                         f"mask {tuple(mask.shape)} do not match")
    removed = mask.float()
    if float(removed.sum()) == 0:
        raise ValueError("masked_patch_mse: no removed patch to score (mask ratio 0?)")
    per_patch = (pred.float() - target.float()).pow(2).mean(dim=-1)  # (N, L)
    return (per_patch * removed).sum() / removed.sum()


def camera_reconstruction_loss(
    pred: torch.Tensor, imgs: torch.Tensor, mask: torch.Tensor, patch: int, norm_pix: bool = True,
    eps: float = 1e-6,
) -> torch.Tensor:
    """The camera loss: norm-pix targets of the (normalised) input images, MSE on removed patches.

    Args:
        pred (N, h·w, p·p·C) decoder output; imgs (N, C, H, W) the network input;
        mask (N, h·w) bool, True = removed; patch ``p`` (32).
    Returns:
        scalar fp32.
    """
    with torch.autocast(device_type=imgs.device.type, enabled=False):
        target = patchify(imgs.float(), patch)
        if norm_pix:
            target = norm_pix_target(target, eps)
        return masked_patch_mse(pred, target, mask)
