"""The pre-training dataset: one keyframe -> :class:`~unim2ae.data.batch.Sample` (reference §1.2).

Axis names: ``P`` points, ``Ncam`` cameras, ``M`` boxes, ``H, W`` network image size.

Per keyframe:
1. points: key frame + up to ``num_sweeps`` sweeps, each close-filtered in its own sensor frame, sweeps
   moved into the key LiDAR frame; features ``(x, y, z, intensity, dt)`` with ``dt = t_key - t_sweep``;
2. LiDAR augmentation ``A = S * Fy * Rz`` applied to points and boxes;
3. the data range filter (``range_margin`` inside the voxel grid's range);
4. per camera: image augmentation ``T`` and ``lidar2img = H(T) @ K @ lidar2cam @ inv(A)``, so that an
   augmented point projects onto the augmented image where it is;
5. ImageNet normalisation; point shuffle (training).

All randomness comes from ``numpy.random.default_rng((seed, epoch, index))``: a sample is a pure
function of (index, seed, epoch). ``train=False`` is the deterministic test setting.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from unim2ae.data.batch import Sample
from unim2ae.data.config import DataConfig
from unim2ae.data.errors import DataError
from unim2ae.data.index_table import KeyframeTable
from unim2ae.data.loading import load_points, remove_close
from unim2ae.data.nuscenes import KeyframeRecord, NuScenesIndex
from unim2ae.data.transforms import (
    LidarAug,
    load_augmented_image,
    normalize_image,
    sample_image_aug,
    sample_lidar_aug,
    transform_boxes,
    transform_xyz,
)
from unim2ae.geometry.augmentation import fold_lidar2img
from unim2ae.geometry.projection import in_image, project_points
from unim2ae.geometry.voxel_grid import VoxelGrid

BOX_DIM = 9  # (x, y, z, l, w, h, yaw, vx, vy)


# ---- pure helpers ----------------------------------------------------------------------------------
def data_range(grid: VoxelGrid, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)`` ``(3,)`` of the data range filter: the grid's range shrunk by ``margin`` per side."""
    lo = np.asarray(grid.min_xyz, dtype=np.float64) + margin
    hi = np.asarray(grid.max_xyz, dtype=np.float64) - margin
    if (hi <= lo).any():
        raise ValueError(f"range_margin {margin} leaves nothing of the grid range {grid.point_cloud_range}")
    return lo, hi


def in_data_range(xyz: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``(P, 3)`` -> ``(P,)`` bool, strictly inside ``(lo, hi)`` (the official PointsRangeFilter rule)."""
    return ((xyz > lo) & (xyz < hi)).all(axis=1)


def count_in_image(xyz: np.ndarray, lidar2img: np.ndarray, width: int, height: int) -> int:
    """Points with positive depth projecting inside ``[0, W) x [0, H)``. ``xyz (P, 3)``."""
    xyz_t = torch.from_numpy(np.ascontiguousarray(xyz, dtype=np.float32))
    uv, _, front = project_points(xyz_t, torch.from_numpy(np.asarray(lidar2img, dtype=np.float64)))
    return int(in_image(uv, front, width, height).sum())


def box_array(keyframe: KeyframeRecord) -> tuple[np.ndarray, np.ndarray]:
    """``(M, 9)`` float64 boxes and ``(M,)`` int64 labels of a keyframe; unknown velocity -> 0 (mmdet3d)."""
    if not keyframe.boxes:
        return np.zeros((0, BOX_DIM)), np.zeros((0,), dtype=np.int64)
    boxes = np.stack(
        [np.concatenate([b.center, b.size_lwh, [b.yaw], np.nan_to_num(b.velocity, nan=0.0)]) for b in keyframe.boxes]
    )
    labels = np.array([b.label for b in keyframe.boxes], dtype=np.int64)
    return boxes, labels


def sweep_choice(num_available: int, cfg: DataConfig, rng: np.random.Generator | None) -> list[int]:
    """Which sweeps to load: the most recent ones, or a random subset in training (official)."""
    if num_available <= cfg.num_sweeps or rng is None or not cfg.random_sweeps:
        return list(range(min(num_available, cfg.num_sweeps)))
    return sorted(int(i) for i in rng.choice(num_available, cfg.num_sweeps, replace=False))


def load_key(keyframe: KeyframeRecord, cfg: DataConfig) -> np.ndarray:
    """The close-filtered key frame, ``(P, 5)`` float32 with ``dt = 0``."""
    key = remove_close(load_points(keyframe.lidar_path), cfg.close_radius)
    key[:, 4] = 0.0
    return key


def load_multisweep(
    keyframe: KeyframeRecord, cfg: DataConfig, rng: np.random.Generator | None, key: np.ndarray | None = None
) -> np.ndarray:
    """Key frame + sweeps in the key LiDAR frame, un-augmented. Returns ``(P, 5)`` float32 ``(x, y, z, i, dt)``.

    The key frame's points come first. ``key``: the output of :func:`load_key` when already loaded.

    Raises:
        DataError: a bad ``.pcd.bin`` (see :func:`~unim2ae.data.loading.load_points`).
    """
    if key is None:
        key = load_key(keyframe, cfg)
    frames = [key]
    for i in sweep_choice(len(keyframe.sweeps), cfg, rng):
        sweep = keyframe.sweeps[i]
        pts = remove_close(load_points(sweep.path), cfg.close_radius)
        pts = transform_xyz(pts, sweep.sweep2lidar)
        pts[:, 4] = sweep.time_lag
        frames.append(pts)
    if not keyframe.sweeps and cfg.pad_empty_sweeps:
        frames.extend(key for _ in range(cfg.num_sweeps))
    return np.concatenate(frames, axis=0)


# ---- dataset -----------------------------------------------------------------------------------------
class PretrainDataset(torch.utils.data.Dataset):
    """Keyframes -> :class:`Sample` (points, 6 augmented images, folded ``lidar2img``, boxes).

    Args:
        keyframes: a :class:`NuScenesIndex` (all its keyframes) or a list of records
            (e.g. ``index.select("mini_train")``).
        cfg: image size, augmentation ranges, sweeps, filters.
        grid: the voxel grid; the data range filter is derived from it.
        train: random augmentation; ``False`` is the deterministic test setting.
        seed: base seed; call :meth:`set_epoch` each epoch for fresh augmentations.
    """

    def __init__(
        self,
        keyframes: NuScenesIndex | Sequence[KeyframeRecord],
        cfg: DataConfig,
        grid: VoxelGrid,
        train: bool = True,
        seed: int = 0,
    ) -> None:
        if isinstance(keyframes, NuScenesIndex):
            keyframes = keyframes.keyframes
        # a KeyframeTable stays columnar (cheap to share with DataLoader workers); lists are kept as given
        self.keyframes = keyframes if isinstance(keyframes, KeyframeTable) else tuple(keyframes)
        self.cfg = cfg
        self.grid = grid
        self.train = train
        self.seed = int(seed)
        self.epoch = 0
        self.range_lo, self.range_hi = data_range(grid, cfg.range_margin)

    def __len__(self) -> int:
        return len(self.keyframes)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def rng(self, index: int) -> np.random.Generator | None:
        """The generator of sample ``index`` this epoch (``None`` in test mode)."""
        if not self.train:
            return None
        return np.random.default_rng((self.seed, self.epoch, int(index)))

    def __getitem__(self, index: int) -> Sample:
        return self.make_sample(self.keyframes[index], self.rng(index))

    # ---- the pipeline ----
    def check_calibration(self, keyframe: KeyframeRecord, key_xyz: np.ndarray) -> None:
        """Raise when a camera's raw calibration projects none of the key-frame points into its image."""
        for cam in keyframe.cameras:
            if count_in_image(key_xyz, cam.lidar2img, cam.width, cam.height) == 0:
                raise DataError(
                    cam.path,
                    f"{cam.name} calibration projects none of the {len(key_xyz)} key LiDAR points of sample "
                    f"{keyframe.token} into its {cam.width}x{cam.height} image with positive depth",
                )

    def make_sample(self, keyframe: KeyframeRecord, rng: np.random.Generator | None) -> Sample:
        cfg = self.cfg
        key = load_key(keyframe, cfg)
        if cfg.check_projection:
            self.check_calibration(keyframe, key[:, :3])
        points = load_multisweep(keyframe, cfg, rng, key=key)
        lidar_aug = sample_lidar_aug(cfg, rng) if rng is not None else LidarAug()
        lidar_aug_m = lidar_aug.matrix()
        points = transform_xyz(points, lidar_aug_m)
        points = points[in_data_range(points[:, :3], self.range_lo, self.range_hi)]
        if len(points) == 0:
            raise DataError(
                keyframe.lidar_path,
                f"no LiDAR point of sample {keyframe.token} is left after the {cfg.close_radius} m close filter "
                f"and the range filter {self.range_lo.tolist()} .. {self.range_hi.tolist()}",
            )

        images, lidar2img, img_aug = [], [], []
        for cam in keyframe.cameras:
            aug = sample_image_aug(cfg, (cam.width, cam.height), rng)
            img = load_augmented_image(cam.path, aug, draft=cfg.jpeg_draft)
            images.append(normalize_image(img, cfg.mean, cfg.std))
            img_aug.append(aug.matrix())
            lidar2img.append(fold_lidar2img(cam.lidar2img, aug.matrix(), lidar_aug_m))

        boxes, labels = box_array(keyframe)
        if cfg.filter_boxes:
            num_pts = np.array([b.num_lidar_pts for b in keyframe.boxes], dtype=np.int64)
            keep = (labels >= 0) & (num_pts >= cfg.box_min_lidar_points)
            boxes, labels = boxes[keep], labels[keep]
        boxes = transform_boxes(boxes, lidar_aug_m)
        if cfg.filter_boxes:
            lo, hi = self.range_lo[:2], self.range_hi[:2]
            keep = in_data_range(boxes[:, :2], lo, hi)
            boxes, labels = boxes[keep], labels[keep]

        if rng is not None and cfg.shuffle_points:
            points = points[rng.permutation(len(points))]

        return Sample(
            points=torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32)),
            images=torch.stack(images),
            lidar2img=torch.from_numpy(np.stack(lidar2img)).float(),
            img_aug=torch.from_numpy(np.stack(img_aug)).float(),
            lidar_aug=torch.from_numpy(lidar_aug_m).float(),
            boxes=torch.from_numpy(boxes).float(),
            labels=torch.from_numpy(labels),
            token=keyframe.token,
        )
