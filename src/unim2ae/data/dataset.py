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
    normalize_images,
    sample_image_aug,
    sample_lidar_aug,
    transform_boxes,
    transform_xyz,
)
from unim2ae.geometry.augmentation import fold_lidar2img
from unim2ae.geometry.projection import in_image, project_points
from unim2ae.geometry.voxel_grid import VoxelGrid

BOX_DIM = 9  # (x, y, z, l, w, h, yaw, vx, vy)
MODALITIES = ("both", "lidar", "camera")


# ---- pure helpers ----------------------------------------------------------------------------------
def data_range(grid: VoxelGrid, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)`` ``(3,)`` of the data range filter: the grid's range shrunk by ``margin`` per side."""
    lo = np.asarray(grid.min_xyz, dtype=np.float64) + margin
    hi = np.asarray(grid.max_xyz, dtype=np.float64) - margin
    if (hi <= lo).any():
        raise ValueError(f"range_margin {margin} leaves nothing of the grid range {grid.point_cloud_range}")
    return lo, hi


def in_data_range(xyz: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``(P, D)`` -> ``(P,)`` bool, strictly inside ``(lo, hi)`` ``(D,)`` (the official PointsRangeFilter rule).

    float32 coordinates are compared with float32 bounds that give exactly the float64 comparison
    (``x > lo`` iff ``x >`` the largest float32 ``<= lo``; ``x < hi`` iff ``x <`` the smallest float32
    ``>= hi``), column by column, so no float64 copy of the points is made."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    if xyz.dtype != np.float32:
        return ((xyz > lo) & (xyz < hi)).all(axis=1)
    lo32, hi32 = lo.astype(np.float32), hi.astype(np.float32)
    lo32 = np.where(lo32 > lo, np.nextafter(lo32, np.float32(-np.inf)), lo32)
    hi32 = np.where(hi32 < hi, np.nextafter(hi32, np.float32(np.inf)), hi32)
    keep = np.ones(len(xyz), dtype=bool)
    for a in range(xyz.shape[1]):
        col = xyz[:, a]
        keep &= col > lo32[a]
        keep &= col < hi32[a]
    return keep


def count_in_image(xyz: np.ndarray, lidar2img: np.ndarray, width: int, height: int) -> int:
    """Points with positive depth projecting inside ``[0, W) x [0, H)``. ``xyz (P, 3)``."""
    xyz_t = torch.from_numpy(np.ascontiguousarray(xyz, dtype=np.float32))
    uv, _, front = project_points(xyz_t, torch.from_numpy(np.asarray(lidar2img, dtype=np.float64)))
    return int(in_image(uv, front, width, height).sum())


def projects_any(xyz: np.ndarray, lidar2img: np.ndarray, width: int, height: int, stride: int = 64) -> bool:
    """``count_in_image(...) > 0``, answered from every ``stride``-th point first (a calibrated camera
    sees thousands of points, so the subset almost always decides); all points only when it sees none."""
    if len(xyz) > stride and count_in_image(xyz[::stride], lidar2img, width, height) > 0:
        return True
    return count_in_image(xyz, lidar2img, width, height) > 0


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
        modalities: what the model reads (``UniM2AEConfig.modalities``). ``"lidar"``: no image is
            opened or decoded (the sample has zero cameras: ``images (0, 3, H, W)``, ``lidar2img``
            and ``img_aug (0, 4, 4)``); ``"camera"``: no sweep is loaded (``points (0, 5)``; the key
            frame is still read for the calibration check when ``cfg.check_projection``). Every
            random draw is made in all cases, so the loaded modality is the same as with ``"both"``.
    """

    def __init__(
        self,
        keyframes: NuScenesIndex | Sequence[KeyframeRecord],
        cfg: DataConfig,
        grid: VoxelGrid,
        train: bool = True,
        seed: int = 0,
        modalities: str = "both",
    ) -> None:
        if modalities not in MODALITIES:
            raise ValueError(f"PretrainDataset: modalities must be one of {MODALITIES}, got {modalities!r}")
        if isinstance(keyframes, NuScenesIndex):
            keyframes = keyframes.keyframes
        # a KeyframeTable stays columnar (cheap to share with DataLoader workers); lists are kept as given
        self.keyframes = keyframes if isinstance(keyframes, KeyframeTable) else tuple(keyframes)
        self.cfg = cfg
        self.grid = grid
        self.train = train
        self.seed = int(seed)
        self.epoch = 0
        self.modalities = modalities
        self.range_lo, self.range_hi = data_range(grid, cfg.range_margin)

    @property
    def loads_points(self) -> bool:
        return self.modalities in ("both", "lidar")

    @property
    def loads_images(self) -> bool:
        return self.modalities in ("both", "camera")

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
            if not projects_any(key_xyz, cam.lidar2img, cam.width, cam.height):
                raise DataError(
                    cam.path,
                    f"{cam.name} calibration projects none of the {len(key_xyz)} key LiDAR points of sample "
                    f"{keyframe.token} into its {cam.width}x{cam.height} image with positive depth",
                )

    def make_sample(self, keyframe: KeyframeRecord, rng: np.random.Generator | None) -> Sample:
        cfg = self.cfg
        # random draws in a fixed order whatever is loaded: sweeps, LiDAR aug, images, point shuffle
        key = load_key(keyframe, cfg) if self.loads_points or cfg.check_projection else None
        if cfg.check_projection and self.loads_images:
            self.check_calibration(keyframe, key[:, :3])
        if self.loads_points:
            points = load_multisweep(keyframe, cfg, rng, key=key)
        else:
            sweep_choice(len(keyframe.sweeps), cfg, rng)  # the draw only
            points = np.zeros((0, 5), dtype=np.float32)
        lidar_aug = sample_lidar_aug(cfg, rng) if rng is not None else LidarAug()
        lidar_aug_m = lidar_aug.matrix()
        point_rows = None
        if self.loads_points:
            points = transform_xyz(points, lidar_aug_m)
            point_rows = np.flatnonzero(in_data_range(points[:, :3], self.range_lo, self.range_hi))
            if len(point_rows) == 0:
                raise DataError(
                    keyframe.lidar_path,
                    f"no LiDAR point of sample {keyframe.token} is left after the {cfg.close_radius} m close "
                    f"filter and the range filter {self.range_lo.tolist()} .. {self.range_hi.tolist()}",
                )

        augs = [sample_image_aug(cfg, (cam.width, cam.height), rng) for cam in keyframe.cameras]
        h, w = cfg.image_size
        images, lidar2img, img_aug = torch.zeros((0, 3, h, w)), np.zeros((0, 4, 4)), np.zeros((0, 4, 4))
        if self.loads_images:
            images = normalize_images(
                [load_augmented_image(cam.path, aug, draft=cfg.jpeg_draft) for cam, aug in zip(keyframe.cameras, augs)],
                cfg.mean, cfg.std,
            )
            img_aug = np.stack([aug.matrix() for aug in augs])
            lidar2img = np.stack([fold_lidar2img(cam.lidar2img, m, lidar_aug_m)
                                  for cam, m in zip(keyframe.cameras, img_aug)])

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

        if point_rows is not None:
            if rng is not None and cfg.shuffle_points:
                point_rows = point_rows[rng.permutation(len(point_rows))]
            points = np.take(points, point_rows, axis=0)  # range filter and shuffle in one gather (take: ~10x
            # faster than points[rows] for (P, 5) rows, same values)

        return Sample(
            points=torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32)),
            images=images,
            lidar2img=torch.from_numpy(lidar2img).float(),
            img_aug=torch.from_numpy(img_aug).float(),
            lidar_aug=torch.from_numpy(lidar_aug_m).float(),
            boxes=torch.from_numpy(boxes).float(),
            labels=torch.from_numpy(labels),
            token=keyframe.token,
        )
