"""Build a scene's world: layout, map, painted ground, static structure and annotated objects.

Objects are placed by rejection: every candidate's footprint is checked against everything already
placed (static structure, parked and moving objects, the ego) at the same instants over the whole
scene, so nothing ever interpenetrates, moving or not.
"""

from __future__ import annotations

import numpy as np
from shapely.geometry import Polygon
from shapely.ops import unary_union
from shapely.prepared import prep

from unim2ae.data.synthetic.config import SyntheticConfig
from unim2ae.data.synthetic.layout import LAYOUTS, Layout, make_layout, shift_layout
from unim2ae.data.synthetic.maps import build_map
from unim2ae.data.synthetic.materials import FACADE, FOLIAGE, SIDEWALK, TERRAIN, make_palette, paint_ground
from unim2ae.data.synthetic.objects import CLASS_SPECS, RIDER_HEIGHT, build_parts, sample_size
from unim2ae.data.synthetic.rig import EGO_BOX_CENTER, EGO_BOX_HALF
from unim2ae.data.synthetic.world import SceneObject, StaticStructure, Trajectory, World, pose_at

GROUND_RES = 0.05  # metres per cell of the painted ground
WORLD_PAD = 45.0  # metres of world beyond the outermost street centre line (buildings live here)
GLOBAL_MARGIN = 40.0  # the world's lower-left corner in the global frame
PLACE_MARGIN = 0.3  # free space kept around every footprint


def obb_overlap(c1, h1, y1, c2, h2, y2) -> np.ndarray:
    """Separating-axis test of 2D oriented rectangles (broadcasting): centres (..., 2), half (..., 2)."""
    c1, h1, c2, h2 = (np.asarray(a, dtype=np.float64) for a in (c1, h1, c2, h2))
    u1 = np.stack([np.cos(y1), np.sin(y1)], -1)
    v1 = np.stack([-np.sin(y1), np.cos(y1)], -1)
    u2 = np.stack([np.cos(y2), np.sin(y2)], -1)
    v2 = np.stack([-np.sin(y2), np.cos(y2)], -1)
    d = c2 - c1
    sep = np.zeros(np.broadcast_shapes(d.shape[:-1], u1.shape[:-1], u2.shape[:-1]), dtype=bool)

    def proj(u, v, h, a):
        return h[..., 0] * np.abs((u * a).sum(-1)) + h[..., 1] * np.abs((v * a).sum(-1))

    for a in (u1, v1, u2, v2):
        sep |= np.abs((d * a).sum(-1)) > proj(u1, v1, h1, a) + proj(u2, v2, h2, a)
    return ~sep


class Occupancy:
    """Footprints of everything placed so far, sampled at ``times`` (static ones once)."""

    def __init__(self, times: np.ndarray):
        self.times = times
        self.s = ([], [], [])  # centres (2,), halves (2,), yaws
        self.d = ([], [], [])  # centres (T, 2), halves (2,), yaws (T,)

    def free(self, c, h, yaw, margin: float = PLACE_MARGIN) -> bool:
        c = np.asarray(c, dtype=np.float64).reshape(-1, 2)
        yaw = np.asarray(yaw, dtype=np.float64).reshape(-1)
        h = np.asarray(h, dtype=np.float64) + margin
        if self.s[0]:
            sc, sh, sy = (np.asarray(a) for a in self.s)
            if obb_overlap(c[:, None], h, yaw[:, None], sc[None], sh[None], sy[None]).any():
                return False
        if self.d[0]:
            dc, dh, dy = (np.asarray(a) for a in self.d)
            if obb_overlap(c[None], h, yaw[None], dc, dh[:, None], dy).any():
                return False
        return True

    def add(self, c, h, yaw) -> None:
        c = np.asarray(c, dtype=np.float64).reshape(-1, 2)
        yaw = np.asarray(yaw, dtype=np.float64).reshape(-1)
        if len(c) == 1:
            self.s[0].append(c[0])
            self.s[1].append(np.asarray(h, dtype=np.float64))
            self.s[2].append(float(yaw[0]))
        else:
            self.d[0].append(c)
            self.d[1].append(np.asarray(h, dtype=np.float64))
            self.d[2].append(yaw)


class _Statics:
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


def scene_layout(cfg: SyntheticConfig, index: int, rng: np.random.Generator) -> tuple[Layout, tuple]:
    kind = LAYOUTS[(cfg.seed + index) % len(LAYOUTS)]
    layout = make_layout(rng, kind, cfg.duration_s)
    pts = np.concatenate([s.line.xy for s in layout.streets])
    lo = pts.min(0) - WORLD_PAD
    hi = pts.max(0) + WORLD_PAD
    shift = np.round(GLOBAL_MARGIN - lo, 3)
    layout = shift_layout(layout, shift)
    bounds = (GLOBAL_MARGIN, GLOBAL_MARGIN, float(hi[0] + shift[0]), float(hi[1] + shift[1]))
    return layout, bounds


def build_world(cfg: SyntheticConfig, index: int) -> World:
    """The world of scene ``index`` (depends only on ``cfg.seed``, ``index`` and the timeline)."""
    rng = np.random.default_rng([cfg.seed, index, 11])
    layout, bounds = scene_layout(cfg, index, rng)
    scene_map = build_map(layout, rng)
    ground = paint_ground(scene_map, bounds, GROUND_RES)
    palette = make_palette(rng)
    times = np.linspace(0.0, cfg.duration_s, max(2, int(np.ceil(cfg.duration_s / 0.2)) + 1))
    occ = Occupancy(times)
    ex, ey, eyaw = (np.asarray(a) for a in _ego_pose(layout, times))
    ec = np.stack([ex + np.cos(eyaw) * EGO_BOX_CENTER[0], ey + np.sin(eyaw) * EGO_BOX_CENTER[0]], 1)
    occ.add(ec, np.array(EGO_BOX_HALF) + 0.5, eyaw)

    statics = _Statics()
    objects: list[SceneObject] = []
    placer = _Placer(rng, layout, scene_map, ground, occ, statics, objects, times)
    placer.work_zone()
    placer.curbs()
    placer.buildings()
    placer.poles_and_trees()
    placer.vehicles()
    placer.pedestrians()
    placer.cycles()
    placer.ensure_all_classes()
    location = f"synthetic-{cfg.seed}-{index:03d}"
    return World(index, location, layout, scene_map, ground, palette, statics.build(), objects, bounds)


def _ego_pose(layout: Layout, t):
    return layout.streets[0].line.pose(layout.ego_s0 + layout.ego_speed * np.asarray(t), layout.ego_d)


class _Placer:
    """Rejection placement of static structure and annotated objects."""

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

    def add_object(self, name: str, traj: Trajectory, rider: bool = False, lwh=None) -> bool:
        lwh = lwh or sample_size(self.rng, name)
        if name in ("bicycle", "motorcycle") and rider:
            lwh = (lwh[0], lwh[1], round(lwh[2] + RIDER_HEIGHT, 3))
        if traj.kind == "path":
            s_all = traj.s0 + traj.direction * traj.speed * self.times
            if s_all.min() < 1.0 or s_all.max() > self.layout.streets[traj.street].line.length - 1.0:
                return False  # would run off the end of its street during the scene
        x, y, yaw = pose_at(traj, self.layout, self.times if traj.moving else 0.0)
        c = np.stack([np.atleast_1d(x), np.atleast_1d(y)], 1)
        if not self.occ.free(c, (lwh[0] / 2, lwh[1] / 2), yaw):
            return False
        self.occ.add(c, (lwh[0] / 2, lwh[1] / 2), yaw)
        if name in ("car", "truck", "bus", "trailer", "construction_vehicle"):
            attr = "vehicle.moving" if traj.moving else "vehicle.parked"
        elif name == "pedestrian":
            attr = "pedestrian.moving" if traj.moving else "pedestrian.standing"
        elif name in ("bicycle", "motorcycle"):
            attr = "cycle.with_rider" if rider else "cycle.without_rider"
        else:
            attr = None
        parts = tuple(build_parts(self.rng, name, lwh, rider))
        self.objects.append(SceneObject(name, CLASS_SPECS[name].category, lwh, traj, attr, parts))
        return True

    def static_at(self, street: int, s: float, d: float, dyaw: float = 0.0) -> Trajectory:
        x, y, h = self.layout.streets[street].line.pose(s, d)
        return Trajectory("static", x=float(x), y=float(y), yaw=float((h + dyaw + np.pi) % (2 * np.pi) - np.pi))

    def count(self, name: str) -> int:
        return sum(o.name == name for o in self.objects)

    # ---- static structure -----------------------------------------------------------------------
    def work_zone(self) -> None:
        """A fenced construction site beyond a sidewalk: barriers, cones and a construction vehicle."""
        st = self.layout.streets[0]
        for _ in range(30):
            side = 1 if self.rng.random() < 0.5 else -1
            s = self.s_sample(0)
            d0 = st.edge(side) + st.sidewalk_w + 1.0
            pts = [st.line.pose(s + a, side * (d0 + b))[:2] for a in (-9, 0, 9) for b in (0, 6, 12)]
            if np.all(self.material([p[0] for p in pts], [p[1] for p in pts]) == TERRAIN):
                break
        else:
            return
        x, y, h = st.line.pose(s, side * (d0 + 6.0))
        self.add_object(
            "construction_vehicle",
            Trajectory("static", x=float(x), y=float(y), yaw=float(h + self.rng.uniform(-0.4, 0.4))),
        )
        for a in np.arange(-8.0, 8.01, 2.7):
            self.add_object("barrier", self.static_at(0, s + a, side * (d0 + 0.4)), lwh=(2.4, 0.5, 1.0))
        for a in (-9.5, 9.5):
            for b in (2.0, 5.0, 8.0, 11.0):
                self.add_object("traffic_cone", self.static_at(0, s + a, side * (d0 + b)))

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

    # ---- objects ---------------------------------------------------------------------------------
    def vehicles(self) -> None:
        lay, rng = self.layout, self.rng
        for si, st in enumerate(lay.streets):
            for d, direction in st.lane_offsets():
                ego_lane = si == 0 and abs(d - lay.ego_d) < 1e-6
                speed = lay.ego_speed if ego_lane else float(rng.uniform(3.0, 11.0))
                for _ in range(int(rng.integers(1, 5))):
                    name = str(rng.choice(["car", "car", "car", "car", "car", "truck", "bus", "motorcycle"]))
                    traj = Trajectory("path", street=si, s0=self.s_sample(si), d=d, speed=speed, direction=direction)
                    self.add_object(name, traj, rider=name == "motorcycle")
            for side in (-1, 1):
                if not (st.park_right if side < 0 else st.park_left):
                    continue
                for _ in range(int(rng.integers(2, 8))):
                    name = str(rng.choice(["car"] * 8 + ["truck", "trailer", "bus", "motorcycle", "motorcycle"]))
                    flip = np.pi if side > 0 else 0.0
                    traj = self.static_at(si, self.s_sample(si), side * (st.drive_half + st.park_w / 2), flip)
                    self.add_object(name, traj)
        for c in self.map.carparks:
            st = lay.streets[c.street]
            for k in range(int(c.length // 2.6)):
                s = c.s - c.length / 2 + 0.5 + 2.6 * (k + 0.5)
                for a in (3.1, c.depth - 3.1):
                    if rng.random() < 0.55:
                        flip = np.pi / 2 if rng.random() < 0.5 else -np.pi / 2
                        self.add_object("car", self.static_at(c.street, s, c.side * (c.d_near + a), flip))
            if rng.random() < 0.5:
                self.add_object("trailer", self.static_at(c.street, c.s, c.side * (c.d_near + c.depth / 2)))

    def pedestrians(self) -> None:
        lay, rng = self.layout, self.rng
        for si, st in enumerate(lay.streets):
            for side in (-1, 1):
                e = st.edge(side)
                lanes = np.arange(e + 1.0, e + st.sidewalk_w - 0.35, 0.8)
                for dl in lanes:
                    direction = 1 if rng.random() < 0.5 else -1
                    speed = float(rng.uniform(0.8, 1.6))
                    for _ in range(int(rng.integers(0, 4))):
                        traj = Trajectory(
                            "path",
                            street=si,
                            s0=self.s_sample(si),
                            d=float(side * dl),
                            speed=speed,
                            direction=direction,
                        )
                        self.add_object("pedestrian", traj)
                for _ in range(int(rng.integers(1, 4))):
                    d = side * float(rng.uniform(e + 0.9, e + st.sidewalk_w - 0.4))
                    self.add_object("pedestrian", self.static_at(si, self.s_sample(si), d, float(rng.uniform(-3, 3))))
        for c in self.map.crosswalks:
            st = lay.streets[c.street]
            for _ in range(2):
                side = 1 if rng.random() < 0.5 else -1
                x, y, h = st.line.pose(c.s + float(rng.uniform(-0.8, 0.8)), side * (st.edge(side) + 1.0))
                v = float(rng.uniform(0.9, 1.5))
                hd = float(h) - side * np.pi / 2  # walk towards the other side
                traj = Trajectory(
                    "linear",
                    x=float(x),
                    y=float(y),
                    yaw=float((hd + np.pi) % (2 * np.pi) - np.pi),
                    vx=float(v * np.cos(hd)),
                    vy=float(v * np.sin(hd)),
                )
                self.add_object("pedestrian", traj)

    def cycles(self) -> None:
        lay, rng = self.layout, self.rng
        st = lay.streets[0]
        for _ in range(3):
            direction = 1 if rng.random() < 0.5 else -1
            d = -direction * (st.drive_half - 0.55)
            traj = Trajectory(
                "path", street=0, s0=self.s_sample(0), d=d, speed=float(rng.uniform(3.0, 6.0)), direction=direction
            )
            self.add_object("bicycle", traj, rider=True)
        for _ in range(3):
            self.parked_cycle("bicycle")

    def parked_cycle(self, name: str) -> bool:
        si = int(self.rng.integers(len(self.layout.streets)))
        st = self.layout.streets[si]
        side = 1 if self.rng.random() < 0.5 else -1
        s = self.s_sample(si)
        traj = self.static_at(si, s, side * (st.edge(side) + 0.6), np.pi / 2 + float(self.rng.uniform(-0.2, 0.2)))
        x, y = traj.x, traj.y
        if self.material(x, y)[0] != SIDEWALK:
            return False
        return self.add_object(name, traj)

    def ensure_all_classes(self, attempts: int = 200) -> None:
        """Retry fallback placements (a yard beyond the sidewalk, a parking strip, the sidewalk) of any
        class the scene is still missing."""
        lay, rng = self.layout, self.rng
        for name in CLASS_SPECS:
            for _ in range(attempts):
                if self.count(name):
                    break
                si = int(rng.integers(len(lay.streets)))
                st = lay.streets[si]
                side = 1 if rng.random() < 0.5 else -1
                half_w = CLASS_SPECS[name].lwh_high[1] / 2
                mode = int(rng.integers(3))
                if mode == 0:  # a yard beyond the sidewalk
                    d, want = st.edge(side) + st.sidewalk_w + 0.8 + half_w, TERRAIN
                elif mode == 1 and (st.park_left if side > 0 else st.park_right) and name != "pedestrian":
                    d, want = st.drive_half + st.park_w / 2, None  # the parking strip
                elif name in ("pedestrian", "bicycle", "motorcycle", "traffic_cone"):
                    d, want = st.edge(side) + st.sidewalk_w - 0.4 - half_w, SIDEWALK
                else:
                    continue
                traj = self.static_at(si, self.s_sample(si), side * d, np.pi if side > 0 else 0.0)
                if want is None or self.material(traj.x, traj.y)[0] == want:
                    self.add_object(name, traj)
