"""Fixtures of the camera-path tests: the real frame through the fusion detection pipeline (global LiDAR
augmentation with translation, per-camera resize / crop / flip) plus an extra in-plane image rotation folded the
way the official ImageAug3D folds its +-5.4 degree rotation, and an independent step-by-step geometry."""

from __future__ import annotations

import json
from dataclasses import dataclass, replace

import numpy as np
import pytest

from unim2ae.data.detection import DetectionDataConfig, DetectionDataset
from unim2ae.data.nuscenes import CAMERAS, NuScenesIndex
from unim2ae.geometry.augmentation import image_aug_to_homography
from unim2ae.geometry.voxel_grid import VoxelGrid

DET_GRID = VoxelGrid((-54.0, -54.0, -5.0, 54.0, 54.0, 3.0), (0.15, 0.15, 8.0))  # test data (the paper grid)


def rotation_about_centre(angle: float, width: int, height: int) -> np.ndarray:
    """``(4, 4)`` pixel transform of the official image rotation (§5.1): ``A = [[c, s], [-s, c]]`` about the centre."""
    c, s = np.cos(angle), np.sin(angle)
    a = np.array([[c, s], [-s, c]])
    centre = np.array([width, height]) / 2.0
    m = np.eye(4)
    m[:2, :2] = a
    m[:2, 3] = centre - a @ centre
    return m


@dataclass(frozen=True)
class AugFrame:
    """The augmented real sample, float64 numpy. ``lidar2img`` / ``img_aug`` ``(6, 4, 4)``, ``lidar_aug (4, 4)``,
    ``points (P, 3)`` augmented LiDAR frame; ``lidar2cam`` / ``cam2img`` raw calibration from expected.json."""

    points: np.ndarray
    lidar2img: np.ndarray
    img_aug: np.ndarray
    lidar_aug: np.ndarray
    lidar2cam: np.ndarray
    cam2img: np.ndarray
    image_hw: tuple[int, int]

    def pixel_to_lidar(self, k: int, u: float, v: float, d: float) -> np.ndarray:
        """The official chain (§5.4 e): undo the image aug, back-project with K, camera -> LiDAR, LiDAR aug."""
        a = self.img_aug[k]
        g = np.linalg.solve(a[:3, :3], np.array([u, v, d]) - a[:3, 3])
        p_cam = np.linalg.solve(self.cam2img[k], np.array([g[0] * d, g[1] * d, d]))
        p = np.linalg.solve(self.lidar2cam[k], np.append(p_cam, 1.0))
        return (self.lidar_aug @ p)[:3]

    def lidar_to_pixels(self, k: int, p_aug: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The inverse chain for ``(P, 3)`` augmented points: ``(P, 2)`` pixels on the augmented image and ``(P,)``
        camera depths (undo the LiDAR aug, raw calibration, divide by depth, image aug)."""
        p = np.linalg.solve(self.lidar_aug, np.c_[p_aug, np.ones(len(p_aug))].T)  # (4, P)
        pc = (self.lidar2cam[k] @ p)[:3]
        uv = (self.cam2img[k] @ pc)[:2] / pc[2]
        uv_aug = self.img_aug[k] @ np.r_[uv, np.zeros((1, uv.shape[1])), np.ones((1, uv.shape[1]))]
        return uv_aug[:2].T, pc[2]


@pytest.fixture(scope="session")
def aug_frame(real_frame, tmp_path_factory) -> AugFrame:
    index = NuScenesIndex.build(real_frame, "v1.0-mini", cache_dir=tmp_path_factory.mktemp("lss_index"))
    cfg = DetectionDataConfig.fusion()
    cfg = replace(cfg, base=replace(cfg.base, jpeg_draft=True))
    s = DetectionDataset(index, cfg, DET_GRID, train=True, seed=3)[0]
    lidar_aug = s.lidar_aug.double().numpy()
    assert not np.allclose(lidar_aug, np.eye(4)) and np.abs(lidar_aug[:3, 3]).max() > 1e-3  # translated too
    H, W = s.images.shape[-2:]
    expected = json.loads((real_frame / "expected.json").read_text())
    cams = [expected["cameras"][name] for name in CAMERAS]
    img_aug, lidar2img = [], []
    for k, (ia, l2i) in enumerate(zip(s.img_aug.double().numpy(), s.lidar2img.double().numpy())):
        rot = rotation_about_centre(np.deg2rad(5.4 * (k - 2.5) / 2.5), W, H)  # -5.4 ... +5.4 degrees
        img_aug.append(rot @ ia)
        lidar2img.append(image_aug_to_homography(rot) @ l2i)
    return AugFrame(
        points=s.points[:, :3].double().numpy(), lidar2img=np.stack(lidar2img), img_aug=np.stack(img_aug),
        lidar_aug=lidar_aug, lidar2cam=np.stack([np.asarray(c["lidar2cam"]) for c in cams]),
        cam2img=np.stack([np.asarray(c["cam2img"]) for c in cams]), image_hw=(int(H), int(W)),
    )
