import numpy as np
import pytest
import torch

from unim2ae.geometry import VoxelGrid

PAPER = VoxelGrid((-50, -50, -5, 50, 50, 3), (0.5, 0.5, 4))


def test_paper_grid_shape():
    assert PAPER.grid_size == (200, 200, 2)
    assert PAPER.num_cells == 80_000
    assert PAPER.scaled((2, 2, 2)).grid_size == (100, 100, 1)


def test_rejects_non_integral_grid():
    with pytest.raises(ValueError, match="whole number"):
        VoxelGrid((-50, -50, -5, 50, 50, 3), (0.3, 0.5, 4))
    with pytest.raises(ValueError, match="must be > 0"):
        VoxelGrid((0, 0, 0, -1, 1, 1), (0.5, 0.5, 0.5))


def test_coords_match_numpy_brute_force():
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-49.99, 49.99, size=(5000, 3)).astype(np.float32)
    xyz[:, 2] = rng.uniform(-4.99, 2.99, size=5000)
    b = rng.integers(0, 3, size=5000)
    got = PAPER.coords_bzyx(torch.from_numpy(xyz), torch.from_numpy(b)).numpy()
    for i in range(0, 5000, 97):
        x, y, z = xyz[i]
        want = [b[i], int((z + 5) // 4), int((y + 50) // 0.5), int((x + 50) // 0.5)]
        assert got[i].tolist() == want
    assert (got[:, 1:] >= 0).all() and (got[:, 3] < 200).all() and (got[:, 1] < 2).all()


def test_linear_index_round_trip_and_order():
    coords = torch.tensor([[0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 1, 0], [0, 1, 0, 0], [1, 0, 0, 0], [2, 1, 199, 57]])
    idx = PAPER.linear_index(coords)
    assert idx[:5].tolist() == [0, 1, 200, 40_000, 80_000]
    assert torch.equal(PAPER.unlinear_index(idx), coords)


def test_centres_inside_their_voxel_and_reference_points():
    coords = torch.tensor([[0, 0, 0, 0], [0, 1, 199, 199], [0, 0, 100, 3]])
    c = PAPER.voxel_centers(coords)
    assert torch.allclose(c[0], torch.tensor([-49.75, -49.75, -3.0]))
    assert torch.allclose(c[1], torch.tensor([49.75, 49.75, 1.0]))
    back = PAPER.coords_bzyx(c, coords[:, 0])
    assert torch.equal(back, coords)
    dense = PAPER.dense_centers()
    assert dense.shape == (200, 200, 2, 3)
    assert torch.allclose(dense[3, 100, 0], c[2])
    ref = PAPER.reference_points()
    assert torch.allclose(ref[0, 0, 0], torch.tensor([0.5 / 200, 0.5 / 200, 0.25]))
    assert torch.allclose(PAPER.denormalize(ref), dense, atol=1e-4)
    assert torch.allclose(PAPER.normalize(dense), ref, atol=1e-6)


def test_in_range_half_open():
    pts = torch.tensor([[-50.0, 0, 0], [50.0, 0, 0], [49.999, 49.999, 2.999], [0, 0, -5.01]])
    assert PAPER.in_range(pts).tolist() == [True, False, True, False]


def test_fp32_round_up_at_max_face_stays_in_last_cell():
    x = torch.tensor([[49.999996, 49.999996, 2.9999998]], dtype=torch.float32)
    assert bool(PAPER.in_range(x))
    c = PAPER.coords_xyz(x)
    assert c.tolist() == [[199, 199, 1]]
    outside = torch.tensor([[50.0, 0.0, 0.0]])
    assert PAPER.coords_xyz(outside)[0, 0] == 200  # out of range stays out of range
