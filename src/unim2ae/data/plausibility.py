"""Documented value ranges of the data at its boundary; values outside them are bad data, not noise.

A point cloud that passes the size and finiteness checks can still be garbage (random bytes decode
to floats up to 3e38): such values train to NaN. The ranges below are wide for nuScenes-like data
(LIDAR_TOP returns reach ~100 m, intensity is a byte, 10 sweeps at 20 Hz span 0.45 s) and tight
enough to reject garbage. Axis names: ``P`` points, ``F`` values per point.
"""

from __future__ import annotations

import numpy as np

# |x|, |y|, |z| of a point in its sensor frame, metres ("a few hundred metres")
MAX_ABS_COORD_M = 500.0
# intensity (column 3) of a nuScenes .pcd.bin: the sensor's 0..255 reflectivity byte
INTENSITY_RANGE = (0.0, 255.0)
# t_key - t_sweep of a sweep kept for a keyframe, seconds
MAX_TIME_LAG_S = 2.0


def point_problem(points: np.ndarray) -> str | None:
    """Why ``points (P, F)`` (``F >= 3``: x, y, z[, intensity, ...]) is implausible, or ``None``.

    Checks, in order: finite values; coordinates within :data:`MAX_ABS_COORD_M`; intensity (when
    ``F >= 4``) within :data:`INTENSITY_RANGE`. The message counts the bad points and names the first.
    """
    finite = np.isfinite(points).all(axis=1)
    if not finite.all():
        first = int(np.argmin(finite))
        return f"{int((~finite).sum())} of {len(points)} points have NaN or inf values (first at row {first})"
    far = (np.abs(points[:, :3]) > MAX_ABS_COORD_M).any(axis=1)
    if far.any():
        i = int(np.argmax(far))
        return (
            f"{int(far.sum())} of {len(points)} points have a coordinate beyond +-{MAX_ABS_COORD_M:g} m "
            f"(first at row {i}: {points[i, :3].tolist()}): not a LiDAR cloud in metres"
        )
    if points.shape[1] >= 4:
        lo, hi = INTENSITY_RANGE
        bad = (points[:, 3] < lo) | (points[:, 3] > hi)
        if bad.any():
            i = int(np.argmax(bad))
            return (
                f"{int(bad.sum())} of {len(points)} points have an intensity outside {lo:g}..{hi:g} "
                f"(first at row {i}: {float(points[i, 3])!r})"
            )
    return None


def time_lag_problem(lag: float) -> str | None:
    """Why a sweep's time lag (s) is implausible (not finite, negative, beyond :data:`MAX_TIME_LAG_S`), or ``None``."""
    if not np.isfinite(lag) or lag < 0 or lag > MAX_TIME_LAG_S:
        return f"time lag {lag} s to the key frame is outside 0..{MAX_TIME_LAG_S:g} s"
    return None
