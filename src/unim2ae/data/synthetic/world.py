"""A scene's world: layout, painted ground, static structure and moving objects, queried by time.

Time ``t`` is in seconds from the scene's first LiDAR sweep. Body ids (what the camera's id buffer
and the LiDAR's per-point labels hold): ``-1`` nothing (sky / no return), ``0`` ground, ``1..S`` static
structures, ``S + 1 + k`` the annotated object ``k``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from unim2ae.data.synthetic.layout import Layout
from unim2ae.data.synthetic.maps import SceneMap
from unim2ae.data.synthetic.materials import SIDEWALK, GroundRaster, Palette
from unim2ae.data.synthetic.objects import BOX_BOTTOM, Part
from unim2ae.data.synthetic.raycast import Primitives, RaisedGround
from unim2ae.data.synthetic.shadows import shadow_polygons

NO_BODY = -1
GROUND_BODY = 0


@dataclass(frozen=True)
class Trajectory:
    """``static``: fixed pose; ``path``: along ``layout.streets[street]`` at offset ``d`` with
    ``speed`` m/s (``direction`` -1 drives against the polyline); ``linear``: constant velocity."""

    kind: str
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    street: int = -1
    s0: float = 0.0
    d: float = 0.0
    speed: float = 0.0
    direction: int = 1

    @property
    def moving(self) -> bool:
        return bool((self.kind == "path" and self.speed > 0) or (self.kind == "linear" and (self.vx or self.vy)))


def pose_at(traj: Trajectory, layout: Layout, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(x, y, yaw)`` of a trajectory at times ``t`` (scalar or array)."""
    t = np.asarray(t, dtype=np.float64)
    if traj.kind == "static":
        return np.full(t.shape, traj.x), np.full(t.shape, traj.y), np.full(t.shape, traj.yaw)
    if traj.kind == "linear":
        return traj.x + traj.vx * t, traj.y + traj.vy * t, np.full(t.shape, traj.yaw)
    if traj.kind == "path":
        line = layout.streets[traj.street].line
        x, y, h = line.pose(traj.s0 + traj.direction * traj.speed * t, traj.d)
        return x, y, h + (np.pi if traj.direction < 0 else 0.0)
    raise ValueError(f"unknown trajectory kind {traj.kind!r}")


@dataclass(frozen=True)
class SceneObject:
    """An annotated object: detection class, nuScenes category, box size (l, w, h), motion, parts."""

    name: str
    category: str
    lwh: tuple[float, float, float]
    trajectory: Trajectory
    attribute: str | None
    parts: tuple[Part, ...]


@dataclass(frozen=True)
class StaticStructure:
    """Static primitives in the global frame with per-primitive body, colour, reflectivity, pattern."""

    box_center: np.ndarray  # (B, 3)
    box_half: np.ndarray  # (B, 3)
    box_yaw: np.ndarray  # (B,)
    box_body: np.ndarray  # (B,) int64
    box_color: np.ndarray  # (B, 3)
    box_reflect: np.ndarray  # (B,)
    box_pattern: np.ndarray  # (B,)
    cyl_center: np.ndarray  # (C, 2)
    cyl_radius: np.ndarray  # (C,)
    cyl_z: np.ndarray  # (C, 2)
    cyl_body: np.ndarray
    cyl_color: np.ndarray
    cyl_reflect: np.ndarray
    cyl_pattern: np.ndarray
    num_bodies: int
    kinds: tuple[str, ...]  # per static body: "building", "wall", "pole", "tree", "curb"


class World:
    """Everything both sensors see in one scene.

    ``walkway_height`` (m, default 0: one flat ground; ``SyntheticConfig`` checks its range): the walkways are slabs
    that high above the road, and the objects standing on one (their pose's ground cell) stand on its top.
    """

    def __init__(
        self,
        index: int,
        location: str,
        layout: Layout,
        scene_map: SceneMap,
        ground: GroundRaster,
        palette: Palette,
        statics: StaticStructure,
        objects: list[SceneObject],
        bounds: tuple[float, float, float, float],
        walkway_height: float = 0.0,
    ):
        self.walkway_height = float(walkway_height)
        self.index = index
        self.location = location
        self.layout = layout
        self.scene_map = scene_map
        self.ground = ground
        self.palette = palette
        self.statics = statics
        self.objects = objects
        self.bounds = bounds
        self.first_object_body = statics.num_bodies + 1
        # flatten object parts
        bx, cy = [], []
        for k, obj in enumerate(objects):
            for p in obj.parts:
                (bx if p.kind == "box" else cy).append((k, p))
        self._bpart_obj = np.array([k for k, _ in bx], dtype=np.int64)
        self._bpart = np.array([[p.x, p.y, p.z0, p.z1, p.hx, p.hy] for _, p in bx], dtype=np.float64).reshape(-1, 6)
        self._cpart_obj = np.array([k for k, _ in cy], dtype=np.int64)
        self._cpart = np.array([[p.x, p.y, p.z0, p.z1, p.hx] for _, p in cy], dtype=np.float64).reshape(-1, 5)
        s = statics
        fb = self.first_object_body

        def attrs(parts, field):
            return [getattr(p, field) for _, p in parts]

        self.prim_body = np.concatenate([s.box_body, fb + self._bpart_obj, s.cyl_body, fb + self._cpart_obj])
        self.prim_color = np.concatenate(
            [
                s.box_color,
                np.array(attrs(bx, "color")).reshape(-1, 3),
                s.cyl_color,
                np.array(attrs(cy, "color")).reshape(-1, 3),
            ]
        ).astype(np.float32)
        self.prim_reflect = np.concatenate(
            [s.box_reflect, attrs(bx, "reflect"), s.cyl_reflect, attrs(cy, "reflect")]
        ).astype(np.float32)
        self.prim_pattern = np.concatenate(
            [s.box_pattern, attrs(bx, "pattern"), s.cyl_pattern, attrs(cy, "pattern")]
        ).astype(np.int64)
        self.num_boxes = len(s.box_center) + len(bx)
        self._static_shadows: list[np.ndarray] | None = None

    def shadow_polygons(self, prims: Primitives) -> list[np.ndarray]:
        """Ground shadow outlines of every primitive in ``prims`` (from :meth:`primitives_at`)."""
        n_sb, n_sc, nb = len(self.statics.box_center), len(self.statics.cyl_center), prims.num_boxes
        if self._static_shadows is None:
            idx = np.concatenate([np.arange(n_sb), nb + np.arange(n_sc)])
            self._static_shadows = shadow_polygons(prims, self.palette.sun, idx)
        dynamic = np.concatenate([np.arange(n_sb, nb), nb + np.arange(n_sc, prims.num - nb)])
        return self._static_shadows + shadow_polygons(prims, self.palette.sun, dynamic)

    # ---- the ground surface ----------------------------------------------------------------------
    def ground_z(self, x, y) -> np.ndarray:
        """Height of the ground surface at global ``(x, y)`` (arrays): ``walkway_height`` on walkways, else 0."""
        mat = self.ground.lookup(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        return np.where(mat == SIDEWALK, self.walkway_height, 0.0)

    def surface(self) -> RaisedGround | None:
        """The ray caster's ground: ``None`` (the plane z = 0) on a flat world, else the raised walkways."""
        if not self.walkway_height:
            return None
        return RaisedGround(self.walkway_height, lambda x, y: self.ground.lookup(x, y) == SIDEWALK, self.ground.res)

    def _standing(self, poses: np.ndarray) -> np.ndarray:
        """``(N,)`` height of the ground under each object pose ``(N, 3)`` (zeros on a flat world)."""
        if not self.walkway_height or not len(poses):
            return np.zeros(len(poses))
        return self.ground_z(poses[:, 0], poses[:, 1])

    # ---- time queries -------------------------------------------------------------------------
    def ego_pose(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ego ``(x, y, yaw)`` at times ``t`` (rear-axle origin on the ego lane centre)."""
        lay = self.layout
        return lay.streets[0].line.pose(lay.ego_s0 + lay.ego_speed * np.asarray(t, dtype=np.float64), lay.ego_d)

    def object_poses(self, t: float) -> np.ndarray:
        """``(N, 3)`` ``(x, y, yaw)`` of every object at time ``t``."""
        out = np.zeros((len(self.objects), 3))
        for k, obj in enumerate(self.objects):
            x, y, yaw = pose_at(obj.trajectory, self.layout, t)
            out[k] = (float(x), float(y), float(yaw))
        return out

    def object_boxes(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Annotation boxes at ``t``: centres ``(N, 3)``, sizes ``(N, 3)`` (l, w, h), yaws ``(N,)``."""
        poses = self.object_poses(t)
        lwh = np.array([o.lwh for o in self.objects], dtype=np.float64).reshape(-1, 3)
        centres = np.concatenate([poses[:, :2], BOX_BOTTOM + lwh[:, 2:] / 2 + self._standing(poses)[:, None]], 1)
        return centres, lwh, poses[:, 2]

    def primitives_at(self, t: float) -> Primitives:
        poses = self.object_poses(t)
        lift = self._standing(poses)
        s = self.statics
        pb = poses[self._bpart_obj]
        c, sn = np.cos(pb[:, 2]), np.sin(pb[:, 2])
        bp = self._bpart
        bxy = np.stack([pb[:, 0] + c * bp[:, 0] - sn * bp[:, 1], pb[:, 1] + sn * bp[:, 0] + c * bp[:, 1]], 1)
        b_center = np.concatenate([bxy, ((bp[:, 2] + bp[:, 3]) / 2 + lift[self._bpart_obj])[:, None]], 1)
        b_half = np.stack([bp[:, 4], bp[:, 5], (bp[:, 3] - bp[:, 2]) / 2], 1)
        pc = poses[self._cpart_obj]
        c2, s2 = np.cos(pc[:, 2]), np.sin(pc[:, 2])
        cp = self._cpart
        cxy = np.stack([pc[:, 0] + c2 * cp[:, 0] - s2 * cp[:, 1], pc[:, 1] + s2 * cp[:, 0] + c2 * cp[:, 1]], 1)
        return Primitives(
            box_center=np.concatenate([s.box_center, b_center.reshape(-1, 3)]),
            box_half=np.concatenate([s.box_half, b_half.reshape(-1, 3)]),
            box_yaw=np.concatenate([s.box_yaw, pb[:, 2]]),
            cyl_center=np.concatenate([s.cyl_center, cxy.reshape(-1, 2)]),
            cyl_radius=np.concatenate([s.cyl_radius, cp[:, 4]]),
            cyl_z=np.concatenate([s.cyl_z, (cp[:, 2:4] + lift[self._cpart_obj, None]).reshape(-1, 2)]),
        )

    def body_of(self, prim: np.ndarray) -> np.ndarray:
        """Body id per hit primitive index (raycast GROUND -> 0, MISS -> -1)."""
        prim = np.asarray(prim)
        out = np.where(prim == -1, GROUND_BODY, NO_BODY).astype(np.int64)
        ok = prim >= 0
        out[ok] = self.prim_body[prim[ok]]
        return out

    def is_static_body(self, body: np.ndarray) -> np.ndarray:
        """True for the ground and static structures, and for objects that never move."""
        body = np.asarray(body)
        moving = np.array([o.trajectory.moving for o in self.objects], dtype=bool)
        out = (body >= 0) & (body < self.first_object_body)
        obj = body >= self.first_object_body
        out[obj] = ~moving[body[obj] - self.first_object_body]
        return out
