"""Validation of an indexed dataroot, sample by sample; every problem is collected, none is skipped.

Used by ``unim2ae check-data`` once the tables passed :func:`unim2ae.data.tables.validate_tables`.
Checks per keyframe: the LiDAR file and every sweep file exist and are whole float32 clouds with
finite values within the documented ranges (:mod:`unim2ae.data.plausibility`); sweep time lags are in
range; every camera image exists, decodes and has the size the tables give; matrices are finite
rigid transforms, intrinsics have positive focal lengths; each camera's calibration projects some
key-frame LiDAR point into its image (tried only when the key cloud itself is sound, so a bad cloud
is blamed on the LiDAR file, not on the six images); boxes are finite with positive sizes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from unim2ae.data.errors import DataError
from unim2ae.data.loading import decode, load_points, open_image
from unim2ae.data.nuscenes import KeyframeRecord
from unim2ae.data.plausibility import time_lag_problem

RIGID_TOL = 1e-4


@dataclass(frozen=True)
class Problem:
    """One thing wrong with one keyframe."""

    token: str
    path: str | None
    message: str

    def __str__(self) -> str:
        where = f"{self.path}: " if self.path else ""
        return f"sample {self.token}: {where}{self.message}"


@dataclass(frozen=True)
class KeyframeStats:
    """What was checked for one keyframe (for the summary)."""

    sweeps: int
    images: int
    boxes: int
    points: int
    points_in_image: tuple[int, ...]


def rigid_problem(m: np.ndarray, name: str) -> str | None:
    """Why ``m (4, 4)`` is not a finite rigid transform, or ``None``."""
    if not np.isfinite(m).all():
        return f"{name} has NaN or inf entries"
    r = m[:3, :3]
    if np.abs(r.T @ r - np.eye(3)).max() > RIGID_TOL or abs(np.linalg.det(r) - 1.0) > RIGID_TOL:
        return f"{name} rotation is not orthonormal with det 1"
    if np.abs(m[3] - [0, 0, 0, 1]).max() > 0:
        return f"{name} last row is not (0, 0, 0, 1)"
    return None


def _points_in_image(xyz: np.ndarray, lidar2img: np.ndarray, width: int, height: int) -> int:
    cam = xyz.astype(np.float64) @ lidar2img[:3, :3].T + lidar2img[:3, 3]
    d = cam[:, 2]
    front = d > 1e-5
    u = cam[front, 0] / d[front]
    v = cam[front, 1] / d[front]
    return int(((u >= 0) & (u < width) & (v >= 0) & (v < height)).sum())


def validate_keyframe(
    k: KeyframeRecord, decode_images: bool = True, tables_dir: str | Path | None = None
) -> tuple[list[Problem], KeyframeStats]:
    """All problems of one keyframe, and what was checked.

    Args:
        decode_images: fully decode each JPEG (at 1/8 size via DCT scaling) to catch corrupt files.
        tables_dir: the version folder; a bad box then names its ``sample_annotation.json``.
    """
    problems: list[Problem] = []

    def add(path, message):
        problems.append(Problem(k.token, None if path is None else str(path), message))

    xyz = None
    try:
        xyz = load_points(k.lidar_path)[:, :3]
    except DataError as e:
        add(e.path, e.problem)
    for name, m in (("lidar2ego", k.lidar2ego), ("ego2global", k.ego2global)):
        if (why := rigid_problem(m, name)) is not None:
            add(k.lidar_path, why)

    for s in k.sweeps:
        try:
            load_points(s.path)
        except DataError as e:
            add(e.path, e.problem)
        if (why := rigid_problem(s.sweep2lidar, "sweep2lidar")) is not None:
            add(s.path, why)
        if (why := time_lag_problem(s.time_lag)) is not None:
            add(s.path, why)

    in_image_counts = []
    for cam in k.cameras:
        ok = True
        if cam.width <= 0 or cam.height <= 0:
            add(cam.path, f"{cam.name} has image size {cam.width}x{cam.height} in the tables")
            ok = False
        else:
            try:
                img = open_image(cam.path, (cam.width, cam.height))
                if decode_images:
                    if img.format == "JPEG":
                        img.draft("RGB", (max(1, cam.width // 8), max(1, cam.height // 8)))
                    decode(img, cam.path)
            except DataError as e:
                add(e.path, e.problem)
            except (OSError, ValueError) as e:  # the draft of a malformed header
                add(cam.path, f"not a readable image: {type(e).__name__}: {e}")
        kk = cam.intrinsics
        if not np.isfinite(kk).all() or kk[0, 0] <= 0 or kk[1, 1] <= 0:
            add(cam.path, f"{cam.name} intrinsics are not finite with positive focal lengths: {kk.tolist()}")
            ok = False
        if (why := rigid_problem(cam.lidar2cam, f"{cam.name} lidar2cam")) is not None:
            add(cam.path, why)
            ok = False
        count = 0
        if ok and xyz is not None:
            count = _points_in_image(xyz, cam.lidar2img, cam.width, cam.height)
            if count == 0:
                add(
                    cam.path,
                    f"{cam.name} calibration projects none of the {len(xyz)} key LiDAR points into its "
                    f"{cam.width}x{cam.height} image with positive depth",
                )
        in_image_counts.append(count)

    box_table = None if tables_dir is None else Path(tables_dir) / "sample_annotation.json"
    for b in k.boxes:
        values = np.concatenate([b.center, b.size_lwh, [b.yaw]])
        if not np.isfinite(values).all() or (b.size_lwh <= 0).any():
            add(box_table, f"box {b.token} ({b.category_name}) has non-finite values or a non-positive size: "
                f"centre {b.center.tolist()}, size {b.size_lwh.tolist()}, yaw {b.yaw}")

    stats = KeyframeStats(
        sweeps=len(k.sweeps),
        images=len(k.cameras),
        boxes=len(k.boxes),
        points=0 if xyz is None else len(xyz),
        points_in_image=tuple(in_image_counts),
    )
    return problems, stats
