"""Augmentation sampling and application: ranges, the test setting, exact pixel maps, boxes."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from unim2ae.data.config import DataConfig
from unim2ae.data.transforms import (
    ImageAug,
    LidarAug,
    load_augmented_image,
    normalize_image,
    reference_augmented_image,
    sample_image_aug,
    sample_lidar_aug,
    transform_boxes,
    transform_xyz,
)


def _front_jpeg(index):
    return index.keyframes[0].camera("CAM_FRONT").path


def test_test_setting_matches_official_numbers():
    # official test setting at 1600x900: r = 0.48 -> 768x432, crop (32, 176), no flip (reference §1.2)
    aug = sample_image_aug(DataConfig.paper(), (1600, 900), None)
    assert aug == ImageAug((1600, 900), (768, 432), (32, 176, 736, 432), False)
    np.testing.assert_allclose(aug.matrix()[:2], [[0.48, 0, 0, -32], [0, 0.48, 0, -176]])
    tiny = sample_image_aug(DataConfig.tiny(), (1600, 900), None)
    assert tiny.out_size == (352, 128) and tiny.crop[3] == tiny.resize_dims[1]


def test_paper_config_is_the_official_pipeline():
    """The numbers of the issue / reference §1.2, written out so a drift in the defaults is caught."""
    cfg = DataConfig.paper()
    assert cfg.image_size == (256, 704) and cfg.resize_lim == (0.44, 0.61) and cfg.bot_pct_lim == (0.0, 0.0)
    assert cfg.flip_prob == 0.5 and cfg.rot_lim == (-0.3925, 0.3925) and cfg.scale_lim == (0.95, 1.05)
    assert cfg.bev_flip_prob == 0.5 and cfg.num_sweeps == 9 and cfg.close_radius == 2.0
    assert cfg.mean == (0.485, 0.456, 0.406) and cfg.std == (0.229, 0.224, 0.225)


@pytest.mark.parametrize("cfg", [DataConfig.paper(), DataConfig.tiny()], ids=["paper", "tiny"])
def test_random_image_aug_ranges(cfg):
    fh, fw = cfg.image_size
    flips = []
    for seed in range(200):
        aug = sample_image_aug(cfg, (1600, 900), np.random.default_rng(seed))
        w, h = aug.resize_dims
        assert int(1600 * cfg.resize_lim[0]) <= w <= int(1600 * cfg.resize_lim[1])
        assert aug.out_size == (fw, fh)
        assert aug.crop[3] == h  # bottom rows kept (bot_pct 0)
        assert 0 <= aug.crop[0] <= w - fw
        flips.append(aug.flip)
        assert aug == sample_image_aug(cfg, (1600, 900), np.random.default_rng(seed))  # reproducible
    assert 0.35 < np.mean(flips) < 0.65


def test_image_too_small_for_crop_is_a_clear_error():
    with pytest.raises(ValueError, match="lower than the 704x256 crop"):
        sample_image_aug(DataConfig.paper(), (800, 450), None)  # 0.48 -> 384 x 216: too few rows


def test_resize_narrower_than_the_crop_pads_black_on_the_right(real_index):
    """The official U(0.38, 0.55): below 0.44 a 1600-px image is narrower than the 704-px crop; the crop starts at
    its left edge and PIL pads the rest black -- ours (only the image part resampled) equals resize-then-crop."""
    from dataclasses import replace

    cfg = replace(DataConfig.paper(), resize_lim=(0.40, 0.40), rot_lim_deg=(0.0, 0.0))
    aug = sample_image_aug(cfg, (1600, 900), np.random.default_rng(0))
    assert aug.resize_dims == (640, 360) and aug.crop == (0, 104, 704, 360) and aug.out_size == (704, 256)
    path = _front_jpeg(real_index)
    for flip in (False, True):
        a = ImageAug(aug.src_size, aug.resize_dims, aug.crop, flip)
        ours = np.asarray(load_augmented_image(path, a, draft=False), dtype=np.int16)
        drafted = np.asarray(load_augmented_image(path, a, draft=True), dtype=np.int16)
        ref = np.asarray(reference_augmented_image(path, a), dtype=np.int16)
        black = slice(0, 64) if flip else slice(640, 704)  # the flip moves the strip to the left
        image = slice(64, 704) if flip else slice(0, 640)
        for x in (ours, drafted, ref):
            assert x.shape == (256, 704, 3) and not x[:, black].any() and x[:, image].mean() > 20
        assert np.abs(ours - ref).max() <= 1  # rounding of the bicubic sums only
    # the matrix still maps the original image: its right edge lands at column 640 of the output
    m = ImageAug(aug.src_size, aug.resize_dims, aug.crop, False).matrix()
    np.testing.assert_allclose((m @ np.array([1600.0, 500.0, 1.0, 1.0]))[0], 640.0, atol=1e-6)


def test_config_for_smaller_source_images():
    cfg = DataConfig.tiny().for_source_width(800)
    assert cfg.resize_lim == (0.44, 0.61) and cfg.test_resize == 0.48
    aug = sample_image_aug(cfg, (800, 450), None)
    assert aug.resize_dims == (384, 216) and aug.out_size == (352, 128)


def test_config_validation():
    with pytest.raises(ValueError, match="multiples of 32"):
        DataConfig(image_size=(250, 704))
    with pytest.raises(ValueError, match="low > high"):
        DataConfig(resize_lim=(0.6, 0.4))


def test_box_resize_equals_resize_then_crop(real_index):
    """Resampling only the crop (PIL box) is the official resize -> crop -> flip."""
    path = _front_jpeg(real_index)
    for seed in range(3):
        aug = sample_image_aug(DataConfig.paper(), (1600, 900), np.random.default_rng(seed))
        ours = np.asarray(load_augmented_image(path, aug, draft=False), dtype=np.int16)
        ref = np.asarray(reference_augmented_image(path, aug), dtype=np.int16)
        assert ours.shape == ref.shape == (256, 704, 3)
        assert np.abs(ours - ref).max() <= 1  # rounding of the bicubic sums only


def test_flip_mirrors_pixels(real_index):
    path = _front_jpeg(real_index)
    base = sample_image_aug(DataConfig.paper(), (1600, 900), np.random.default_rng(1))
    plain = ImageAug(base.src_size, base.resize_dims, base.crop, False)
    flipped = ImageAug(base.src_size, base.resize_dims, base.crop, True)
    a = np.asarray(load_augmented_image(path, plain))
    b = np.asarray(load_augmented_image(path, flipped))
    np.testing.assert_array_equal(b, a[:, ::-1])
    # and the matrix sends pixel centre i to W - 1 - i
    w = plain.out_size[0]
    u = np.array([0.5, 10.5, w - 0.5])
    to_plain, to_flip = plain.matrix(), flipped.matrix()
    src = (u + plain.crop[0]) / plain.scale_xy[0]
    pts = np.stack([src, np.full_like(src, 300.0), np.zeros_like(src), np.ones_like(src)])
    np.testing.assert_allclose((to_flip @ pts)[0], w - (to_plain @ pts)[0])


def test_draft_decode_is_geometrically_exact(real_index):
    """DCT-scaled decode differs from a full decode only by resampling noise, never by a shift."""
    path = _front_jpeg(real_index)
    # (resize, crop): 1/2-size drafts for the first two, a 1/4-size draft for the last
    cases = [((720, 405), (8, 149, 712, 405)), ((480, 270), (16, 14, 464, 270)), ((320, 180), (8, 20, 296, 180))]
    for dims, crop in cases:
        aug = ImageAug((1600, 900), dims, crop, False)
        drafted = np.asarray(load_augmented_image(path, aug, draft=True), dtype=np.float64)
        full = np.asarray(load_augmented_image(path, aug, draft=False), dtype=np.float64)
        same = np.abs(drafted - full).mean()
        shifted = min(np.abs(drafted[:, 1:] - full[:, :-1]).mean(), np.abs(drafted[1:] - full[:-1]).mean())
        assert same < 1.5 and same < shifted / 2, (dims, same, shifted)


def test_draft_really_reduces_the_decode(real_index):
    img = Image.open(_front_jpeg(real_index))
    mode, box = img.draft("RGB", (704, 396))
    img.load()
    assert img.size == (800, 450) and box == (0, 0, 800.0, 450.0)


@pytest.mark.parametrize("draft, decoded", [(True, (800, 450)), (False, (1600, 900))])
def test_dataset_decodes_at_reduced_size(real_index, paper_grid, monkeypatch, draft, decoded):
    """The pipeline's JPEGs are decoded at 1/2 size in the test setting (768x432 <= 800x450), not in full."""
    from dataclasses import replace

    from unim2ae.data.dataset import PretrainDataset

    sizes = []
    resize = Image.Image.resize

    def spy(self, *args, **kwargs):
        sizes.append(self.size)
        return resize(self, *args, **kwargs)

    monkeypatch.setattr(Image.Image, "resize", spy)
    cfg = replace(DataConfig.paper(), jpeg_draft=draft)
    PretrainDataset(real_index, cfg, paper_grid, train=False)[0]
    assert sizes == [decoded] * len(real_index.keyframes[0].cameras)


def test_normalize_image():
    img = Image.new("RGB", (4, 2), (255, 0, 128))
    cfg = DataConfig.paper()
    t = normalize_image(img, cfg.mean, cfg.std)
    assert t.shape == (3, 2, 4) and t.dtype == torch.float32
    expect = [(1 - cfg.mean[0]) / cfg.std[0], (0 - cfg.mean[1]) / cfg.std[1], (128 / 255 - cfg.mean[2]) / cfg.std[2]]
    torch.testing.assert_close(t[:, 0, 0], torch.tensor(expect, dtype=torch.float32))


def test_lidar_aug_ranges_and_identity():
    cfg = DataConfig.paper()
    assert LidarAug() == sample_lidar_aug(cfg, None)
    np.testing.assert_array_equal(LidarAug().matrix(), np.eye(4))
    draws = [sample_lidar_aug(cfg, np.random.default_rng(s)) for s in range(200)]
    assert all(cfg.rot_lim[0] <= d.rotation <= cfg.rot_lim[1] for d in draws)
    assert all(cfg.scale_lim[0] <= d.scale <= cfg.scale_lim[1] for d in draws)
    assert 0.35 < np.mean([d.flip_y for d in draws]) < 0.65


def _corners(b: np.ndarray) -> np.ndarray:
    """``(M, 9)`` boxes -> ``(M, 4, 2)`` BEV corners."""
    x, y, l, w, yaw = b[:, 0], b[:, 1], b[:, 3], b[:, 4], b[:, 6]
    dx = np.array([0.5, 0.5, -0.5, -0.5])[None] * l[:, None]
    dy = np.array([0.5, -0.5, -0.5, 0.5])[None] * w[:, None]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    return np.stack([x[:, None] + c * dx - s * dy, y[:, None] + s * dx + c * dy], axis=-1)


@pytest.mark.parametrize("flip", [False, True])
def test_box_transform_agrees_with_point_transform(flip):
    rng = np.random.default_rng(0)
    boxes = np.concatenate(
        [rng.uniform(-40, 40, (20, 3)), rng.uniform(0.5, 5, (20, 3)), rng.uniform(-np.pi, np.pi, (20, 1)),
         rng.uniform(-3, 3, (20, 2))],
        axis=1,
    )
    m = LidarAug(0.3, 1.04, flip).matrix()
    out = transform_boxes(boxes, m)
    corners = _corners(boxes).reshape(-1, 2)
    moved = transform_xyz(np.concatenate([corners, np.zeros((len(corners), 1))], 1), m)[:, :2].reshape(-1, 4, 2)
    got = _corners(out)
    # same corner set (a mirror reverses their order)
    for a, b in zip(moved, got):
        d = np.linalg.norm(a[:, None] - b[None], axis=-1)
        assert d.min(axis=1).max() < 1e-9
    np.testing.assert_allclose(out[:, 3:6], boxes[:, 3:6] * 1.04)
    np.testing.assert_allclose(out[:, 7:9], boxes[:, 7:9] @ m[:2, :2].T)
    np.testing.assert_allclose(out[:, 2], boxes[:, 2] * 1.04)
    # heading follows the matrix: the box's +x end moves with the points
    head = boxes[:, :2] + 0.5 * boxes[:, 3:4] * np.stack([np.cos(boxes[:, 6]), np.sin(boxes[:, 6])], 1)
    head_moved = transform_xyz(np.concatenate([head, np.zeros((20, 1))], 1), m)[:, :2]
    head_out = out[:, :2] + 0.5 * out[:, 3:4] * np.stack([np.cos(out[:, 6]), np.sin(out[:, 6])], 1)
    np.testing.assert_allclose(head_out, head_moved, atol=1e-9)


def test_transform_xyz_keeps_features():
    pts = np.array([[1.0, 2.0, 3.0, 40.0, 0.25]], dtype=np.float32)
    out = transform_xyz(pts, LidarAug(np.pi / 2, 2.0, False).matrix())
    np.testing.assert_allclose(out, [[-4.0, 2.0, 6.0, 40.0, 0.25]], atol=1e-6)
    assert out.dtype == np.float32
