"""The detection fine-tuning dataset: one keyframe -> :class:`~unim2ae.data.batch.Sample` with GT boxes.

Axis names: ``P`` points, ``Ncam`` cameras, ``M`` boxes.

Per keyframe (reference §2.2; the order of the official train pipeline):
1. points: key frame + ``base.num_sweeps`` sweeps (random ones in training), the pre-training loader;
2. annotations (§2.1): boxes kept by ``num_lidar_pts + num_radar_pts > 0`` in training (the official
   ``use_valid_flag``), ``num_lidar_pts > 0`` otherwise; NaN velocity -> 0;
3. GT paste (training, ``epoch < gt_paste_stop_epoch``, with a database);
4. per camera image augmentation (optional, ``load_images``);
5. global augmentation ``A = F * S * T * Rz`` (:mod:`unim2ae.data.detection.augment`) on points and
   boxes, folded into ``lidar2img = H(img_aug) @ K @ lidar2cam @ inv(A)``;
6. points strictly inside the grid's range; boxes whose BEV centre is strictly inside it; boxes of the
   10 classes; yaw in ``[-pi, pi)``; point shuffle (training).

``labels`` index :data:`~unim2ae.downstream.detection.classes.DETECTION_CLASSES` (the official order).
Randomness: ``numpy.random.default_rng((seed, epoch, key))`` with ``key`` the item's index (the CBGS
wrapper passes its own index, so two copies of one frame differ), and the paste's permutations
seeded by ``(seed, epoch, class)``: a sample is a pure function of ``(seed, epoch, key)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from unim2ae.data.batch import Sample
from unim2ae.data.dataset import count_in_image, data_range, in_data_range, load_key, load_multisweep
from unim2ae.data.detection.augment import apply_global_aug, sample_global_aug
from unim2ae.data.detection.config import DetectionDataConfig
from unim2ae.data.detection.fraction import label_fraction_rows
from unim2ae.data.detection.gt_database import GTDatabase, ObjectSampler, detection_annotations
from unim2ae.data.errors import DataError
from unim2ae.data.index_table import KeyframeTable
from unim2ae.data.nuscenes import KeyframeRecord, NuScenesIndex
from unim2ae.data.transforms import load_augmented_image, normalize_image, sample_image_aug
from unim2ae.downstream.detection.classes import DETECTION_CLASSES, NUM_CLASSES, detection_label
from unim2ae.geometry.augmentation import fold_lidar2img
from unim2ae.geometry.voxel_grid import VoxelGrid


# ---- pure helpers ----------------------------------------------------------------------------------
def _table_labels(table: KeyframeTable, use_valid_flag: bool) -> list[np.ndarray]:
    """Per keyframe of a table, the detection labels of its kept boxes, straight from the columns."""
    cols = table.cols
    names = cols["box_class"]
    lut = {n: detection_label(n.decode("utf-8") or None) for n in np.unique(names)} if len(names) else {}
    labels = np.array([lut[n] for n in names], dtype=np.int64)
    pts = cols["box_num_pts"]
    mask = (pts.sum(axis=1) > 0) if use_valid_flag else (pts[:, 0] > 0)
    offsets = cols["kf_box_offsets"]
    out = []
    for r in table.rows:
        b0, b1 = offsets[r], offsets[r + 1]
        lab = labels[b0:b1][mask[b0:b1]]
        out.append(lab[lab >= 0])
    return out


def frame_labels_of(keyframes: Sequence[KeyframeRecord], use_valid_flag: bool) -> list[np.ndarray]:
    """``[(M_i,) int64]`` per keyframe: the detection labels of its kept boxes (the CBGS input)."""
    if isinstance(keyframes, KeyframeTable):
        return _table_labels(keyframes, use_valid_flag)
    out = []
    for kf in keyframes:
        _, lab = detection_annotations(kf, use_valid_flag)
        out.append(lab[lab >= 0])
    return out


def num_annotations(keyframes: Sequence[KeyframeRecord]) -> int:
    """Boxes of every category over the keyframes (0 for a split without annotations)."""
    if isinstance(keyframes, KeyframeTable):
        off = keyframes.cols["kf_box_offsets"]
        return int((off[keyframes.rows + 1] - off[keyframes.rows]).sum())
    return sum(len(k.boxes) for k in keyframes)


def select_rows(keyframes: Sequence[KeyframeRecord], rows: np.ndarray) -> Sequence[KeyframeRecord]:
    """The keyframes at ``rows``: a table view for a :class:`KeyframeTable`, else a tuple."""
    if isinstance(keyframes, KeyframeTable):
        return KeyframeTable(keyframes.cols, keyframes.root, keyframes.rows[rows])
    return tuple(keyframes[int(i)] for i in rows)


def check_calibration(keyframe: KeyframeRecord, key_xyz: np.ndarray) -> None:
    """Raise when a camera's raw calibration projects none of the key points ``(P, 3)`` into its image."""
    for cam in keyframe.cameras:
        if count_in_image(key_xyz, cam.lidar2img, cam.width, cam.height) == 0:
            raise DataError(
                cam.path,
                f"{cam.name} calibration projects none of the {len(key_xyz)} key LiDAR points of sample "
                f"{keyframe.token} into its {cam.width}x{cam.height} image with positive depth",
            )


def timestamps_of(keyframes: Sequence[KeyframeRecord]) -> np.ndarray:
    if isinstance(keyframes, KeyframeTable):
        return keyframes.cols["kf_timestamp_us"][keyframes.rows]
    return np.array([k.timestamp_us for k in keyframes], dtype=np.int64)


# ---- dataset -----------------------------------------------------------------------------------------
class DetectionDataset(torch.utils.data.Dataset):
    """Keyframes -> :class:`Sample` with augmented points, optional images and GT boxes.

    Args:
        keyframes: a :class:`NuScenesIndex` (all keyframes) or a sequence of records (e.g.
            ``index.select("train")``). In training the label fraction is applied here (timestamp order).
        cfg: see :class:`DetectionDataConfig`.
        grid: the detector's voxel grid; the point and box range filters are its range.
        train: training pipeline (valid-flag mask, paste, augmentation, shuffle); ``False``: the
            deterministic test setting (``num_lidar_pts > 0`` mask, no augmentation).
        seed: base seed; the loop calls :meth:`set_epoch` before each epoch.
        gt_database: required for training while ``cfg.gt_paste_stop_epoch > 0``.
    Raises:
        DataError: training on keyframes without any annotation (e.g. ``v1.0-test``).
        ValueError: training with a paste epoch but no database.
    """

    num_classes = NUM_CLASSES
    classes = DETECTION_CLASSES

    def __init__(
        self,
        keyframes: NuScenesIndex | Sequence[KeyframeRecord],
        cfg: DetectionDataConfig,
        grid: VoxelGrid,
        train: bool = True,
        seed: int = 0,
        gt_database: GTDatabase | None = None,
    ) -> None:
        if isinstance(keyframes, NuScenesIndex):
            keyframes = keyframes.keyframes
        if not isinstance(keyframes, KeyframeTable):
            keyframes = tuple(keyframes)
        if train and num_annotations(keyframes) == 0:
            where = keyframes.root if isinstance(keyframes, KeyframeTable) else None
            raise DataError(
                where,
                f"none of the {len(keyframes)} keyframes has an annotated box: a split without annotations "
                "(e.g. v1.0-test) cannot train a detector",
            )
        if train and cfg.label_fraction < 1.0:
            keyframes = select_rows(keyframes, label_fraction_rows(timestamps_of(keyframes), cfg.label_fraction))
        self.keyframes = keyframes
        self.cfg = cfg
        self.grid = grid
        self.train = train
        self.seed = int(seed)
        self.epoch = 0
        self.range_lo, self.range_hi = data_range(grid, cfg.base.range_margin)
        self.box_lo, self.box_hi = np.asarray(grid.min_xyz[:2]), np.asarray(grid.max_xyz[:2])
        if train and cfg.gt_paste_stop_epoch > 0 and gt_database is None:
            raise ValueError(
                f"DetectionDataset: gt_paste_stop_epoch={cfg.gt_paste_stop_epoch} needs a gt_database "
                "(build one with `unim2ae build-gt-database`, or set gt_paste_stop_epoch=-1)"
            )
        self.sampler = (
            ObjectSampler(gt_database, cfg.sample_groups, cfg.db_min_points, seed) if gt_database is not None else None
        )

    def __len__(self) -> int:
        return len(self.keyframes)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def rng(self, key: int) -> np.random.Generator | None:
        """The generator of item ``key`` this epoch (``None`` in test mode)."""
        return np.random.default_rng((self.seed, self.epoch, int(key))) if self.train else None

    def frame_labels(self) -> list[np.ndarray]:
        """Per keyframe, the labels of its boxes under the training mask (for CBGS)."""
        return frame_labels_of(self.keyframes, use_valid_flag=True)

    @property
    def pasting(self) -> bool:
        return self.train and self.sampler is not None and self.epoch < self.cfg.gt_paste_stop_epoch

    def __getitem__(self, index: int) -> Sample:
        return self.load(index, key=index)

    def load(self, index: int, key: int) -> Sample:
        """Keyframe ``index`` augmented with the randomness of item ``key``."""
        return self.make_sample(self.keyframes[index], int(key))

    # ---- the pipeline ----
    def make_sample(self, keyframe: KeyframeRecord, key: int) -> Sample:
        cfg, base = self.cfg, self.cfg.base
        rng = self.rng(key)
        key_pts = load_key(keyframe, base)
        if cfg.load_images and base.check_projection:
            check_calibration(keyframe, key_pts[:, :3])
        points = load_multisweep(keyframe, base, rng, key=key_pts)
        boxes, labels = detection_annotations(keyframe, use_valid_flag=self.train)
        if self.pasting:
            points, boxes, labels = self.sampler.paste(points, boxes, labels, self.epoch, key)

        img_augs = []
        if cfg.load_images:
            img_augs = [sample_image_aug(base, (c.width, c.height), rng) for c in keyframe.cameras]

        aug = sample_global_aug(rng, cfg.rot_lim, cfg.scale_lim, cfg.trans_std, cfg.flip_x_prob, cfg.flip_y_prob)
        aug_m = aug.matrix()
        points, boxes = apply_global_aug(points, boxes, aug_m)
        points = points[in_data_range(points[:, :3], self.range_lo, self.range_hi)]
        if len(points) == 0:
            raise DataError(
                keyframe.lidar_path,
                f"no LiDAR point of sample {keyframe.token} is left after the {base.close_radius} m close filter "
                f"and the range filter {self.range_lo.tolist()} .. {self.range_hi.tolist()}",
            )
        keep = in_data_range(boxes[:, :2], self.box_lo, self.box_hi) & (labels >= 0)
        boxes, labels = boxes[keep], labels[keep]

        h, w = base.image_size
        images, lidar2img, img_aug = torch.zeros((0, 3, h, w)), np.zeros((0, 4, 4)), np.zeros((0, 4, 4))
        if cfg.load_images:
            images = torch.stack([
                normalize_image(load_augmented_image(cam.path, ia, draft=base.jpeg_draft), base.mean, base.std)
                for cam, ia in zip(keyframe.cameras, img_augs)
            ])
            img_aug = np.stack([ia.matrix() for ia in img_augs])
            lidar2img = np.stack([fold_lidar2img(c.lidar2img, m, aug_m) for c, m in zip(keyframe.cameras, img_aug)])

        if rng is not None and base.shuffle_points:
            points = points[rng.permutation(len(points))]

        return Sample(
            points=torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32)),
            images=images,
            lidar2img=torch.from_numpy(lidar2img).float(),
            img_aug=torch.from_numpy(img_aug).float(),
            lidar_aug=torch.from_numpy(aug_m).float(),
            boxes=torch.from_numpy(np.ascontiguousarray(boxes)).float(),
            labels=torch.from_numpy(np.ascontiguousarray(labels, dtype=np.int64)),
            token=keyframe.token,
        )
