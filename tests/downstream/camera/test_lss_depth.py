"""DepthLSS / LSS: the sparse depth image on the augmented real frame, a pixel's depth bin lands in the BEV cell of
the 3-D point at that depth along its ray (every camera, independent chain), gradients, parameter counts."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from unim2ae.downstream.camera import DepthLSSTransform, LSSConfig, LSSTransform, sparse_depth_image
from unim2ae.downstream.camera.bev_pool import bev_pool_fast, frustum_cells
from unim2ae.downstream.camera.frustum import depth_bins, frustum, frustum_to_lidar
from unim2ae.downstream.camera.lss import LiftSplat


def test_depth_image_puts_real_points_at_their_pixel(aug_frame):
    H, W = aug_frame.image_hw
    xyz = torch.from_numpy(aug_frame.points).float()
    before = xyz.clone()
    img = sparse_depth_image(xyz, torch.zeros(len(xyz), dtype=torch.long),
                             torch.from_numpy(aug_frame.lidar2img).float()[None], (H, W))
    assert img.shape == (1, 6, 1, H, W) and torch.equal(xyz, before)
    checked = 0
    for k in range(6):
        uv, d = aug_frame.lidar_to_pixels(k, aug_frame.points)
        inside = (d > 1e-5) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        rc = np.floor(uv[inside][:, ::-1]).astype(int)
        z = d[inside]
        pix = rc[:, 0] * W + rc[:, 1]
        nearest = np.full(H * W, np.inf)
        np.minimum.at(nearest, pix, z)
        got = img[0, k, 0].double().numpy()
        n_want = int(np.isfinite(nearest).sum())
        assert abs(int((got > 0).sum()) - n_want) <= max(3, n_want // 200), k  # pixel-border flips only
        frac = uv[inside] - np.floor(uv[inside])
        # off pixel borders (float noise decides there) and the nearest point of its pixel
        clear = (np.minimum(frac, 1 - frac).min(1) > 1e-2) & (z == nearest[pix])
        np.testing.assert_allclose(got.reshape(-1)[pix[clear]], z[clear], atol=1e-3)
        checked += int(clear.sum())
    assert checked > 6 * 500


def test_depth_image_nearest_wins_and_samples_stay_apart():
    K = torch.tensor([[10.0, 0, 8, 0], [0, 10.0, 4, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    look_x = torch.tensor([[0, -1.0, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])  # LiDAR x forward = depth
    l2i = (K @ look_x).expand(2, 1, 4, 4)
    xyz = torch.tensor([[4.0, 0, 0], [2.0, 0, 0], [3.0, 0.0, 0.0], [-2.0, 0, 0], [5.0, 0.5, 0.2]])
    b = torch.tensor([0, 0, 1, 0, 1])
    img = sparse_depth_image(xyz, b, l2i, (8, 16))
    assert img[0, 0, 0, 4, 8] == 2.0 and img[1, 0, 0, 4, 8] == 3.0  # nearest of sample 0; sample 1 its own
    # (5, 0.5, 0.2): u = 8 - 10 * 0.5 / 5 = 7, v = 4 - 10 * 0.2 / 5 = 3.6 -> row 3, col 7
    assert img[1, 0, 0, 3, 7] == 5.0
    assert int((img > 0).sum()) == 3  # the point behind the camera is not drawn


@pytest.fixture(scope="module")
def real_splat(aug_frame):
    H, W = aug_frame.image_hw
    cfg = replace(LSSConfig.paper(), image_size=(H, W), feature_size=(H // 8, W // 8), out_channels=1)
    return LiftSplat(cfg)


def test_a_depth_bin_lands_in_the_cell_of_its_3d_point(aug_frame, real_splat):
    """Probe q: all depth mass of one pixel of one camera in one bin, context one-hot in channel q."""
    cfg, grid = real_splat.cfg, real_splat.grid
    fh, fw = cfg.feature_size
    D = cfg.num_depth_bins
    d_k = depth_bins(cfg.dbound).double().numpy()
    u = np.linspace(0, cfg.image_size[1] - 1, fw)
    v = np.linspace(0, cfg.image_size[0] - 1, fh)
    rng = np.random.default_rng(0)
    probes, want = [], []
    while len(probes) < 18:
        k, i, j, di = int(rng.integers(6)), int(rng.integers(fh)), int(rng.integers(fw)), int(rng.integers(D // 2))
        if any(p[:3] == (k, i, j) for p in probes):
            continue
        p = aug_frame.pixel_to_lidar(k, u[j], v[i], d_k[di])
        rel = (p - np.array(grid.min_xyz)) / np.array(grid.voxel_size)
        if (rel < 0).any() or (rel >= np.array(grid.grid_size)).any():
            continue
        if np.minimum(rel - np.floor(rel), np.ceil(rel) - rel)[:2].min() < 1e-3:
            continue  # on a cell border
        probes.append((k, i, j, di))
        want.append(tuple(np.floor(rel[:2]).astype(int)))
    Q = len(probes)
    depth = torch.full((1, 6, D, fh, fw), 1.0 / D)
    context = torch.zeros(1, 6, fh, fw, Q)
    for q, (k, i, j, di) in enumerate(probes):
        depth[0, k, :, i, j] = 0.0
        depth[0, k, di, i, j] = 1.0
        context[0, k, i, j, q] = 1.0
    bev = real_splat.splat(depth, context, torch.from_numpy(aug_frame.lidar2img).float()[None])  # [1, Q, X, Y]
    assert bev.shape == (1, Q, *grid.grid_size[:2])
    for q in range(Q):
        nz = bev[0, q].nonzero().tolist()
        assert nz == [list(want[q])], (probes[q], nz, want[q])
        assert float(bev[0, q].sum()) == pytest.approx(1.0)


def _tiny_batch(cfg: LSSConfig, B=2, N=2):
    H, W = cfg.image_size
    K = torch.tensor([[W / 2, 0, W / 2, 0], [0, W / 2, H / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    l2i = torch.zeros(B, N, 4, 4)
    for b in range(B):
        for n in range(N):
            yaw = np.pi * n + 0.3 * b
            c, s = float(np.cos(yaw)), float(np.sin(yaw))
            l2c = torch.tensor([[s, -c, 0, 0], [0, 0, -1, 0.5], [c, s, 0, 0], [0, 0, 0, 1.0]])  # camera looks at yaw
            l2i[b, n] = K @ l2c
    xyz = torch.randn(400, 3) * torch.tensor([12.0, 12.0, 1.0])
    return torch.randn(B, N, cfg.in_channels, *cfg.feature_size), xyz, torch.randint(0, B, (400,)), l2i


@pytest.mark.parametrize("variant", ["depth", "lss_down2", "lss_keep_z_down2"])
def test_every_parameter_gets_a_gradient(variant):
    cfg = LSSConfig.tiny()
    if variant == "depth":
        model = DepthLSSTransform(cfg)
    elif variant == "lss_down2":
        model = LSSTransform(replace(cfg, downsample=2))
    else:
        z2 = cfg.grid.__class__(cfg.grid.point_cloud_range, (*cfg.grid.voxel_size[:2], 10.0))
        model = LSSTransform(replace(cfg, downsample=2, keep_z=True, grid=z2))
    feats, xyz, b, l2i = _tiny_batch(cfg)
    out = model(feats, xyz, b, l2i) if variant == "depth" else model(feats, l2i)
    X, Y, _ = cfg.grid.grid_size
    shape = {"depth": (2, 8, X, Y), "lss_down2": (2, 8, X // 2, Y // 2), "lss_keep_z_down2": (2, 8, X // 2, Y // 2, 1)}
    assert out.shape == shape[variant] and bool(torch.isfinite(out).all())
    out.square().mean().backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)]
    assert not missing


def test_depth_input_changes_the_depth_distribution():
    cfg = LSSConfig.tiny()
    model = DepthLSSTransform(cfg).eval()
    feats, xyz, b, l2i = _tiny_batch(cfg)
    img = sparse_depth_image(xyz, b, l2i, cfg.image_size)
    assert bool((img > 0).any())
    d1, c1 = model.depth_and_context(feats, img)
    d0, c0 = model.depth_and_context(feats, torch.zeros_like(img))
    torch.testing.assert_close(d1.sum(2), torch.ones_like(d1.sum(2)))
    assert d1.shape == (2, 2, cfg.num_depth_bins, *cfg.feature_size) and c1.shape == (2, 2, *cfg.feature_size, 8)
    assert not torch.allclose(d0, d1)


def test_bf16_autocast_forward():
    cfg = LSSConfig.tiny()
    model = DepthLSSTransform(cfg).eval()
    feats, xyz, b, l2i = _tiny_batch(cfg)
    want = model(feats, xyz, b, l2i)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = model(feats, xyz, b, l2i)
    assert got.dtype == torch.float32  # pooled in fp32
    torch.testing.assert_close(got, want, atol=0.05 * float(want.detach().abs().max()), rtol=0)


def test_paper_parameter_counts_by_hand():
    # dtransform: conv 1->8 k1 (8 + 8 bias), BN 2*8; conv 8->32 k5 (8*32*25 + 32), BN 2*32; conv 32->64 k5
    # (32*64*25 + 64), BN 2*64
    dtransform = (8 + 8) + 16 + (8 * 32 * 25 + 32) + 64 + (32 * 64 * 25 + 64) + 128
    # depthnet: conv 320->256 k3 (+bias), BN; conv 256->256 k3 (+bias), BN; conv 256->198 k1 (+bias)
    depthnet = (320 * 256 * 9 + 256) + 512 + (256 * 256 * 9 + 256) + 512 + (256 * 198 + 198)
    assert dtransform + depthnet == 1_437_446
    paper = DepthLSSTransform(LSSConfig.paper())
    assert sum(p.numel() for p in paper.parameters()) == dtransform + depthnet
    assert sum(p.numel() for p in paper.dtransform.parameters()) == dtransform
    assert paper.cfg.num_depth_bins == 118 and paper.grid.grid_size == (720, 720, 1) and paper.cfg.bev_channels == 80
    # the segmentation camera LSS: depthnet 256 -> 198 k1 (+bias); downsample 3 x (80*80*9 conv, no bias + BN)
    seg = LSSTransform(LSSConfig.segmentation_camera())
    assert sum(p.numel() for p in seg.parameters()) == (256 * 198 + 198) + 3 * (80 * 80 * 9 + 160)
    assert seg.grid.grid_size == (256, 256, 1)
    mmim = LSSConfig.mmim()
    assert mmim.grid.grid_size == (720, 720, 2) and mmim.keep_z and mmim.bev_channels == 80
    # official state-dict names
    names = {n for n, _ in paper.named_parameters()}
    assert {"dtransform.0.weight", "dtransform.7.bias", "depthnet.0.weight", "depthnet.6.weight"} <= names
    assert "frustum" not in paper.state_dict()


def test_bad_config_and_inputs_raise():
    with pytest.raises(ValueError, match="downsample"):
        LSSConfig(downsample=4)
    with pytest.raises(ValueError, match="feature_size"):
        DepthLSSTransform(replace(LSSConfig.tiny(), feature_size=(8, 22)))
    cfg = LSSConfig.tiny()
    model = LSSTransform(cfg)
    feats, _, _, l2i = _tiny_batch(cfg)
    with pytest.raises(ValueError, match="features"):
        model(feats[:, :, :3], l2i)
    with pytest.raises(ValueError, match="lidar2img"):
        model(feats, l2i[:, :1])


def test_forward_equals_pooling_the_materialised_outer_product():
    cfg = LSSConfig.tiny()
    model = DepthLSSTransform(cfg).eval()
    feats, xyz, b, l2i = _tiny_batch(cfg)
    with torch.no_grad():
        got = model(feats, xyz, b, l2i)
        depth, ctx = model.depth_and_context(feats, sparse_depth_image(xyz, b, l2i, cfg.image_size))
        cells = frustum_cells(frustum_to_lidar(frustum(cfg.image_size, cfg.feature_size, cfg.dbound), l2i), cfg.grid)
        want = bev_pool_fast(depth[..., None] * ctx[:, :, None], cells, cfg.grid)
    assert bool((cells >= 0).any()) and float(want.abs().sum()) > 0
    torch.testing.assert_close(got, want)
