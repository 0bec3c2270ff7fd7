"""The frozen probe: box footprints on the BEV grid, the pooled IoU, and a probe that can learn."""

import math

import numpy as np
import pytest
import torch
from shapely.geometry import Point, Polygon

from unim2ae.experiments.probe import ProbeConfig, box_occupancy, iou, train_probe
from unim2ae.geometry.voxel_grid import VoxelGrid

GRID = VoxelGrid(point_cloud_range=(-8.0, -8.0, -5.0, 8.0, 8.0, 3.0), voxel_size=(0.5, 0.5, 8.0))


def _box(x, y, l, w, yaw):
    return torch.tensor([[x, y, 0.0, l, w, 1.5, yaw, 0.0, 0.0]])


def test_probe_axis_aligned_box_covers_the_expected_cells():
    occ = box_occupancy(_box(2.0, -3.0, 4.0, 2.0, 0.0), GRID)  # x in [0, 4], y in [-4, -2]
    assert occ.shape == (32, 32)  # x-major [X, Y]
    ix = torch.nonzero(occ)
    xs = (ix[:, 0].float() + 0.5) * 0.5 - 8.0
    ys = (ix[:, 1].float() + 0.5) * 0.5 - 8.0
    assert xs.min() > 0 and xs.max() < 4 and ys.min() > -4 and ys.max() < -2
    assert int(occ.sum()) == 8 * 4  # 4 m / 0.5 along x, 2 m / 0.5 along y


@pytest.mark.parametrize("yaw", [0.3, math.pi / 2, -2.1])
def test_probe_rotated_box_matches_shapely(yaw):
    x, y, l, w = 1.3, 2.2, 5.0, 1.8
    occ = box_occupancy(_box(x, y, l, w, yaw), GRID).numpy()
    c, s = math.cos(yaw), math.sin(yaw)
    corners = [(x + c * a - s * b, y + s * a + c * b) for a, b in ((l / 2, w / 2), (-l / 2, w / 2),
                                                                  (-l / 2, -w / 2), (l / 2, -w / 2))]
    poly = Polygon(corners)
    want = np.zeros_like(occ)
    for i in range(32):
        for j in range(32):
            want[i, j] = poly.contains(Point((i + 0.5) * 0.5 - 8.0, (j + 0.5) * 0.5 - 8.0))
    assert (occ == want).mean() > 0.99 and abs(int(occ.sum()) - int(want.sum())) <= 2  # boundary cells only


def test_probe_occupancy_of_no_boxes_is_empty_and_runs_in_fp32_under_autocast():
    assert not box_occupancy(torch.zeros(0, 9), GRID).any()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        a = box_occupancy(_box(0.1, 0.1, 3.0, 1.0, 0.7), GRID)
    assert torch.equal(a, box_occupancy(_box(0.1, 0.1, 3.0, 1.0, 0.7), GRID))


def test_probe_iou_is_pooled_over_keyframes():
    t = torch.zeros(2, 4, 4, dtype=torch.bool)
    t[0, :2] = True  # 8 cells
    logits = torch.full((2, 4, 4), -5.0)
    logits[0, :1] = 5.0  # 4 right
    logits[1, :1] = 5.0  # 4 wrong
    assert iou(logits, t) == pytest.approx(4 / 12)
    assert math.isnan(iou(torch.full((1, 2, 2), -5.0), torch.zeros(1, 2, 2, dtype=torch.bool)))


@pytest.mark.parametrize("kind", ["linear", "conv"])
def test_probe_learns_a_target_the_features_carry(kind):
    g = torch.Generator().manual_seed(0)
    targets = torch.rand(8, 16, 16, generator=g) > 0.8
    noise = torch.randn(8, 3, 16, 16, generator=g)
    feats = torch.cat([targets[:, None].float() * 2 - 1, noise], 1)  # channel 0 says it, channels 1-3 do not
    cfg = ProbeConfig(steps=150, lr=1e-2, batch=4, hidden=8)
    probe = train_probe(kind, feats[:5], targets[:5], cfg, seed=0)
    blind = train_probe(kind, noise[:5], targets[:5], cfg, seed=0)
    with torch.no_grad():  # held-out keyframes 5..7
        assert iou(probe(feats[5:])[:, 0], targets[5:]) > 0.95
        assert iou(blind(noise[5:])[:, 0], targets[5:]) < 0.4  # noise carries nothing that generalises


def test_probe_features_are_standardised_with_the_training_statistics():
    from unim2ae.experiments.probe import standardise

    g = torch.Generator().manual_seed(1)
    train = torch.randn(4, 3, 8, 8, generator=g) * torch.tensor([1.0, 50.0, 0.0]).view(1, 3, 1, 1) + 7.0
    val = train[:2] * 2
    tr, va = standardise(train, val)
    torch.testing.assert_close(tr[:, :2].mean(dim=(0, 2, 3)), torch.zeros(2), atol=1e-5, rtol=0)
    torch.testing.assert_close(tr[:, :2].std(dim=(0, 2, 3)), torch.ones(2), atol=1e-5, rtol=0)
    assert torch.equal(tr[:, 2], torch.zeros_like(tr[:, 2]))  # a constant channel: centred, not divided by 0
    mean, std = train[:, 1].mean(), train[:, 1].std()
    torch.testing.assert_close(va[:, 1], (val[:, 1] - mean) / std)  # held-out maps use the training statistics


def test_probe_results_of_another_protocol_are_not_reused(tmp_path):
    import json

    from unim2ae.experiments.probe import PROTOCOL, ProbeResult, read_results, write_results

    path = tmp_path / "p.json"
    write_results(path, [ProbeResult("scratch", "linear", 0, 1.0, 2.0)], "random init")
    assert read_results(path)[0].val_iou == 1.0
    data = json.loads(path.read_text())
    data["protocol"] = PROTOCOL - 1
    path.write_text(json.dumps(data))
    assert read_results(path) == [] and len(read_results(path, protocol=None)) == 1


def test_effective_rank_counts_the_directions_the_features_use():
    from unim2ae.experiments.probe import effective_rank

    gen = torch.Generator().manual_seed(0)
    basis = torch.linalg.qr(torch.randn(8, 8, generator=gen, dtype=torch.float64))[0]
    for k in (1, 3, 8):
        # cells spread equally along k orthogonal directions (+-1 each, zero mean): effective rank k
        coeff = torch.zeros(4 * k, 8, dtype=torch.float64)
        for j in range(k):
            coeff[4 * j: 4 * j + 2, j], coeff[4 * j + 2: 4 * j + 4, j] = 1.0, -1.0
        cells = coeff @ basis.T + 5.0  # an offset (the mean) is not a direction
        feats = cells.T.reshape(1, 8, 4 * k, 1)
        assert abs(effective_rank(feats) - k) < 1e-6
    # empty cells (no voxel, all channels zero) are left out, not counted as a point at the origin
    feats = torch.zeros(1, 8, 6, 6)
    feats[0, :, :2, 0] = torch.tensor([[1.0, -1.0]] * 8) * torch.arange(1, 9).view(8, 1)
    assert abs(effective_rank(feats) - 1.0) < 1e-6


def test_map_probe_rasters_share_the_lidar_bev_cells():
    from unim2ae.experiments.probe import raster_grid

    g = raster_grid(GRID)
    assert g.shape == GRID.grid_size[:2] == (32, 32)
    assert g.x_range == (-8.0, 8.0) and g.y_range == (-8.0, 8.0) and g.resolution == 0.5
    with pytest.raises(ValueError, match="square BEV cells"):
        raster_grid(VoxelGrid(point_cloud_range=(-8.0, -8.0, -5.0, 8.0, 8.0, 3.0), voxel_size=(0.5, 0.25, 8.0)))


@pytest.mark.parametrize("kind", ["linear", "conv"])
def test_map_probe_learns_the_classes_the_features_carry_and_only_those(kind):
    from unim2ae.experiments.probe import class_ious, mean_iou

    g = torch.Generator().manual_seed(3)
    targets = torch.rand(8, 3, 16, 16, generator=g) > torch.tensor([0.5, 0.8, 0.9]).view(1, 3, 1, 1)
    noise = torch.randn(8, 2, 16, 16, generator=g)
    feats = torch.cat([targets[:, :2].float() * 2 - 1, noise], 1)  # classes 0 and 1 are said, class 2 is not
    cfg = ProbeConfig(steps=200, lr=1e-2, batch=4, hidden=8)
    probe = train_probe(kind, feats[:5], targets[:5], cfg, seed=0)
    assert probe(feats[:1]).shape == (1, 3, 16, 16)  # one output per class
    with torch.no_grad():
        ious = class_ious(probe(feats[5:]), targets[5:])
    assert ious[0] > 0.9 and ious[1] > 0.9 and ious[2] < 0.3
    assert mean_iou(ious) == pytest.approx(sum(ious) / 3)
    # each class is balanced by its own positive weight: the rare class is still predicted, not left empty
    with torch.no_grad():
        assert (torch.sigmoid(probe(feats[5:]))[:, 2] > 0.5).any()


def test_map_probe_mean_leaves_out_classes_with_nothing_to_score():
    from unim2ae.experiments.probe import class_ious, mean_iou

    t = torch.zeros(1, 2, 4, 4, dtype=torch.bool)
    t[0, 0, :2] = True
    logits = torch.full((1, 2, 4, 4), -5.0)
    logits[0, 0, :1] = 5.0
    ious = class_ious(logits, t)
    assert ious[0] == pytest.approx(0.5) and math.isnan(ious[1])  # class 1: absent and never predicted
    assert mean_iou(ious) == pytest.approx(0.5) and math.isnan(mean_iou((math.nan,)))


def test_map_probe_results_keep_their_target_and_classes(tmp_path):
    from unim2ae.experiments.probe import ProbeResult, read_results, write_results

    r = ProbeResult("scratch", "conv", 1, 40.0, 50.0, 3.0, "map", (80.0, math.nan, 0.0, 10.0, 20.0, 30.0))
    write_results(tmp_path / "m.json", [r], "random init")
    (back,) = read_results(tmp_path / "m.json")
    assert back.target == "map" and back.class_iou[0] == 80.0 and math.isnan(back.class_iou[1])
    assert back.val_iou == 40.0 and isinstance(back.class_iou, tuple)
    with pytest.raises(ValueError, match="unknown probe target"):
        ProbeResult("scratch", "conv", 0, 1.0, 1.0, target="lanes")


def test_map_probe_raster_puts_a_known_polygon_at_its_x_major_lidar_cells(tmp_path):
    """A walkway 4 m long in x and 1.2 m wide in y, 10 m ahead of a LiDAR facing east: on the raster of the LiDAR grid
    it covers about 10 cells along axis 0 (x) and 3 along axis 1 (y), where the LiDAR grid has those metres."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parents[1] / "data" / "segmentation"))
    from seg_testlib import write_expansion

    from unim2ae.data.segmentation import SEG_CLASSES, load_map, map_masks
    from unim2ae.experiments.probe import raster_grid
    from unim2ae.geometry.transforms import rigid_matrix

    write_expansion(tmp_path, "boston-seaport", {"walkway": [[(510.0, 479.9), (514.0, 479.9), (514.0, 481.1),
                                                              (510.0, 481.1)]]}, {})
    lidar = VoxelGrid(point_cloud_range=(-25.6, -25.6, -5.0, 25.6, 25.6, 3.0), voxel_size=(0.4, 0.4, 8.0))
    masks = map_masks(load_map(tmp_path, "boston-seaport"), rigid_matrix([500.0, 500.0, 1.8], [1.0, 0.0, 0.0, 0.0]),
                      grid=raster_grid(lidar))
    assert masks.shape == (6, 128, 128)
    ix, iy = np.nonzero(masks[SEG_CLASSES.index("walkway")])
    x = -25.6 + 0.4 * ix  # the devkit's cell centres (half a cell off the nominal ones, as every raster)
    y = -25.6 + 0.4 * iy
    assert 9.5 <= x.min() and x.max() <= 14.5 and -20.6 <= y.min() and y.max() <= -18.4  # x 10..14, y -20.1..-18.9
    assert len(set(ix)) >= 9 and len(set(iy)) <= 4  # long along axis 0 = x, short along axis 1 = y


def test_map_probe_refuses_rasters_of_another_grid():
    from types import SimpleNamespace

    from unim2ae.data.segmentation.rasters import MapGrid
    from unim2ae.experiments.probe import encoder_features

    truth = SimpleNamespace(grid=MapGrid((-4.0, 4.0), (-4.0, 4.0), 0.5))  # 16 x 16 cells, GRID has 32 x 32
    with pytest.raises(ValueError, match=r"map probe: the rasters' grid \(16, 16\).*raster_grid"):
        encoder_features(SimpleNamespace(grid=GRID), [], truth)
