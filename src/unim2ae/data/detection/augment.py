"""Global augmentation of the detection pipeline: rotation, scale, translation, flips of both BEV axes.

Axis names: ``P`` points, ``M`` boxes.

Reference §2.2 steps 7 and 9, folded into one ``(4, 4)`` matrix ``A`` (``p_aug = A p``) so that points,
boxes (centre, size, yaw, velocity) and the cameras' ``lidar2img`` stay consistent:

    A = F * S * T(t) * Rz(theta),   F = diag(fx, fy, 1)

rotate about z, translate by ``t``, scale by ``s`` (``A[:3, 3] = F s t``, as the official
``lidar_aug_matrix``), then mirror x (``fx = -1``) and/or y (``fy = -1``). A y mirror turns ``yaw`` into
``-yaw``, an x mirror into ``pi - yaw``; velocities go through the same linear part (so they scale by
``s`` too, as in the official code). The official code rotates by ``-theta`` with ``theta ~ U(lim)``;
the limits are symmetric, so drawing ``theta`` directly gives the same distribution.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from unim2ae.data.transforms import transform_boxes, transform_xyz


@dataclass(frozen=True)
class GlobalAug:
    """One draw of the global augmentation (identity by default, the test setting)."""

    rotation: float = 0.0
    scale: float = 1.0
    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    flip_x: bool = False
    flip_y: bool = False

    def matrix(self) -> np.ndarray:
        """``(4, 4)`` float64 ``F * S * T(t) * Rz(rotation)``."""
        return global_aug_matrix(self.rotation, self.scale, self.translation, self.flip_x, self.flip_y)


def global_aug_matrix(
    rotation: float, scale: float, translation: tuple[float, float, float], flip_x: bool, flip_y: bool
) -> np.ndarray:
    """``(4, 4)`` float64: rotate about z by ``rotation`` (rad), add ``translation``, scale, mirror x / y."""
    c, s = np.cos(rotation), np.sin(rotation)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = translation
    m[:3, :] *= scale
    if flip_x:
        m[0, :] *= -1.0
    if flip_y:
        m[1, :] *= -1.0
    return m


def sample_global_aug(
    rng: np.random.Generator | None,
    rot_lim: tuple[float, float],
    scale_lim: tuple[float, float],
    trans_std: float,
    flip_x_prob: float,
    flip_y_prob: float,
) -> GlobalAug:
    """Draw ``theta ~ U(rot_lim)``, ``s ~ U(scale_lim)``, ``t ~ N(0, trans_std^2)`` per axis, independent
    flips. ``rng=None``: the identity (test setting)."""
    if rng is None:
        return GlobalAug()
    rotation = float(rng.uniform(*rot_lim))
    scale = float(rng.uniform(*scale_lim))
    translation = tuple(float(v) for v in rng.normal(0.0, trans_std, size=3))
    flip_x = bool(rng.random() < flip_x_prob)
    flip_y = bool(rng.random() < flip_y_prob)
    return GlobalAug(rotation, scale, translation, flip_x, flip_y)


def wrap_yaw(yaw: np.ndarray) -> np.ndarray:
    """Angles wrapped to ``[-pi, pi)`` (the official ``limit_yaw(offset=0.5, period=2 pi)``)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    return yaw - np.floor(yaw / (2 * np.pi) + 0.5) * 2 * np.pi


def apply_global_aug(points: np.ndarray, boxes: np.ndarray, matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Apply ``matrix (4, 4)`` to ``points (P, F)`` (xyz columns) and ``boxes (M, 9)``; inputs untouched.

    Returns ``(points (P, F)`` same dtype, ``boxes (M, 9)`` float64 with yaw in ``[-pi, pi))``.
    """
    out_boxes = transform_boxes(np.asarray(boxes, dtype=np.float64).reshape(-1, 9), matrix)
    out_boxes[:, 6] = wrap_yaw(out_boxes[:, 6])
    return transform_xyz(points, matrix), out_boxes
