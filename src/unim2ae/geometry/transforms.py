"""Rigid transforms as 4x4 matrices (numpy float64 for calibration, torch for points).

nuScenes stores rotations as quaternions ``(w, x, y, z)`` and translations in metres. A matrix named
``a2b`` maps homogeneous points in frame ``a`` to frame ``b``: ``p_b = a2b @ p_a``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch


def quaternion_to_matrix(q_wxyz: Sequence[float]) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` -> ``(3, 3)`` rotation matrix (float64)."""
    w, x, y, z = (float(v) for v in q_wxyz)
    n = np.sqrt(w * w + x * x + y * y + z * z)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"quaternion {tuple(q_wxyz)} is not a valid rotation")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rigid_matrix(translation: Sequence[float], rotation_wxyz: Sequence[float]) -> np.ndarray:
    """A nuScenes ``(translation, rotation)`` record -> ``(4, 4)`` float64 (child frame -> parent frame)."""
    m = np.eye(4)
    m[:3, :3] = quaternion_to_matrix(rotation_wxyz)
    m[:3, 3] = np.asarray(translation, dtype=np.float64)
    return m


def invert_rigid(m: np.ndarray) -> np.ndarray:
    """Exact inverse of a rigid ``(4, 4)`` transform (R^T, -R^T t)."""
    out = np.eye(4)
    r = m[:3, :3]
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ m[:3, 3]
    return out


def intrinsics_4x4(k: np.ndarray) -> np.ndarray:
    """A ``(3, 3)`` camera matrix embedded in a ``(4, 4)`` (the BEVFusion ``camera_intrinsics`` form)."""
    k = np.asarray(k, dtype=np.float64)
    if k.shape != (3, 3):
        raise ValueError(f"intrinsics must be 3x3, got {k.shape}")
    out = np.eye(4)
    out[:3, :3] = k
    return out


def transform_points(xyz: torch.Tensor, matrix: torch.Tensor) -> torch.Tensor:
    """Apply a ``(4, 4)`` affine transform to ``xyz (..., P, 3)``; returns ``(..., P, 3)`` fp32."""
    m = matrix.to(device=xyz.device, dtype=torch.float32)
    return xyz.float() @ m[..., :3, :3].transpose(-1, -2) + m[..., None, :3, 3]
