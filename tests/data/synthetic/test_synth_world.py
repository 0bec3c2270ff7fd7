"""The world: every class, plausible sizes, nothing interpenetrates, geometry stays in its box."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from shapely import STRtree
from shapely.geometry import Point, Polygon

from unim2ae.data.nuscenes import CATEGORY_TO_CLASS, CLASSES
from unim2ae.data.synthetic import SyntheticConfig
from unim2ae.data.synthetic.objects import BOX_BOTTOM, CLASS_SPECS, GEOM_MARGIN
from unim2ae.data.synthetic.occupancy import obb_overlap
from unim2ae.data.synthetic.placement import build_world
from unim2ae.data.synthetic.rig import EGO_BOX_CENTER, EGO_BOX_HALF


@pytest.fixture(scope="module")
def worlds():
    cfg = SyntheticConfig()
    return [build_world(cfg, i) for i in range(3)]


def _poly(x, y, yaw, hl, hw) -> Polygon:
    c, s = np.cos(yaw), np.sin(yaw)
    return Polygon(
        [(x + c * a * hl - s * b * hw, y + s * a * hl + c * b * hw) for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    )


def test_all_three_layouts_and_all_ten_classes(worlds):
    assert {w.layout.kind for w in worlds} == {"straight", "curved", "intersection"}
    for w in worlds:
        names = Counter(o.name for o in w.objects)
        assert set(names) == set(CLASSES), names
        assert {CATEGORY_TO_CLASS[o.category] for o in w.objects} == set(CLASSES)
        assert sum(o.trajectory.moving for o in w.objects) >= 5
        kinds = set(w.statics.kinds)
        assert {"building", "curb", "tree"} <= kinds
        assert len(w.scene_map.crosswalks) >= 1


def test_sizes_are_plausible_and_attributes_match_motion(worlds):
    for w in worlds:
        for o in w.objects:
            spec = CLASS_SPECS[o.name]
            lo, hi = np.array(spec.lwh_low), np.array(spec.lwh_high)
            hi = hi + np.array([0, 0, 0.61]) if o.attribute == "cycle.with_rider" else hi
            assert np.all(np.array(o.lwh) >= lo - 1e-9) and np.all(np.array(o.lwh) <= hi + 1e-9), (o.name, o.lwh)
            moving = o.trajectory.moving
            if o.name in ("car", "truck", "bus", "trailer", "construction_vehicle"):
                assert o.attribute == ("vehicle.moving" if moving else "vehicle.parked")
            elif o.name == "pedestrian":
                assert o.attribute == ("pedestrian.moving" if moving else "pedestrian.standing")
            elif o.name in ("bicycle", "motorcycle"):
                assert o.attribute in ("cycle.with_rider", "cycle.without_rider")
                assert not moving or o.attribute == "cycle.with_rider"
            else:
                assert o.attribute is None and not moving


def test_parts_stay_inside_the_annotation_box(worlds):
    for w in worlds:
        for o in w.objects:
            l, wd, h = o.lwh
            for p in o.parts:
                assert abs(p.x) + p.hx <= l / 2 - GEOM_MARGIN + 1e-6, (o.name, p)
                assert abs(p.y) + p.hy <= wd / 2 - GEOM_MARGIN + 1e-6, (o.name, p)
                assert p.z0 >= BOX_BOTTOM + GEOM_MARGIN - 1e-6 and p.z1 <= BOX_BOTTOM + h - GEOM_MARGIN + 1e-6


def test_nothing_interpenetrates_over_the_scene(worlds):
    cfg = SyntheticConfig()
    for w in worlds:
        for t in np.linspace(0.0, cfg.duration_s, 6):
            poses = w.object_poses(t)
            # (footprint, z range) of objects, the ego, static boxes and static cylinders
            solids = [
                (_poly(x, y, yaw, o.lwh[0] / 2, o.lwh[1] / 2), (BOX_BOTTOM, BOX_BOTTOM + o.lwh[2]))
                for (x, y, yaw), o in zip(poses, w.objects)
            ]
            ex, ey, eyaw = (float(a) for a in w.ego_pose(t))
            ex, ey = ex + np.cos(eyaw) * EGO_BOX_CENTER[0], ey + np.sin(eyaw) * EGO_BOX_CENTER[0]
            solids.append((_poly(ex, ey, eyaw, *EGO_BOX_HALF), (0.0, 2.0)))
            s = w.statics
            for c, hh, yaw in zip(s.box_center, s.box_half, s.box_yaw):
                solids.append((_poly(c[0], c[1], yaw, hh[0], hh[1]), (c[2] - hh[2], c[2] + hh[2])))
            for c, r, z in zip(s.cyl_center, s.cyl_radius, s.cyl_z):
                solids.append((Point(c).buffer(r), tuple(z)))
            n_obj = len(w.objects) + 1
            tree = STRtree([p for p, _ in solids])
            for i, j in zip(*tree.query([p for p, _ in solids[:n_obj]], predicate="intersects")):
                (pa, za), (pb, zb) = solids[i], solids[j]
                if i != j and za[1] > zb[0] and zb[1] > za[0]:
                    assert pa.intersection(pb).area < 1e-6, (w.index, t, i, j)


def test_same_seed_same_world_other_seed_other_world():
    cfg = SyntheticConfig()
    a, b = build_world(cfg, 1), build_world(cfg, 1)
    np.testing.assert_array_equal(a.primitives_at(1.0).box_center, b.primitives_at(1.0).box_center)
    c = build_world(SyntheticConfig(seed=5), 1)
    assert len(c.objects) != len(a.objects) or not np.array_equal(c.object_poses(0.0), a.object_poses(0.0))
    # scene i depends on (seed, i), not on how many scenes are written
    d = build_world(SyntheticConfig(scenes=5), 1)
    np.testing.assert_array_equal(d.primitives_at(1.0).box_center, a.primitives_at(1.0).box_center)
    np.testing.assert_array_equal(d.object_poses(2.0), a.object_poses(2.0))


def test_obb_overlap_matches_polygon_intersection():
    rng = np.random.default_rng(0)
    n = 400
    c1, c2 = rng.uniform(-3, 3, (n, 2)), rng.uniform(-3, 3, (n, 2))
    h1, h2 = rng.uniform(0.1, 2, (n, 2)), rng.uniform(0.1, 2, (n, 2))
    y1, y2 = rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
    got = obb_overlap(c1, h1, y1, c2, h2, y2)
    want = np.array(
        [_poly(*c1[i], y1[i], *h1[i]).intersection(_poly(*c2[i], y2[i], *h2[i])).area > 1e-9 for i in range(n)]
    )
    assert got.any() and not got.all()
    np.testing.assert_array_equal(got, want)


def test_object_colours_vary_and_several_textures_are_used(worlds):
    """Vehicles of one class get their own body colour (the largest part); parts use several patterns."""
    by_class: dict[str, list] = {}
    for w in worlds:
        for o in w.objects:
            by_class.setdefault(o.name, []).append(o)
    for name in ("car", "truck", "bus", "motorcycle"):
        bodies = [max(o.parts, key=lambda p: p.hx * p.hy * (p.z1 - p.z0)).color for o in by_class[name]]
        assert len(bodies) >= 2 and len(set(bodies)) >= 0.8 * len(bodies), (name, bodies)
    patterns = {p.pattern for objs in by_class.values() for o in objs for p in o.parts}
    assert len(patterns) >= 4, patterns
