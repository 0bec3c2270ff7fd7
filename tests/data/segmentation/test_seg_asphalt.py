"""The synthetic map expansion's drivable area covers the road surface the LiDAR hits: every ground return on
asphalt (the world's ROAD material, read back from the world that wrote the dataroot) lies in the drivable-area
raster that ``NuScenesMap`` rasterises from the written expansion."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from seg_testlib import seg_config

from unim2ae.data.loading import load_points
from unim2ae.data.segmentation import SEG_CLASSES, MapGroundTruth
from unim2ae.data.synthetic.materials import ROAD, TERRAIN
from unim2ae.data.synthetic.placement import build_world

DRIVABLE = SEG_CLASSES.index("drivable_area")
GROUND_Z = 0.15  # metres: the synthetic ground is the plane z = 0 (global); range noise is a few centimetres


def _key_points(root: Path, keyframe) -> tuple[np.ndarray, np.ndarray]:
    """Key LiDAR points ``(P, 3)`` fp64 in the LiDAR frame and the same points in the global frame."""
    path = Path(keyframe.lidar_path)
    pts = load_points(path if path.is_absolute() else root / path)[:, :3].astype(np.float64)
    l2g = keyframe.ego2global @ keyframe.lidar2ego
    return pts, pts @ l2g[:3, :3].T + l2g[:3, 3]


def test_ground_returns_on_asphalt_fall_inside_the_drivable_area(seg_root, seg_index):
    keyframe = seg_index.keyframes[0]
    world = build_world(seg_config(), 0)
    gt = MapGroundTruth(seg_root)
    assert gt.location(keyframe) == world.location
    mask = gt.masks(keyframe)[DRIVABLE]  # (X, Y), devkit cell i centred at -50 + 0.5 i
    grid = gt.grid

    def cells(p):
        return (np.round((p[:, 0] - grid.x_range[0]) / grid.resolution).astype(int),
                np.round((p[:, 1] - grid.y_range[0]) / grid.resolution).astype(int))

    pts_all, xyz_all = _key_points(seg_root, keyframe)
    asphalt = (np.abs(xyz_all[:, 2]) < GROUND_Z) & (world.ground.lookup(xyz_all[:, 0], xyz_all[:, 1]) == ROAD)
    ix, iy = cells(pts_all[asphalt])
    inside = (ix >= 0) & (ix < mask.shape[0]) & (iy >= 0) & (iy < mask.shape[1])
    ix, iy = ix[inside], iy[inside]
    assert len(ix) > 200, f"too few asphalt ground returns in the raster: {len(ix)}"
    hit = mask[ix, iy]
    # the devkit rounds polygon vertices to cells: a return on the road edge may land one cell outside
    grown = mask.copy()
    grown[1:] |= mask[:-1]
    grown[:-1] |= mask[1:]
    grown[:, 1:] |= mask[:, :-1]
    grown[:, :-1] |= mask[:, 1:]
    assert grown[ix, iy].all(), f"{(~grown[ix, iy]).sum()} asphalt returns off the drivable area"
    assert hit.mean() > 0.99, f"only {hit.mean():.4f} of the asphalt returns inside the raster"
    # the test can fail: ground returns on bare terrain (off the road) mostly fall outside the same raster
    terrain = (np.abs(xyz_all[:, 2]) < GROUND_Z) & (world.ground.lookup(xyz_all[:, 0], xyz_all[:, 1]) == TERRAIN)
    tx, ty = cells(pts_all[terrain])
    keep = (tx >= 0) & (tx < mask.shape[0]) & (ty >= 0) & (ty < mask.shape[1])
    assert keep.sum() > 20 and mask[tx[keep], ty[keep]].mean() < 0.2
