"""Augmentation sampling and application. The matrices come from :mod:`unim2ae.geometry.augmentation`.

Axis names: ``P`` points, ``M`` boxes, ``H, W`` network image size.

Image (per camera, reference §1.2 step 5): resize the original ``W0 x H0`` image to
``(int(W0 r), int(H0 r))`` (bicubic), crop ``image_size`` keeping the bottom rows (``bot_pct``), at a
random horizontal offset, flip with ``flip_prob``, then rotate by ``phi ~ U(rot_lim_deg)`` degrees
counter-clockwise about the centre of the output image (official ImageAug3D order; black outside the
source). The pixel transform uses ``sx = newW / W0`` and ``sy = newH / H0`` (the sizes actually
produced), so it is exact; the rotation resamples through PIL's affine transform with the inverse of
that same matrix, so pixels and matrix agree. Test setting: ``r = test_resize``, horizontal crop
centred, no flip, no rotation.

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
def image_rotation_matrix(degrees: float, size: tuple[int, int]) -> np.ndarray:
    """``(4, 4)`` float64 pixel map of a counter-clockwise rotation (as seen on screen, ``v`` down) by
    ``degrees`` about the centre ``(W/2, H/2)`` of a ``size = (W, H)`` image (``PIL.Image.rotate``'s
    rotation; continuous coordinates, pixel ``i`` covers ``[i, i + 1)``).

    ``u' = c·(u − W/2) + s·(v − H/2) + W/2``, ``v' = −s·(u − W/2) + c·(v − H/2) + H/2`` (official §5.1).
    """
    phi = np.deg2rad(degrees)
    c, s = np.cos(phi), np.sin(phi)
    centre = np.array([size[0] / 2.0, size[1] / 2.0])
    a = np.array([[c, s], [-s, c]])
    m = np.eye(4)
    m[:2, :2] = a
    m[:2, 3] = centre - a @ centre
    return m


@dataclass(frozen=True)
class ImageAug:
    """One camera's resize -> crop -> flip -> rotate.

    Attributes:
        src_size: ``(W0, H0)`` original image size (the one the intrinsics refer to).
        resize_dims: ``(newW, newH)`` after the resize.
        crop: ``(x0, y0, x1, y1)`` in the resized image; ``(x1 - x0, y1 - y0)`` is the output ``(W, H)``.
        flip: horizontal flip of the cropped image.
        rotation: degrees, counter-clockwise about the output image's centre, after the flip (0 = none).
    """

    src_size: tuple[int, int]
    resize_dims: tuple[int, int]
    crop: tuple[int, int, int, int]
    flip: bool
    rotation: float = 0.0

    @property
    def scale_xy(self) -> tuple[float, float]:
        return self.resize_dims[0] / self.src_size[0], self.resize_dims[1] / self.src_size[1]

    @property
    def out_size(self) -> tuple[int, int]:
        """``(W, H)`` of the augmented image."""
        return self.crop[2] - self.crop[0], self.crop[3] - self.crop[1]

    def matrix(self) -> np.ndarray:
        """``(4, 4)`` float64 pixel transform original -> augmented image (rotation after resize/crop/flip)."""
        m = image_aug_matrix(self.scale_xy, self.crop[:2], self.flip, self.out_size[0])
        if self.rotation == 0.0:
            return m
        return image_rotation_matrix(self.rotation, self.out_size) @ m


def sample_image_aug(cfg: DataConfig, src_size: tuple[int, int], rng: np.random.Generator | None) -> ImageAug:
    """Draw one camera's augmentation (``rng=None``: the deterministic test setting).

    Args:
        src_size: ``(W0, H0)`` of the original image.
    A resized image narrower than the crop is cropped from its left edge and padded black on the right
    (the official ``ImageAug3D`` with ``r < 0.44`` of a 1600-px image: PIL's crop pads outside the image).

    Raises:
        ValueError: the resized image is lower than ``cfg.image_size`` (the bottom crop needs its rows).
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
    if new_h < fh:
        raise ValueError(
            f"resize {r:.3f} of a {w0}x{h0} image gives {new_w}x{new_h}, lower than the {fw}x{fh} crop: "
            "DataConfig.resize_lim / test_resize do not fit this image size"
        )
    y0 = int((1.0 - bot) * new_h) - fh
    rotation = 0.0
    if rng is None:
        x0 = max(0, int((new_w - fw) / 2))
        flip = False
    else:
        x0 = int(rng.uniform(0, max(0, new_w - fw)))
        flip = bool(rng.random() < cfg.flip_prob)
        if cfg.rot_lim_deg != (0.0, 0.0):  # no draw otherwise: the other draws stay as without rotation
            rotation = float(rng.uniform(*cfg.rot_lim_deg))
    return ImageAug((w0, h0), (new_w, new_h), (x0, y0, x0 + fw, y0 + fh), flip, rotation)


def rotate_image(img, degrees: float):
    """Rotate an RGB ``PIL.Image`` as :func:`image_rotation_matrix` (same size, black outside, nearest
    neighbour as the official ``Image.rotate``): PIL's affine transform with the inverse map."""
    from PIL import Image

    inv = np.linalg.inv(image_rotation_matrix(degrees, img.size))
    coeffs = (inv[0, 0], inv[0, 1], inv[0, 3], inv[1, 0], inv[1, 1], inv[1, 3])
    return img.transform(img.size, Image.Transform.AFFINE, tuple(float(c) for c in coeffs),
                         resample=Image.Resampling.NEAREST, fillcolor=(0, 0, 0))


def load_augmented_image(path: str | Path, aug: ImageAug, draft: bool = True):
    """Decode ``path`` and apply ``aug``; returns an RGB ``PIL.Image`` of ``aug.out_size``.

    With ``draft`` the JPEG is decoded at 1/2, 1/4 or 1/8 size (DCT scaling) when that still
    covers the resize; the drafted image spans the original exactly (``box`` below), so the pixel
    mapping is the same as with a full decode. Only the cropped region is resampled (PIL's ``box``),
    which equals resizing the whole image and cropping; columns of a crop beyond the resized image's
    right edge are black (as PIL's crop pads them).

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
    inside = min(x1, aug.resize_dims[0]) - x0  # output columns that come from the image
    src = (x0 / sx * dx, y0 / sy * dy, (x0 + inside) / sx * dx, y1 / sy * dy)
    out = img.resize((inside, y1 - y0), Image.Resampling.BICUBIC, box=src)
    if inside < aug.out_size[0]:  # narrower than the crop: black strip on the right
        canvas = Image.new("RGB", aug.out_size)
        canvas.paste(out, (0, 0))
        out = canvas
    if aug.flip:
        out = out.transpose(Image.Transpose.FLIP_LEFT_RIGHT)
    if aug.rotation != 0.0:
        out = rotate_image(out, aug.rotation)
    return out


def reference_augmented_image(path: str | Path, aug: ImageAug):
    """The official order, literally: full decode, resize whole image, crop, flip, ``Image.rotate`` (for
    tests/benchmarks)."""
    from PIL import Image

    img = open_image(path, aug.src_size)
    decode(img, path)
    img = img.convert("RGB").resize(aug.resize_dims, Image.Resampling.BICUBIC).crop(aug.crop)
    if aug.flip:
        img = img.transpose(Image.Transpose.FLIP_LEFT_RIGHT)
    if aug.rotation != 0.0:
        img = img.rotate(aug.rotation)
    return img


def normalize_image(img, mean: tuple[float, ...], std: tuple[float, ...]) -> torch.Tensor:
    """RGB ``PIL.Image`` -> ``(3, H, W)`` fp32, ``(x / 255 - mean) / std``."""
    a = torch.from_numpy(np.asarray(img, dtype=np.uint8).copy()).permute(2, 0, 1).float().div_(255.0)
    m = torch.tensor(mean, dtype=torch.float32).view(3, 1, 1)
    s = torch.tensor(std, dtype=torch.float32).view(3, 1, 1)
    return a.sub_(m).div_(s)


def normalize_images(imgs, mean: tuple[float, ...], std: tuple[float, ...]) -> torch.Tensor:
    """RGB ``PIL.Image`` s of one size -> ``(N, 3, H, W)`` fp32; the same values as stacking
    :func:`normalize_image` of each (the same elementwise ops), written once into one tensor.

    Raises:
        ValueError: no images, or images of different sizes.
    """
    if not imgs:
        raise ValueError("normalize_images: no images")
    w, h = imgs[0].size
    if any(im.size != (w, h) for im in imgs):
        raise ValueError(f"normalize_images: images of different sizes {[im.size for im in imgs]}")
    out = torch.empty((len(imgs), 3, h, w), dtype=torch.float32)
    for i, im in enumerate(imgs):
        out[i].copy_(torch.from_numpy(np.asarray(im, dtype=np.uint8).copy()).permute(2, 0, 1))
    m = torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1)
    s = torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1)
    return out.div_(255.0).sub_(m).div_(s)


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
    # computed as (R @ xyz^T + t)^T in float64 on a contiguous (3, P) copy: the same products and sums
    # per point as xyz @ R^T + t, without numpy's per-row inner loops over the 3 columns (~10x faster)
    xyz_t = np.ascontiguousarray(points[:, :3].T, dtype=np.float64)  # (3, P)
    moved = m[:3, :3] @ xyz_t
    moved += m[:3, 3:4]
    out[:, :3] = moved.T  # cast to the points' dtype on assignment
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
