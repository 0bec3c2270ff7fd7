"""PretrainDataset loads only what the model reads (``modalities``), and the loader's fast helpers give
the same values as the plain formulas."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from PIL import Image

from unim2ae.data import dataset as dataset_mod
from unim2ae.data.batch import collate
from unim2ae.data.config import DataConfig
from unim2ae.data.dataset import PretrainDataset, in_data_range, projects_any
from unim2ae.data.transforms import normalize_image, normalize_images, transform_xyz

CFG = replace(DataConfig.tiny(), image_size=(64, 192), resize_lim=(0.12, 0.125), test_resize=0.12,
              pad_empty_sweeps=True)


def _sample(real_index, grid, modalities, monkeypatch=None, epoch=3):
    ds = PretrainDataset(real_index, CFG, grid, train=True, seed=5, modalities=modalities)
    ds.set_epoch(epoch)
    return ds[0]


def _count_calls(monkeypatch, obj, name):
    calls = []
    original = getattr(obj, name)

    def counted(*a, **k):
        calls.append(a[0] if a else None)
        return original(*a, **k)

    monkeypatch.setattr(obj, name, counted)
    return calls


def test_lidar_only_opens_no_image_and_keeps_the_points(real_index, paper_grid, monkeypatch):
    both = _sample(real_index, paper_grid, "both")
    opened = _count_calls(monkeypatch, Image, "open")
    lidar = _sample(real_index, paper_grid, "lidar")
    assert opened == []
    assert torch.equal(lidar.points, both.points)  # same draws: same augmentation and shuffle
    assert torch.equal(lidar.lidar_aug, both.lidar_aug) and torch.equal(lidar.boxes, both.boxes)
    assert lidar.images.shape == (0, 3, *CFG.image_size)
    assert lidar.lidar2img.shape == lidar.img_aug.shape == (0, 4, 4)
    batch = collate([lidar, lidar])
    assert batch.batch_size == 2 and batch.points.shape[0] == 2 * both.points.shape[0]


def test_camera_only_loads_no_sweep_and_keeps_the_images(real_index, paper_grid, monkeypatch):
    both = _sample(real_index, paper_grid, "both")
    loaded = _count_calls(monkeypatch, dataset_mod, "load_points")
    camera = _sample(real_index, paper_grid, "camera")
    assert len(loaded) == 1  # the key frame only, for the calibration check (no sweep, no padding)
    assert torch.equal(camera.images, both.images)
    assert torch.equal(camera.lidar2img, both.lidar2img) and torch.equal(camera.img_aug, both.img_aug)
    assert camera.points.shape == (0, 5)
    loaded.clear()
    ds = PretrainDataset(real_index, replace(CFG, check_projection=False), paper_grid, modalities="camera")
    ds[0]
    assert loaded == []


def test_unknown_modalities_is_an_error(real_index, paper_grid):
    with pytest.raises(ValueError, match="modalities"):
        PretrainDataset(real_index, CFG, paper_grid, modalities="radar")


def test_normalize_images_equals_stacked_normalize_image():
    rng = np.random.default_rng(0)
    imgs = [Image.fromarray(rng.integers(0, 256, (8, 12, 3), dtype=np.uint8)) for _ in range(3)]
    mean, std = DataConfig.paper().mean, DataConfig.paper().std
    want = torch.stack([normalize_image(im, mean, std) for im in imgs])
    assert torch.equal(normalize_images(imgs, mean, std), want)
    with pytest.raises(ValueError, match="sizes"):
        normalize_images([imgs[0], imgs[0].resize((4, 4))], mean, std)


def test_in_data_range_float32_matches_float64_at_the_bounds():
    lo, hi = np.array([-49.95, -49.95, -4.95]), np.array([49.95, 49.95, 2.95])
    edges = []
    for b in np.concatenate([lo, hi]):
        f = np.float32(b)
        edges += [np.nextafter(f, np.float32(-np.inf)), f, np.nextafter(f, np.float32(np.inf))]
    vals = np.array(edges + [0.0, 100.0, -100.0], dtype=np.float32)
    xyz = np.stack(np.meshgrid(vals, vals[:7], vals[-5:], indexing="ij"), -1).reshape(-1, 3)
    want = ((xyz.astype(np.float64) > lo) & (xyz.astype(np.float64) < hi)).all(1)
    got = in_data_range(xyz, lo, hi)
    assert got.dtype == bool and np.array_equal(got, want) and want.any() and not want.all()


def test_transform_xyz_matches_the_row_formula():
    rng = np.random.default_rng(1)
    pts = rng.normal(0, 30, (1000, 5)).astype(np.float32)
    a, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = 1.03 * a, rng.normal(size=3)
    want = pts.copy()
    want[:, :3] = (pts[:, :3].astype(np.float64) @ m[:3, :3].T + m[:3, 3]).astype(np.float32)
    got = transform_xyz(pts, m)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-5)
    assert np.array_equal(got[:, 3:], pts[:, 3:]) and got.dtype == np.float32


def test_projects_any_agrees_with_the_full_count():
    k = np.array([[100.0, 0, 50, 0], [0, 100.0, 50, 0], [0, 0, 1, 0], [0, 0, 0, 1]])  # camera looks along +z
    behind = np.tile([[0.0, 0.0, -5.0]], (500, 1))
    one_in_front = behind.copy()
    one_in_front[137] = [0.0, 0.0, 5.0]  # not on the stride-64 subset
    assert not projects_any(behind, k, 100, 100)
    assert projects_any(one_in_front, k, 100, 100)
