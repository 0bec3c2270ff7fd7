"""Frustum geometry: the official pixel / depth grid, and the folded-lidar2img inverse against the official
step-by-step chain on the augmented real frame (to 1e-3 m), under bf16 autocast, without touching its inputs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from unim2ae.downstream.camera.frustum import depth_bins, frustum, frustum_to_lidar
from unim2ae.geometry.projection import project_points

PAPER_DBOUND = (1.0, 60.0, 0.5)


def test_official_frustum_grid():
    f = frustum((256, 704), (32, 88), PAPER_DBOUND)
    assert f.shape == (118, 32, 88, 3) and f.dtype == torch.float32
    d, v, u = f[:, 0, 0, 2], f[0, :, 0, 1], f[0, 0, :, 0]
    torch.testing.assert_close(d, 1.0 + 0.5 * torch.arange(118.0))
    assert (float(d[-1]), float(u[-1]), float(v[-1])) == (59.5, 703.0, 255.0)
    assert float(u[1]) == pytest.approx(703 / 87) and float(v[1]) == pytest.approx(255 / 31)  # 8.0805, 8.2258
    assert torch.equal(f[5, 3, 7], torch.tensor([u[7], v[3], d[5]]))  # (u, v, d) at [k, i, j]
    assert depth_bins((1.0, 9.0, 1.0)).numel() == 8 and depth_bins((1.0, 9.5, 1.0)).numel() == 9
    with pytest.raises(ValueError, match="dbound"):
        depth_bins((5.0, 1.0, 0.5))


def test_frustum_to_lidar_matches_the_official_chain(aug_frame):
    H, W = aug_frame.image_hw
    f = frustum((H, W), (H // 8, W // 8), PAPER_DBOUND)
    l2i = torch.from_numpy(aug_frame.lidar2img).float()[None]  # (1, 6, 4, 4)
    before = l2i.clone()
    got = frustum_to_lidar(f, l2i)
    assert got.shape == (1, 6, 118, H // 8, W // 8, 3) and got.dtype == torch.float32
    assert torch.equal(l2i, before)
    rng = np.random.default_rng(0)
    for k in range(6):
        for _ in range(40):
            di, i, j = rng.integers(118), rng.integers(H // 8), rng.integers(W // 8)
            u, v, d = f[di, i, j].double().tolist()
            want = aug_frame.pixel_to_lidar(k, u, v, d)
            np.testing.assert_allclose(got[0, k, di, i, j].double().numpy(), want, atol=1e-3)


def test_frustum_points_project_back_to_their_pixel(aug_frame):
    H, W = aug_frame.image_hw
    f = frustum((H, W), (4, 6), (2.0, 60.0, 14.0))
    l2i = torch.from_numpy(aug_frame.lidar2img).float()
    xyz = frustum_to_lidar(f, l2i[None])[0]  # (6, D, 4, 6, 3)
    uv, depth, _ = project_points(xyz.flatten(1, 3), l2i)
    torch.testing.assert_close(uv, f[..., :2].reshape(1, -1, 2).expand_as(uv), atol=2e-2, rtol=0)
    torch.testing.assert_close(depth, f[..., 2].reshape(1, -1).expand_as(depth), atol=1e-3, rtol=0)


def test_frustum_geometry_is_fp32_under_bf16_autocast(aug_frame):
    H, W = aug_frame.image_hw
    l2i = torch.from_numpy(aug_frame.lidar2img).float()[None]
    want = frustum_to_lidar(frustum((H, W), (H // 8, W // 8), PAPER_DBOUND), l2i)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = frustum_to_lidar(frustum((H, W), (H // 8, W // 8), PAPER_DBOUND), l2i)
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, want, atol=1e-5, rtol=0)


def test_bad_shapes_raise():
    f = frustum((16, 16), (2, 2), (1.0, 3.0, 1.0))
    with pytest.raises(ValueError, match="lidar2img"):
        frustum_to_lidar(f, torch.eye(4))
    with pytest.raises(ValueError, match="frustum"):
        frustum_to_lidar(f[0], torch.eye(4)[None, None])
