"""Build a scene's world: layout, map, painted ground, static structure and annotated objects.

Objects are placed by rejection: every candidate's footprint is checked against everything already
placed (static structure, parked and moving objects, the ego) at the same instants over the whole
scene, so nothing ever interpenetrates, moving or not.

Locations: the devkit's ``NuScenesMap`` knows only the four nuScenes maps, so scene ``i`` is at
``LOCATIONS[i % 4]`` and, inside that city map, in slot ``i // 4``: a square of ``slot_pitch(cfg)``
metres whose lower-left corner is ``(GLOBAL_MARGIN + slot * pitch, GLOBAL_MARGIN)``. The pitch bounds
any scene's extent for the configured timeline, so the scenes of one location never overlap and a
scene still depends only on the seed, its index and the timeline.
"""

from __future__ import annotations

import numpy as np

from unim2ae.data.synthetic.config import SyntheticConfig
from unim2ae.data.synthetic.layout import (
    CROSS_HALF,
    LAYOUTS,
    MAX_EGO_SPEED,
    ROAD_MARGIN,
    Layout,
    make_layout,
    shift_layout,
)
from unim2ae.data.synthetic.maps import build_map
from unim2ae.data.synthetic.materials import SIDEWALK, TERRAIN, make_palette, paint_ground
from unim2ae.data.synthetic.objects import CLASS_SPECS, RIDER_HEIGHT, build_parts, sample_size
from unim2ae.data.synthetic.occupancy import Occupancy
from unim2ae.data.synthetic.rig import EGO_BOX_CENTER, EGO_BOX_HALF
from unim2ae.data.synthetic.structure import StaticsBuilder, StructurePlacer
from unim2ae.data.synthetic.world import SceneObject, Trajectory, World, pose_at

GROUND_RES = 0.05  # metres per cell of the painted ground
WORLD_PAD = 45.0  # metres of world beyond the outermost street centre line (buildings live here)
GLOBAL_MARGIN = 40.0  # the lower-left corner of slot 0 in the global frame
SLOT_GAP = 50.0  # metres between the worlds of neighbouring slots, at least
# The nuScenes map names, in the devkit's order (``nuscenes.map_expansion.map_api.locations``).
LOCATIONS = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown", "boston-seaport")


def location_of_scene(index: int) -> str:
    """The city map of scene ``index``: ``LOCATIONS[index % 4]``."""
    return LOCATIONS[index % len(LOCATIONS)]


def slot_pitch(cfg: SyntheticConfig) -> float:
    """Side of a scene's slot (m): an upper bound of any world's extent for ``cfg``'s timeline.

    The route is at most ``MAX_EGO_SPEED * duration + 2 * ROAD_MARGIN`` long, a crossing street adds
    at most ``CROSS_HALF`` metres each way, and the world is padded by ``WORLD_PAD``.
    """
    route = MAX_EGO_SPEED * cfg.duration_s + 2 * ROAD_MARGIN
    return float(np.ceil((route + 2 * CROSS_HALF + 2 * WORLD_PAD + SLOT_GAP) / 50.0) * 50.0)


def scene_origin(cfg: SyntheticConfig, index: int) -> tuple[float, float]:
    """Lower-left corner ``(x, y)`` of scene ``index``'s slot in its location's global frame."""
    slot = index // len(LOCATIONS)
    return GLOBAL_MARGIN + slot * slot_pitch(cfg), GLOBAL_MARGIN


def scene_layout(cfg: SyntheticConfig, index: int, rng: np.random.Generator) -> tuple[Layout, tuple]:
    kind = LAYOUTS[(cfg.seed + index) % len(LAYOUTS)]
    layout = make_layout(rng, kind, cfg.duration_s)
    pts = np.concatenate([s.line.xy for s in layout.streets])
    lo = pts.min(0) - WORLD_PAD
    hi = pts.max(0) + WORLD_PAD
    origin = np.array(scene_origin(cfg, index))
    shift = np.round(origin - lo, 3)
    layout = shift_layout(layout, shift)
    bounds = (float(origin[0]), float(origin[1]), float(hi[0] + shift[0]), float(hi[1] + shift[1]))
    pitch = slot_pitch(cfg)
    if bounds[2] - bounds[0] > pitch - SLOT_GAP or bounds[3] - bounds[1] > pitch - SLOT_GAP:
        raise RuntimeError(f"scene {index}: world {bounds} does not fit its {pitch} m slot")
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

    statics = StaticsBuilder()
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
    return World(index, location_of_scene(index), layout, scene_map, ground, palette, statics.build(), objects, bounds,
                 walkway_height=cfg.walkway_height)


def _ego_pose(layout: Layout, t):
    return layout.streets[0].line.pose(layout.ego_s0 + layout.ego_speed * np.asarray(t), layout.ego_d)


class _Placer(StructurePlacer):
    """Rejection placement of the annotated objects (and the static structure, from the base)."""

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

    def count(self, name: str) -> int:
        return sum(o.name == name for o in self.objects)

    # ---- objects ---------------------------------------------------------------------------------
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
