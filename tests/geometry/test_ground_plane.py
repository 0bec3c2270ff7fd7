"""The ground under BEV cells, in the LiDAR frame (:func:`unim2ae.geometry.projection.ground_plane_points`)."""

import pytest
import torch

from unim2ae.geometry.projection import ground_plane_points
from unim2ae.geometry.transforms import rigid_matrix


def test_a_level_lidar_at_height_h_sees_the_ground_at_minus_h():
    xy = torch.tensor([[0.0, 0.0], [10.0, -3.0], [-25.0, 25.0]])
    pts = ground_plane_points(xy, torch.as_tensor(rigid_matrix([0.9, 0.0, 1.84], [1.0, 0.0, 0.0, 0.0])))
    assert torch.equal(pts[:, :2], xy)
    assert torch.allclose(pts[:, 2], torch.full((3,), -1.84))


def test_the_points_of_a_tilted_lidar_lie_on_the_ego_ground():
    """A LiDAR pitched 3 degrees and yawed 90: the ground is not at one height in its frame, but every point it
    returns maps to ego z = 0, and it keeps the x, y asked for."""
    import math

    half = math.radians(3.0) / 2
    pitch = [math.cos(half), 0.0, math.sin(half), 0.0]
    yaw = [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]
    m = torch.as_tensor(rigid_matrix([0.9, 0.1, 1.84], yaw)) @ torch.as_tensor(rigid_matrix([0, 0, 0], pitch))
    xy = torch.tensor([[30.0, 0.0], [-30.0, 0.0], [0.0, 30.0], [5.0, -7.0]], dtype=torch.float64)
    pts = ground_plane_points(xy, m)
    ego = pts @ m[:3, :3].T + m[:3, 3]
    assert torch.allclose(ego[:, 2], torch.zeros(4, dtype=torch.float64), atol=1e-9)
    assert torch.equal(pts[:, :2], xy)
    assert pts[0, 2] - pts[1, 2] > 2.5  # 60 m apart along the pitched axis: about 3.1 m of height between them


def test_ground_points_are_fp32_under_bf16_autocast():
    xy = torch.tensor([[12.3456, -7.891]])
    m = torch.as_tensor(rigid_matrix([0.9, 0.0, 1.84], [0.999, 0.01, 0.02, 0.0]), dtype=torch.float32)
    ref = ground_plane_points(xy, m)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = ground_plane_points(xy, m)
    assert out.dtype == torch.float32 and torch.equal(out, ref)


def test_a_lidar_lying_on_its_side_is_refused():
    side = torch.as_tensor(rigid_matrix([0, 0, 1.8], [0.7071068, 0.7071068, 0.0, 0.0]))
    with pytest.raises(ValueError, match="ground plane"):
        ground_plane_points(torch.zeros(1, 2), side)
