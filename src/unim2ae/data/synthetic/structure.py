"""Static structure of a scene: curbs, buildings, walls, street-light poles and trees.

``StructurePlacer`` holds the placement state shared with the object placer (layout, map, painted
ground, occupancy) and places the static bodies, each registered as a footprint in the occupancy.
"""

from __future__ import annotations

import numpy as np
from shapely.geometry import Polygon
from shapely.ops import unary_union
from shapely.prepared import prep

from unim2ae.data.synthetic.materials import FACADE, FOLIAGE, SIDEWALK, TERRAIN
from unim2ae.data.synthetic.world import StaticStructure, Trajectory


class StaticsBuilder:
    """Collects static primitives and their bodies, then freezes them into a StaticStructure."""

    def __init__(self):
        self.boxes, self.cyls, self.kinds = [], [], []

    def body(self, kind: str) -> int:
        self.kinds.append(kind)
        return len(self.kinds)

    def box(self, body, centre, half, yaw, color, reflect, pattern=0):
        self.boxes.append((body, centre, half, yaw, color, reflect, pattern))

    def cyl(self, body, xy, r, z0, z1, color, reflect, pattern=0):
        self.cyls.append((body, xy, r, z0, z1, color, reflect, pattern))

    def build(self) -> StaticStructure:
        b, c = self.boxes, self.cyls

        def col(rows, i, shape, dtype=np.float64):
            return np.array([r[i] for r in rows], dtype=dtype).reshape(shape)

        return StaticStructure(
            box_center=col(b, 1, (-1, 3)),
            box_half=col(b, 2, (-1, 3)),
            box_yaw=col(b, 3, (-1,)),
            box_body=col(b, 0, (-1,), np.int64),
            box_color=col(b, 4, (-1, 3)),
            box_reflect=col(b, 5, (-1,)),
            box_pattern=col(b, 6, (-1,), np.int64),
            cyl_center=col(c, 1, (-1, 2)),
            cyl_radius=col(c, 2, (-1,)),
            cyl_z=np.stack([col(c, 3, (-1,)), col(c, 4, (-1,))], 1).reshape(-1, 2),
            cyl_body=col(c, 0, (-1,), np.int64),
            cyl_color=col(c, 5, (-1, 3)),
            cyl_reflect=col(c, 6, (-1,)),
            cyl_pattern=col(c, 7, (-1,), np.int64),
            num_bodies=len(self.kinds),
            kinds=tuple(self.kinds),
        )


def _rect(cx, cy, hx, hy, yaw) -> Polygon:
    c, s = np.cos(yaw), np.sin(yaw)
    pts = [
        (cx + c * a * hx - s * b * hy, cy + s * a * hx + c * b * hy) for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1))
    ]
    return Polygon(pts)


class StructurePlacer:
    """Placement state and the static structure; ``placement._Placer`` adds the objects."""

    def __init__(self, rng, layout, scene_map, ground, occ, statics, objects, times):
        self.rng, self.layout, self.map, self.ground = rng, layout, scene_map, ground
        self.occ, self.statics, self.objects, self.times = occ, statics, objects, times
        self.forbidden = prep(
            unary_union(
                scene_map.polygons["drivable_area"] + scene_map.polygons["walkway"] + scene_map.polygons["carpark_area"]
            ).buffer(1.0)
        )
        lay = layout
        s_end = lay.ego_s0 + lay.ego_speed * times[-1]
        self.s_range = [(lay.ego_s0 - 70.0, s_end + 70.0)]
        if len(lay.streets) > 1:
            mid = lay.streets[1].line.length / 2
            self.s_range.append((mid - 70.0, mid + 70.0))

    # ---- helpers ----------------------------------------------------------------------------
    def material(self, x, y):
        return self.ground.lookup(
            np.atleast_1d(np.asarray(x, dtype=np.float64)), np.atleast_1d(np.asarray(y, dtype=np.float64))
        )

    def s_sample(self, street: int) -> float:
        lo, hi = self.s_range[street]
        return float(self.rng.uniform(lo, hi))

    def static_at(self, street: int, s: float, d: float, dyaw: float = 0.0) -> Trajectory:
        x, y, h = self.layout.streets[street].line.pose(s, d)
        return Trajectory("static", x=float(x), y=float(y), yaw=float((h + dyaw + np.pi) % (2 * np.pi) - np.pi))

    # ---- static structure -----------------------------------------------------------------------
    def curbs(self) -> None:
        lay = self.layout
        cross_s = [(c.street, c.s, c.width) for c in self.map.crosswalks]
        for si, st in enumerate(lay.streets):
            for side in (-1, 1):
                d = side * (st.edge(side) + 0.1)
                for s in np.arange(2.0, st.line.length - 2.0, 4.0):
                    if any(cs == si and abs(s - c) < w / 2 + 2.0 for cs, c, w in cross_s):
                        continue  # curb cut at the crosswalk
                    x, y, h = st.line.pose(s, d)
                    xs, ys, _ = st.line.pose(np.array([s - 1.9, s + 1.9]), d)
                    if not np.all(self.material(np.r_[x, xs], np.r_[y, ys]) == SIDEWALK):
                        continue
                    body = self.statics.body("curb")
                    grey = np.full(3, 0.55 + 0.1 * self.rng.random())
                    self.statics.box(body, (float(x), float(y), 0.075), (2.0, 0.1, 0.075), float(h), grey, 25.0)
                    self.occ.add([[x, y]], (2.0, 0.1), h)

    def buildings(self) -> None:
        lay = self.layout
        facades = np.array(
            [
                [0.78, 0.72, 0.62],
                [0.60, 0.60, 0.62],
                [0.62, 0.35, 0.28],
                [0.88, 0.88, 0.86],
                [0.45, 0.55, 0.65],
                [0.70, 0.62, 0.45],
            ]
        )
        for si, st in enumerate(lay.streets):
            lo, hi = self.s_range[si]
            for side in (-1, 1):
                s = lo + float(self.rng.uniform(0, 8))
                while s < hi:
                    length = float(self.rng.uniform(8, 30))
                    depth = float(self.rng.uniform(8, 16))
                    setback = float(self.rng.uniform(1.0, 6.0))
                    wall = self.rng.random() < 0.18
                    if wall:
                        depth, setback = 0.3, 0.6
                    d = side * (st.edge(side) + st.sidewalk_w + setback + depth / 2)
                    x, y, hd = st.line.pose(s + length / 2, d)
                    rect = _rect(float(x), float(y), length / 2, depth / 2, float(hd))
                    if not self.forbidden.intersects(rect) and self.occ.free(
                        [[x, y]], (length / 2, depth / 2), hd, 0.5
                    ):
                        height = float(self.rng.uniform(1.6, 2.8)) if wall else float(self.rng.uniform(4, 24))
                        kind = "wall" if wall else "building"
                        body = self.statics.body(kind)
                        color = facades[self.rng.integers(len(facades))] * self.rng.uniform(0.85, 1.1)
                        self.statics.box(
                            body,
                            (float(x), float(y), height / 2),
                            (length / 2, depth / 2, height / 2),
                            float(hd),
                            np.clip(color, 0, 1),
                            float(self.rng.uniform(20, 50)),
                            0 if wall else FACADE,
                        )
                        self.occ.add([[x, y]], (length / 2, depth / 2), hd)
                    s += length + float(self.rng.uniform(2, 10))

    def poles_and_trees(self) -> None:
        lay = self.layout
        for si, st in enumerate(lay.streets):
            lo, hi = self.s_range[si]
            for side in (-1, 1):
                s = lo + float(self.rng.uniform(0, 20))
                while s < hi:
                    d = side * (st.edge(side) + 0.8)
                    x, y, h = st.line.pose(s, d)
                    if self.material(x, y)[0] == SIDEWALK and self.occ.free([[x, y]], (0.15, 0.15), 0.0):
                        body = self.statics.body("pole")
                        top = float(self.rng.uniform(6.0, 9.0))
                        grey = np.full(3, 0.45 + 0.15 * self.rng.random())
                        self.statics.cyl(body, (float(x), float(y)), 0.12, 0.0, top, grey, 40.0)
                        ax, ay, _ = st.line.pose(s, d - side * 0.9)
                        self.statics.box(
                            body, (float(ax), float(ay), top - 0.1), (0.06, 0.9, 0.06), float(h), grey, 40.0
                        )
                        self.occ.add([[x, y]], (0.15, 0.15), 0.0)
                    s += float(self.rng.uniform(18, 34))
                s = lo + float(self.rng.uniform(0, 10))
                while s < hi:
                    r = float(self.rng.uniform(1.2, 2.3))
                    d = side * (st.edge(side) + st.sidewalk_w + r + float(self.rng.uniform(0.2, 1.5)))
                    x, y, _ = st.line.pose(s, d)
                    ok = self.material(x, y)[0] == TERRAIN and not self.forbidden.intersects(
                        _rect(float(x), float(y), r - 0.9, r - 0.9, 0.0)
                    )
                    if ok and self.occ.free([[x, y]], (r, r), 0.0):
                        body = self.statics.body("tree")
                        trunk = float(self.rng.uniform(1.8, 3.0))
                        self.statics.cyl(
                            body,
                            (float(x), float(y)),
                            float(self.rng.uniform(0.14, 0.25)),
                            0.0,
                            trunk + 0.3,
                            (0.35, 0.24, 0.15),
                            30.0,
                        )
                        green = np.array([0.22, 0.40, 0.16]) * self.rng.uniform(0.7, 1.25, 3)
                        self.statics.cyl(
                            body,
                            (float(x), float(y)),
                            r,
                            trunk,
                            trunk + float(self.rng.uniform(2.0, 4.5)),
                            np.clip(green, 0, 1),
                            35.0,
                            FOLIAGE,
                        )
                        self.occ.add([[x, y]], (r, r), 0.0)
                    s += float(self.rng.uniform(8, 22))
