"""Map rasters through the devkit: x-major cells, the augmentation moves the raster with the points,
a synthetic sample equals the world's own layout rasterised independently, the cache."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from seg_testlib import seg_config, write_expansion  # noqa: I001
from shapely.affinity import affine_transform
from shapely.geometry import LineString, Polygon, box

from unim2ae.data.detection.augment import global_aug_matrix
from unim2ae.data.segmentation import SEG_CLASSES, MapGrid, MapGroundTruth, MapRasterCache, load_map, map_masks
from unim2ae.data.segmentation.rasters import split_flips
from unim2ae.data.synthetic.maps import rasterize_layers, scene_layers
from unim2ae.data.synthetic.placement import build_world
from unim2ae.geometry.transforms import rigid_matrix

DRIVABLE = SEG_CLASSES.index("drivable_area")


def pose(x: float, y: float, yaw: float) -> np.ndarray:
    return rigid_matrix([x, y, 1.8], [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def square(cx: float, cy: float, half: float) -> list[tuple[float, float]]:
    return [(cx - half, cy - half), (cx + half, cy - half), (cx + half, cy + half), (cx - half, cy + half)]


@pytest.fixture(scope="module")
def marker_map(tmp_path_factory):
    """A 1 m drivable square at global (530, 480) and a walkway rectangle, in boston-seaport."""
    root = tmp_path_factory.mktemp("marker")
    write_expansion(
        root,
        "boston-seaport",
        {
            "drivable_area": [square(530.0, 480.0, 0.5)],
            "walkway": [[(510.1, 479.9), (511.9, 479.9), (511.9, 481.9), (510.1, 481.9)]],
        },
        {},
    )
    return load_map(root, "boston-seaport")


def test_a_known_polygon_lands_at_its_x_major_cells(marker_map):
    # LiDAR at (500, 500) facing east: the walkway spans local x 10.1..11.9, y -20.1..-18.1
    m = map_masks(marker_map, pose(500.0, 500.0, 0.0))
    assert m.shape == (6, 200, 200) and m.dtype == bool
    ix, iy = np.nonzero(m[SEG_CLASSES.index("walkway")])
    # devkit rule: local x -> (x + 50) * 2 with pixel k centred at k, vertices rounded, edges included
    assert sorted(set(ix)) == list(range(120, 125)) and sorted(set(iy)) == list(range(60, 65))
    # facing north (yaw +90 deg): local x = global dy (-20.1..-18.1), local y = -global dx (-11.9..-10.1)
    m = map_masks(marker_map, pose(500.0, 500.0, np.pi / 2))
    ix, iy = np.nonzero(m[SEG_CLASSES.index("walkway")])
    assert sorted(set(ix)) == list(range(60, 65)) and sorted(set(iy)) == list(range(76, 81))


def _centroid_cell(mask: np.ndarray) -> np.ndarray:
    ix, iy = np.nonzero(mask)
    assert len(ix), "marker not drawn"
    return np.array([ix.mean(), iy.mean()])


@pytest.mark.parametrize("flip_x, flip_y", [(False, False), (True, False), (False, True), (True, True)])
@pytest.mark.parametrize("theta", [0.0, 0.6, -2.2])
def test_augmentation_moves_the_raster_with_the_points(marker_map, theta, flip_x, flip_y):
    lidar2global = pose(520.0, 470.0, 0.3)
    aug = global_aug_matrix(theta, 1.0, (1.2, -0.7, 0.1), flip_x, flip_y)
    # where a point on the marker (its centre) goes: global -> LiDAR -> augmented
    p = aug @ np.linalg.inv(lidar2global) @ np.array([530.0, 480.0, 0.0, 1.0])
    m = map_masks(marker_map, lidar2global, aug, flips=(flip_x, flip_y))
    nominal = (p[:2] + 50.0) / 0.5 - 0.5  # the cell whose nominal centre -50 + 0.5 (i + 1/2) is the point
    assert np.abs(_centroid_cell(m[DRIVABLE]) - nominal).max() <= 1.0
    assert np.abs(np.argwhere(m[DRIVABLE]) - nominal).max() <= 2.5  # nothing drawn elsewhere
    if flip_x != flip_y:  # one mirror: read from the matrix alone it is a y flip, the same raster
        inferred = map_masks(marker_map, lidar2global, aug)
        assert np.abs(_centroid_cell(inferred[DRIVABLE]) - nominal).max() <= 1.0


def test_scale_follows_the_official_global_patch_unless_asked(marker_map):
    lidar2global = pose(520.0, 470.0, 0.0)
    aug = global_aug_matrix(0.0, 1.1, (0.0, 0.0, 0.0), False, False)
    p = aug @ np.linalg.inv(lidar2global) @ np.array([530.0, 480.0, 0.0, 1.0])  # (11, 11) augmented metres
    official = _centroid_cell(map_masks(marker_map, lidar2global, aug)[DRIVABLE])
    scaled = _centroid_cell(map_masks(marker_map, lidar2global, aug, grid=MapGrid(scale_patch=True))[DRIVABLE])
    # official: the patch stays 100 global metres, the marker sits at its un-scaled place (10 m)
    np.testing.assert_allclose(official, (p[:2] / 1.1 + 50.0) / 0.5 - 0.5, atol=1.0)
    np.testing.assert_allclose(scaled, (p[:2] + 50.0) / 0.5 - 0.5, atol=1.0)
    assert np.abs(official - scaled).max() >= 1.5


def test_split_flips_reads_a_single_mirror_as_y():
    a = global_aug_matrix(0.4, 1.0, (0, 0, 0), True, False)
    pre, fx, fy = split_flips(a)
    assert (fx, fy) == (False, True) and np.linalg.det(pre[:2, :2]) > 0
    pre2, fx2, fy2 = split_flips(a, (True, False))
    np.testing.assert_allclose(pre2, global_aug_matrix(0.4, 1.0, (0, 0, 0), False, False), atol=1e-12)


# ---- the synthetic world: NuScenesMap vs its own layout ------------------------------------------
def reference_masks(layers: dict, lidar2global: np.ndarray) -> np.ndarray:
    """(6, 200, 200) x-major, drawn from world geometry with our own transform and the devkit's pixel
    rules (pixel k centred at k, polygons rounded + filled, lines truncated 2 px), clipped to the canvas."""
    # the BEV frame: the LiDAR origin and the heading of its x axis on the ground (the map is 2-D)
    yaw = np.arctan2(lidar2global[1, 0], lidar2global[0, 0])
    cos, sin = np.cos(yaw), np.sin(yaw)
    tx, ty = lidar2global[0, 3], lidar2global[1, 3]
    # global -> local (x, y) = R(-yaw) (g - t), then pixels (u along x, v along y): u = 2 (x + 50)
    to_px = [2 * cos, 2 * sin, -2 * sin, 2 * cos, -2 * (cos * tx + sin * ty) + 100, -2 * (-sin * tx + cos * ty) + 100]
    canvas = box(0.0, 0.0, 200.0, 200.0)
    out = np.zeros((6, 200, 200), dtype=np.uint8)  # [class, v, u] while drawing
    for ci, name in enumerate(SEG_CLASSES):
        if name == "divider":
            for pts in layers["road_divider"] + layers["lane_divider"]:
                clipped = affine_transform(LineString(pts), to_px).intersection(canvas)
                for part in getattr(clipped, "geoms", [clipped]):
                    if isinstance(part, LineString) and not part.is_empty:
                        cv2.polylines(out[ci], [np.asarray(part.coords, np.int32)], False, 1, 2)
            continue
        for rings in layers[name]:
            clipped = affine_transform(Polygon(rings[0], rings[1:]), to_px).intersection(canvas)
            for part in getattr(clipped, "geoms", [clipped]):
                if isinstance(part, Polygon) and not part.is_empty:
                    cv2.fillPoly(out[ci], [np.asarray(part.exterior.coords).round().astype(np.int32)], 1)
                    holes = [np.asarray(r.coords).round().astype(np.int32) for r in part.interiors]
                    if holes:
                        cv2.fillPoly(out[ci], holes, 0)
    return out.transpose(0, 2, 1).astype(bool)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


@pytest.fixture(scope="module")
def seg_world():
    return build_world(seg_config(), 0)


@pytest.mark.parametrize("aug", [None, global_aug_matrix(0.7, 1.0, (0.5, -0.3, 0.0), False, True)])
def test_synthetic_sample_through_nuscenesmap_equals_its_world(seg_root, seg_index, seg_world, aug):
    keyframe = seg_index.keyframes[0]
    gt = MapGroundTruth(seg_root)
    assert gt.location(keyframe) == seg_world.location == "singapore-onenorth"
    masks = gt.masks(keyframe, aug, flips=None if aug is None else (False, True))
    pre, _, flip_y = split_flips(aug)
    layers = scene_layers(seg_world.scene_map)
    ref = reference_masks(layers, keyframe.ego2global @ keyframe.lidar2ego @ np.linalg.inv(pre))
    if flip_y:
        ref = ref[:, :, ::-1]
    present = [c for c in range(6) if ref[c].any()]
    assert {SEG_CLASSES[c] for c in present} >= {"drivable_area", "walkway", "ped_crossing", "divider"}
    for c in range(6):
        assert _iou(masks[c], ref[c]) > 0.98 if c in present else not masks[c].any(), SEG_CLASSES[c]
    # the project's own cell-centre rasteriser agrees on the large areas (an independent pixel rule)
    if aug is None:
        own = rasterize_layers(layers, keyframe.ego2global @ keyframe.lidar2ego, (-50, 50), (-50, 50), 0.5)
        names = ("drivable_area", "ped_crossing", "walkway", "stop_line", "carpark_area")
        for name in ("drivable_area", "walkway"):
            assert _iou(masks[SEG_CLASSES.index(name)], own[names.index(name)]) > 0.8
        # the ego stands on the road
        assert masks[DRIVABLE, 99:101, 99:101].all()


def test_cache_hits_on_the_same_sample_and_augmentation(seg_root, seg_index, tmp_path):
    keyframe = seg_index.keyframes[0]
    cache = MapRasterCache(directory=tmp_path / "rasters", max_items=4)
    gt = MapGroundTruth(seg_root, cache=cache)
    aug = global_aug_matrix(0.2, 1.0, (0, 0, 0), False, False)
    first = gt.masks(keyframe, aug)
    again = gt.masks(keyframe, aug)
    other = gt.masks(keyframe, None)
    assert (cache.hits, cache.misses) == (1, 2)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)
    # a fresh process-level cache reads the files another one wrote
    cold = MapRasterCache(directory=tmp_path / "rasters", max_items=0)
    np.testing.assert_array_equal(MapGroundTruth(seg_root, cache=cold).masks(keyframe, aug), first)
    assert (cold.hits, cold.misses) == (1, 0)
