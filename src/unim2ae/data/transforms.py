"""Augmentation sampling and application. The matrices come from :mod:`unim2ae.geometry.augmentation`.

Axis names: ``P`` points, ``M`` boxes, ``H, W`` network image size.

Image (per camera, reference §1.2 step 5): resize the original ``W0 x H0`` image to
``(int(W0 r), int(H0 r))`` (bicubic), crop ``image_size`` keeping the bottom rows (``bot_pct``), at a
random horizontal offset, flip with ``flip_prob``. The pixel transform uses ``sx = newW / W0`` and
``sy = newH / H0`` (the sizes actually produced), so it is exact. Test setting: ``r = test_resize``,
horizontal crop centred.

LiDAR (reference §1.2 steps 6-7): ``p' = S * Fy * Rz(theta) * p`` applied to points and boxes
(centre, size, yaw and velocity).

Randomness comes only from the ``numpy.random.Generator`` passed in; ``rng=None`` is the
deterministic test setting.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from unim2ae.data.config import DataConfig
from unim2ae.data.loading import decode, open_image
from unim2ae.geometry.augmentation import image_aug_matrix, lidar_aug_matrix


# ---- image -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ImageAug:
    """One camera's resize -> crop -> flip.

    Attributes:
        src_size: ``(W0, H0)`` original image size (the one the intrinsics refer to).
        resize_dims: ``(newW, newH)`` after the resize.
        crop: ``(x0, y0, x1, y1)`` in the resized image; ``(x1 - x0, y1 - y0)`` is the output ``(W, H)``.
        flip: horizontal flip of the cropped image.
    """

    src_size: tuple[int, int]
    resize_dims: tuple[int, int]
    crop: tuple[int, int, int, int]
    flip: bool

    @property
    def scale_xy(self) -> tuple[float, float]:
        return self.resize_dims[0] / self.src_size[0], self.resize_dims[1] / self.src_size[1]

    @property
    def out_size(self) -> tuple[int, int]:
        """``(W, H)`` of the augmented image."""
        return self.crop[2] - self.crop[0], self.crop[3] - self.crop[1]

    def matrix(self) -> np.ndarray:
        """``(4, 4)`` float64 pixel transform original -> augmented image."""
        return image_aug_matrix(self.scale_xy, self.crop[:2], self.flip, self.out_size[0])


def sample_image_aug(cfg: DataConfig, src_size: tuple[int, int], rng: np.random.Generator | None) -> ImageAug:
    """Draw one camera's augmentation (``rng=None``: the deterministic test setting).

    Args:
        src_size: ``(W0, H0)`` of the original image.
    Raises:
        ValueError: the resized image is smaller than ``cfg.image_size``.
    """
    w0, h0 = src_size
    fh, fw = cfg.image_size
    if rng is None:
        r = cfg.test_resize
        bot = float(np.mean(cfg.bot_pct_lim))
    else:
        r = float(rng.uniform(*cfg.resize_lim))
        bot = float(rng.uniform(*cfg.bot_pct_lim))
    new_w, new_h = int(w0 * r), int(h0 * r)
    if new_w < fw or new_h < fh:
        raise ValueError(
            f"resize {r:.3f} of a {w0}x{h0} image gives {new_w}x{new_h}, smaller than the {fw}x{fh} crop: "
            "DataConfig.resize_lim / test_resize do not fit this image size"
        )
    y0 = int((1.0 - bot) * new_h) - fh
    if rng is None:
        x0 = int((new_w - fw) / 2)
        flip = False
    else:
        x0 = int(rng.uniform(0, new_w - fw))
        flip = bool(rng.random() < cfg.flip_prob)
    return ImageAug((w0, h0), (new_w, new_h), (x0, y0, x0 + fw, y0 + fh), flip)


def load_augmented_image(path: str | Path, aug: ImageAug, draft: bool = True):
    """Decode ``path`` and apply ``aug``; returns an RGB ``PIL.Image`` of ``aug.out_size``.

    With ``draft`` the JPEG is decoded at 1/2, 1/4 or 1/8 size (DCT scaling) when that still
    covers the resize; the drafted image spans the original exactly (``box`` below), so the pixel
    mapping is the same as with a full decode. Only the cropped region is resampled (PIL's ``box``),
    which equals resizing the whole image and cropping.

    Raises:
        DataError: missing, unreadable, corrupt or wrongly sized image.
    """
    from PIL import Image

    img = open_image(path, aug.src_size)
    w0, h0 = aug.src_size
    box = (0.0, 0.0, float(w0), float(h0))  # the original image in decoded pixels
    if draft and img.format == "JPEG":
        drafted = img.draft("RGB", aug.resize_dims)
        if drafted is not None:
            box = tuple(float(v) for v in drafted[1])
    decode(img, path)
    if img.mode != "RGB":
        img = img.convert("RGB")
    # decoded pixels per original pixel, and resized pixels per original pixel
    dx, dy = box[2] / w0, box[3] / h0
    sx, sy = aug.scale_xy
    x0, y0, x1, y1 = aug.crop
    src = (x0 / sx * dx, y0 / sy * dy, x1 / sx * dx, y1 / sy * dy)
    out = img.resize(aug.out_size, Image.Resampling.BICUBIC, box=src)
    if aug.flip:
        out = out.transpose(Image.Transpose.FLIP_LEFT_RIGHT)
    return out


def reference_augmented_image(path: str | Path, aug: ImageAug):
    """The official order, literally: full decode, resize whole image, crop, flip (for tests/benchmarks)."""
    from PIL import Image

    img = open_image(path, aug.src_size)
    decode(img, path)
    img = img.convert("RGB").resize(aug.resize_dims, Image.Resampling.BICUBIC).crop(aug.crop)
    if aug.flip:
        img = img.transpose(Image.Transpose.FLIP_LEFT_RIGHT)
    return img


def normalize_image(img, mean: tuple[float, ...], std: tuple[float, ...]) -> torch.Tensor:
    """RGB ``PIL.Image`` -> ``(3, H, W)`` fp32, ``(x / 255 - mean) / std``."""
    a = torch.from_numpy(np.asarray(img, dtype=np.uint8).copy()).permute(2, 0, 1).float().div_(255.0)
    m = torch.tensor(mean, dtype=torch.float32).view(3, 1, 1)
    s = torch.tensor(std, dtype=torch.float32).view(3, 1, 1)
    return a.sub_(m).div_(s)


# ---- LiDAR ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LidarAug:
    """Rotation about z (rad), uniform scale, BEV flip of y: ``S * Fy * Rz``."""

    rotation: float = 0.0
    scale: float = 1.0
    flip_y: bool = False

    def matrix(self) -> np.ndarray:
        """``(4, 4)`` float64."""
        return lidar_aug_matrix(self.rotation, self.scale, self.flip_y)


def sample_lidar_aug(cfg: DataConfig, rng: np.random.Generator | None) -> LidarAug:
    """Draw the LiDAR augmentation (``rng=None``: identity, the test setting)."""
    if rng is None:
        return LidarAug()
    rotation = float(rng.uniform(*cfg.rot_lim))
    scale = float(rng.uniform(*cfg.scale_lim))
    flip_y = bool(rng.random() < cfg.bev_flip_prob)
    return LidarAug(rotation, scale, flip_y)


def transform_xyz(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Apply a ``(4, 4)`` affine map to the xyz columns of ``points (P, F)``; other columns kept."""
    out = points.copy()
    m = np.asarray(matrix, dtype=np.float64)
    out[:, :3] = (points[:, :3].astype(np.float64) @ m[:3, :3].T + m[:3, 3]).astype(points.dtype)
    return out


def transform_boxes(boxes: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Apply a similarity ``matrix`` (rotation about z, uniform scale, mirror) to boxes.

    Args:
        boxes: ``(M, 9)`` ``(x, y, z, l, w, h, yaw, vx, vy)``.
        matrix: ``(4, 4)`` whose 3x3 block is ``scale * orthogonal`` with z kept upright.
    Returns:
        ``(M, 9)`` float64: centres mapped, sizes scaled, heading and velocity mapped (a mirror
        turns ``yaw`` into ``-yaw``).
    """
    m = np.asarray(matrix, dtype=np.float64)
    a = m[:3, :3]
    scale = abs(np.linalg.det(a)) ** (1.0 / 3.0)
    b = np.asarray(boxes, dtype=np.float64)
    out = b.copy()
    out[:, :3] = b[:, :3] @ a.T + m[:3, 3]
    out[:, 3:6] = b[:, 3:6] * scale
    heading = np.stack([np.cos(b[:, 6]), np.sin(b[:, 6])], axis=1) @ a[:2, :2].T
    out[:, 6] = np.arctan2(heading[:, 1], heading[:, 0])
    out[:, 7:9] = b[:, 7:9] @ a[:2, :2].T
    return out
