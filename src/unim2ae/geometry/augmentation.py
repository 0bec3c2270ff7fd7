"""Augmentations as 4x4 matrices, so they can be folded into ``lidar2img``.

Image augmentation (per camera): resize by ``(sx, sy)``, crop at ``(x0, y0)``, optional horizontal
flip of the cropped width ``W``. Acting on homogeneous ``(u*d, v*d, d, 1)`` it is an affine map of
pixels: ``u' = sx*u - x0`` then, when flipped, ``u'' = W - u'`` (continuous coordinates, so pixel
``i`` goes to ``W - 1 - i`` exactly as ``PIL.Image.FLIP_LEFT_RIGHT`` does).

LiDAR augmentation: ``p' = S * Fy * Rz(theta) * p`` (rotation about z, uniform scale, optional BEV
flip of y). The sample's ``lidar2img`` becomes ``img_aug @ lidar2img_raw @ inv(lidar_aug)``.
"""

from __future__ import annotations

import numpy as np


def image_aug_matrix(scale_xy: tuple[float, float], crop_xy: tuple[float, float], flip: bool, width: int) -> np.ndarray:
    """``(4, 4)`` float64 pixel transform for resize -> crop -> flip (``width`` = crop width)."""
    sx, sy = scale_xy
    x0, y0 = crop_xy
    m = np.eye(4)
    m[0, 0], m[1, 1] = sx, sy
    m[0, 3], m[1, 3] = -x0, -y0
    if flip:
        f = np.eye(4)
        f[0, 0], f[0, 3] = -1.0, float(width)
        m = f @ m
    return m


def image_aug_to_homography(img_aug: np.ndarray) -> np.ndarray:
    """Lift a pixel-affine ``img_aug`` to act on ``(u*d, v*d, d, 1)``: translations scale with depth."""
    h = np.eye(4)
    h[:2, :2] = img_aug[:2, :2]
    h[:2, 2] = img_aug[:2, 3]
    return h


def lidar_aug_matrix(rotation: float, scale: float, flip_y: bool) -> np.ndarray:
    """``(4, 4)`` float64 ``S * Fy * Rz(rotation)``: rotate about z (rad), scale, then mirror y."""
    c, s = np.cos(rotation), np.sin(rotation)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, :3] *= scale
    if flip_y:
        m[1, :] *= -1.0
    return m


def fold_lidar2img(lidar2img_raw: np.ndarray, img_aug: np.ndarray, lidar_aug: np.ndarray) -> np.ndarray:
    """``lidar2img`` for augmented points on the augmented image: ``H(img_aug) @ raw @ inv(lidar_aug)``."""
    return image_aug_to_homography(img_aug) @ lidar2img_raw @ np.linalg.inv(lidar_aug)
