import numpy as np
import pytest
import torch

from unim2ae.geometry import fold_lidar2img, image_aug_matrix, in_image, lidar_aug_matrix, project_points
from unim2ae.geometry.augmentation import image_aug_to_homography
from unim2ae.geometry.transforms import intrinsics_4x4


def _camera():
    k = np.array([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1.0]])
    lidar2cam = np.array([[0, -1, 0, 0.0], [0, 0, -1, -0.3], [1, 0, 0, -0.4], [0, 0, 0, 1.0]])  # x fwd -> z
    return intrinsics_4x4(k) @ lidar2cam


def test_projection_brute_force_and_depth_mask():
    l2i = _camera()
    pts = torch.tensor([[10.0, 1.0, 0.5], [-10.0, 0.0, 0.0], [5.0, -2.0, 1.0]])
    uv, depth, front = project_points(pts, torch.from_numpy(l2i))
    for i, p in enumerate(pts.double().numpy()):
        h = l2i @ np.append(p, 1.0)
        assert depth[i] == pytest.approx(h[2], rel=1e-5)
        if h[2] > 0:
            assert np.allclose(uv[i].numpy(), h[:2] / h[2], atol=1e-2)
    assert front.tolist() == [True, False, True]
    mask = in_image(uv, front, 1600, 900)
    assert mask.tolist() == [True, False, True]


def test_image_aug_matrix_matches_pixel_ops():
    # resize 1600x900 -> 768x432, crop (32, 176) to 704x256, flip: pixel i -> W-1-i on pixel indices
    sx, sy = 768 / 1600, 432 / 900
    m = image_aug_matrix((sx, sy), (32, 176), flip=True, width=704)
    u, v = 800.0, 600.0
    out = m @ np.array([u, v, 0, 1])
    assert out[0] == pytest.approx(704 - (u * sx - 32))
    assert out[1] == pytest.approx(v * sy - 176)
    # the centre of pixel i maps to the centre of pixel W-1-i
    for i in (0, 5, 703):
        c = image_aug_matrix((1, 1), (0, 0), True, 704) @ np.array([i + 0.5, 0, 0, 1])
        assert c[0] == pytest.approx((703 - i) + 0.5)


@pytest.mark.parametrize("flip_img,flip_bev", [(False, False), (True, True), (True, False)])
def test_folded_lidar2img_equals_augmenting_the_projection(flip_img, flip_bev):
    """Augmented points projected by the folded matrix land where the image aug moves raw pixels."""
    raw = _camera()
    img_aug = image_aug_matrix((0.5, 0.5), (20, 150), flip_img, 704)
    lidar_aug = lidar_aug_matrix(0.3, 1.04, flip_bev)
    rng = np.random.default_rng(0)
    pts = rng.uniform([2, -10, -2], [40, 10, 3], size=(200, 3))
    uv_raw, _, f_raw = project_points(torch.from_numpy(pts), torch.from_numpy(raw))
    uv_img = uv_raw.double().numpy() @ img_aug[:2, :2].T + img_aug[:2, 3]
    pts_aug = pts @ lidar_aug[:3, :3].T + lidar_aug[:3, 3]
    folded = fold_lidar2img(raw, img_aug, lidar_aug)
    uv_aug, _, f_aug = project_points(torch.from_numpy(pts_aug), torch.from_numpy(folded))
    assert torch.equal(f_raw, f_aug)
    assert np.abs(uv_aug.double().numpy() - uv_img)[f_raw.numpy()].max() < 1e-2


def test_homography_keeps_depth():
    h = image_aug_to_homography(image_aug_matrix((0.5, 0.4), (3, 7), False, 10))
    p = np.array([4.0 * 2, 6.0 * 2, 2.0, 1.0])  # pixel (4, 6) at depth 2
    q = h @ p
    assert q[2] == 2.0 and q[0] / q[2] == pytest.approx(4 * 0.5 - 3) and q[1] / q[2] == pytest.approx(6 * 0.4 - 7)


def test_lidar_aug_matrix_is_scale_flip_rotation_in_that_order():
    np.testing.assert_allclose(lidar_aug_matrix(0.0, 1.0, True) @ [1.0, 2.0, 3.0, 1.0], [1.0, -2.0, 3.0, 1.0])
    # Rz(pi/2) takes +x to +y, the flip to -y, the scale doubles it; z only scales
    np.testing.assert_allclose(lidar_aug_matrix(np.pi / 2, 2.0, True) @ [1.0, 0, 0.5, 1.0], [0, -2.0, 1.0, 1.0],
                               atol=1e-12)
    m = lidar_aug_matrix(0.3, 1.04, False)
    np.testing.assert_allclose(m[:3, :3].T @ m[:3, :3], 1.04**2 * np.eye(3), atol=1e-12)
