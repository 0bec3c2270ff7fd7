"""Image rotation (official ImageAug3D ±5.4°): the matrix, the pixels (PIL affine), the folded lidar2img."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from PIL import Image

from unim2ae.data.config import DataConfig
from unim2ae.data.dataset import PretrainDataset
from unim2ae.data.detection.config import DetectionDataConfig
from unim2ae.data.transforms import (
    ImageAug,
    image_rotation_matrix,
    load_augmented_image,
    reference_augmented_image,
    rotate_image,
    sample_image_aug,
)
from unim2ae.geometry.augmentation import fold_lidar2img, image_aug_matrix, image_aug_to_homography
from unim2ae.geometry.projection import in_image, project_points

ROT = replace(DataConfig.paper(), rot_lim_deg=(-5.4, 5.4))


def _apply(m: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """A (4, 4) pixel map on (K, 2) continuous pixel coordinates."""
    return uv @ m[:2, :2].T + m[:2, 3]


def test_rotation_matrix_geometry():
    w, h = 704, 256
    np.testing.assert_allclose(image_rotation_matrix(0.0, (w, h)), np.eye(4), atol=0)
    centre = np.array([[w / 2, h / 2]])
    np.testing.assert_allclose(_apply(image_rotation_matrix(5.4, (w, h)), centre), centre, atol=1e-12)
    # counter-clockwise on screen (v down): a point right of the centre goes up
    right = np.array([[w / 2 + 100.0, h / 2]])
    np.testing.assert_allclose(_apply(image_rotation_matrix(90.0, (w, h)), right), [[w / 2, h / 2 - 100.0]],
                               atol=1e-9)
    # official §5.1 form: A = [[c, s], [-s, c]], t = b - A b
    phi = np.deg2rad(-3.0)
    a = np.array([[np.cos(phi), np.sin(phi)], [-np.sin(phi), np.cos(phi)]])
    m = image_rotation_matrix(-3.0, (w, h))
    np.testing.assert_allclose(m[:2, :2], a)
    np.testing.assert_allclose(m[:2, 3], centre[0] - a @ centre[0])
    assert (m[2] == [0, 0, 1, 0]).all() and (m[3] == [0, 0, 0, 1]).all()  # depth row untouched


def test_aug_matrix_composes_rotation_after_resize_crop_flip():
    aug = ImageAug((1600, 900), (800, 450), (40, 194, 744, 450), True, 4.0)
    base = image_aug_matrix(aug.scale_xy, aug.crop[:2], True, 704)
    np.testing.assert_allclose(aug.matrix(), image_rotation_matrix(4.0, (704, 256)) @ base, atol=1e-12)
    assert np.array_equal(replace(aug, rotation=0.0).matrix(), base)  # no rotation: today's matrix exactly


def test_sampling_rotation_per_camera_in_training_only():
    rots = []
    for seed in range(200):
        rng = np.random.default_rng(seed)
        augs = [sample_image_aug(ROT, (1600, 900), rng) for _ in range(6)]
        rots += [a.rotation for a in augs]
        # the rotation is drawn last: the first camera's resize/crop/flip are those drawn without rotation
        plain = sample_image_aug(DataConfig.paper(), (1600, 900), np.random.default_rng(seed))
        assert replace(augs[0], rotation=0.0) == plain
    rots = np.array(rots)
    assert (np.abs(rots) <= 5.4).all() and rots.min() < -4.5 and rots.max() > 4.5
    assert len(np.unique(rots)) == len(rots)  # one draw per camera
    assert sample_image_aug(ROT, (1600, 900), None).rotation == 0.0  # test setting
    assert DataConfig.paper().rot_lim_deg == (0.0, 0.0)  # official pre-training: no image rotation
    with pytest.raises(ValueError, match="rot_lim_deg"):
        DataConfig(rot_lim_deg=(3.0, -3.0))


def test_detection_presets():
    assert DetectionDataConfig.fusion().base.rot_lim_deg == (-5.4, 5.4)
    assert DetectionDataConfig.paper().base.rot_lim_deg == (0.0, 0.0)  # LiDAR-only: images are not read


def test_pil_affine_rotation_equals_official_image_rotate():
    """Our resample (PIL affine with the inverse of our matrix) is ``Image.rotate`` (the official op)."""
    rng = np.random.default_rng(0)
    img = Image.fromarray(rng.integers(0, 256, (256, 704, 3), dtype=np.uint8))
    for deg in (-5.4, -1.3, 2.0, 5.4):
        ours = np.asarray(rotate_image(img, deg))
        official = np.asarray(img.rotate(deg))
        assert (ours == official).all(axis=2).mean() > 0.999, deg


def _dot_image(tmp_path, size, centre, radius=8):
    """A black PNG of ``size = (W, H)`` with a white square dot of ``2·radius`` px a side around ``centre``."""
    a = np.zeros((size[1], size[0], 3), dtype=np.uint8)
    cu, cv = centre
    a[int(cv) - radius:int(cv) + radius, int(cu) - radius:int(cu) + radius] = 255
    path = tmp_path / "dot.png"
    Image.fromarray(a).save(path)
    return path


def _centroid(img) -> np.ndarray:
    a = np.asarray(img, dtype=np.float64).mean(axis=2)
    v, u = np.nonzero(a > 0)
    wts = a[v, u]
    assert wts.sum() > 0, "the dot left the image"
    return np.array([(u + 0.5) @ wts, (v + 0.5) @ wts]) / wts.sum()  # continuous pixel coordinates


@pytest.mark.parametrize("flip", [False, True])
@pytest.mark.parametrize("deg", [-5.4, 3.0, 5.4])
def test_dot_moves_to_img_aug_at_its_pixel(tmp_path, flip, deg):
    """A bright dot at a known pixel lands where ``img_aug`` sends it, with resize, crop, flip and rotation."""
    src = (800, 450)
    dots = [(300.0, 360.0), (150.0, 300.0), (650.0, 380.0)]  # inside the crop under every rotation
    for k, centre in enumerate(dots):
        path = _dot_image(tmp_path, src, centre)
        aug = ImageAug(src, (880, 495), (60, 239, 764, 495), flip, deg)  # r = 1.1, bottom 256 rows kept
        out = load_augmented_image(path, aug)
        assert out.size == (704, 256)
        want = _apply(aug.matrix(), np.array([centre]))[0]
        got = _centroid(out)
        assert np.abs(got - want).max() < 0.2, (k, got, want)  # measured <= 0.06; half a pixel off: 0.5
        # the wrong rotation sense or centre would move it by pixels
        wrong = _apply(replace(aug, rotation=-deg).matrix(), np.array([centre]))[0]
        assert np.abs(wrong - want).max() > 3.0
        # the literal official chain (full resize, crop, flip, Image.rotate) puts it there too
        assert np.abs(_centroid(reference_augmented_image(path, aug)) - want).max() < 0.2


def test_folded_lidar2img_with_rotation_on_the_real_frame(real_index, paper_grid):
    """lidar2img = H(img_aug) @ raw @ inv(lidar_aug) with rotated images, and projecting the augmented points
    with it equals rotating (img_aug) the raw projection of the un-augmented points."""
    ds = PretrainDataset(real_index, replace(ROT, shuffle_points=False), paper_grid, train=True, seed=3)
    s = ds[0]
    k = real_index.keyframes[0]
    raw_xyz = torch.from_numpy(
        np.asarray(s.points[:, :3].double().numpy() @ np.linalg.inv(s.lidar_aug.double().numpy())[:3, :3].T))
    rotations = []
    for c, cam in enumerate(k.cameras):
        a, la = s.img_aug[c].double().numpy(), s.lidar_aug.double().numpy()
        rotations.append(abs(a[0, 1]) / abs(a[0, 0]))  # tan of the rotation (flip or not)
        np.testing.assert_allclose(s.lidar2img[c].double().numpy(), fold_lidar2img(cam.lidar2img, a, la),
                                   rtol=1e-6, atol=1e-3)
        np.testing.assert_allclose(s.lidar2img[c].double().numpy(),
                                   image_aug_to_homography(a) @ cam.lidar2img @ np.linalg.inv(la),
                                   rtol=1e-6, atol=1e-3)
        uv, _, front = project_points(s.points[:, :3], s.lidar2img[c])
        uv_raw, _, front_raw = project_points(raw_xyz.float(), torch.from_numpy(cam.lidar2img))
        sel = front & front_raw & in_image(uv, front, 704, 256)
        assert sel.sum() > 50
        want = _apply(a, uv_raw[sel].double().numpy())
        assert np.abs(uv[sel].double().numpy() - want).max() < 0.5
    assert max(rotations) > np.tan(np.deg2rad(0.5))  # the sample really is rotated
