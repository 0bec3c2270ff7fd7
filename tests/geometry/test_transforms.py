import numpy as np
import torch
from pyquaternion import Quaternion

from unim2ae.geometry import invert_rigid, quaternion_to_matrix, rigid_matrix, transform_points


def test_quaternion_matches_pyquaternion():
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        assert np.allclose(quaternion_to_matrix(q), Quaternion(q).rotation_matrix, atol=1e-12)


def test_invert_rigid_and_transform_points():
    m = rigid_matrix([1.0, -2.0, 0.5], Quaternion(axis=[0.2, 0.3, 1.0], angle=0.7).elements)
    assert np.allclose(invert_rigid(m) @ m, np.eye(4), atol=1e-12)
    pts = torch.randn(10, 3)
    out = transform_points(pts, torch.from_numpy(m))
    want = pts.double() @ torch.from_numpy(m[:3, :3]).T + torch.from_numpy(m[:3, 3])
    assert torch.allclose(out.double(), want, atol=1e-5)
    back = transform_points(out, torch.from_numpy(invert_rigid(m)))
    assert torch.allclose(back, pts, atol=1e-5)
