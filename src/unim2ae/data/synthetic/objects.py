"""The 10 nuScenes detection classes: plausible sizes, categories, and geometry built from primitives.

An object's geometry stays inside its annotation box shrunk by ``GEOM_MARGIN`` (larger than the
LiDAR's clipped range noise), and the box floats ``BOX_BOTTOM`` above the ground (larger than the same
noise), so a box contains its own LiDAR returns and no ground return.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from unim2ae.data.synthetic.materials import BUS, CABIN, CONE, PLAIN, STRIPES, WHEEL

BOX_BOTTOM = 0.025
GEOM_MARGIN = 0.03


@dataclass(frozen=True)
class ClassSpec:
    name: str  # detection class
    category: str  # nuScenes category name
    lwh_low: tuple[float, float, float]
    lwh_high: tuple[float, float, float]


CLASS_SPECS: dict[str, ClassSpec] = {
    c.name: c
    for c in (
        ClassSpec("car", "vehicle.car", (3.9, 1.7, 1.45), (5.1, 2.05, 1.95)),
        ClassSpec("truck", "vehicle.truck", (5.5, 2.2, 2.6), (9.5, 2.6, 3.6)),
        ClassSpec("bus", "vehicle.bus.rigid", (9.5, 2.6, 3.0), (12.5, 2.9, 3.6)),
        ClassSpec("trailer", "vehicle.trailer", (7.0, 2.4, 3.0), (12.0, 2.8, 4.0)),
        ClassSpec("construction_vehicle", "vehicle.construction", (5.0, 2.3, 2.6), (7.5, 2.9, 3.4)),
        ClassSpec("pedestrian", "human.pedestrian.adult", (0.55, 0.55, 1.55), (0.85, 0.8, 1.95)),
        ClassSpec("bicycle", "vehicle.bicycle", (1.6, 0.55, 1.05), (1.85, 0.7, 1.2)),
        ClassSpec("motorcycle", "vehicle.motorcycle", (1.9, 0.7, 1.2), (2.3, 0.95, 1.45)),
        ClassSpec("traffic_cone", "movable_object.trafficcone", (0.38, 0.38, 0.7), (0.48, 0.48, 1.05)),
        ClassSpec("barrier", "movable_object.barrier", (1.8, 0.45, 0.9), (2.6, 0.6, 1.1)),
    )
}
CYCLES = ("bicycle", "motorcycle")
VEHICLES = ("car", "truck", "bus", "trailer", "construction_vehicle")
RIDER_HEIGHT = 0.6  # a rider raises a cycle's box by this much


@dataclass(frozen=True)
class Part:
    """One primitive of an object, in the object frame (x forward, y left, z up from the ground).

    ``kind`` "box": centre ``(x, y)``, half extents ``(hx, hy)``, vertical span ``z0..z1``;
    ``kind`` "cyl": axis at ``(x, y)``, radius ``hx``, span ``z0..z1``.
    """

    kind: str
    x: float
    y: float
    z0: float
    z1: float
    hx: float
    hy: float
    color: tuple[float, float, float]
    reflect: float
    pattern: int


def sample_size(rng: np.random.Generator, name: str) -> tuple[float, float, float]:
    spec = CLASS_SPECS[name]
    lwh = rng.uniform(spec.lwh_low, spec.lwh_high)
    if name == "pedestrian":
        lwh[1] = min(lwh[1], lwh[0] + 0.1)
    return tuple(round(float(v), 3) for v in lwh)


_CAR_COLOURS = np.array(
    [
        [0.85, 0.85, 0.85],
        [0.08, 0.08, 0.09],
        [0.55, 0.56, 0.58],
        [0.62, 0.08, 0.07],
        [0.10, 0.18, 0.45],
        [0.85, 0.80, 0.70],
        [0.20, 0.35, 0.22],
        [0.90, 0.65, 0.10],
        [0.35, 0.18, 0.10],
        [0.40, 0.55, 0.75],
    ]
)
_CLOTHES = np.array(
    [
        [0.10, 0.10, 0.12],
        [0.15, 0.20, 0.40],
        [0.75, 0.15, 0.15],
        [0.85, 0.85, 0.80],
        [0.30, 0.45, 0.25],
        [0.55, 0.45, 0.30],
        [0.85, 0.65, 0.20],
        [0.45, 0.25, 0.50],
    ]
)
_SKIN = np.array([[0.90, 0.72, 0.60], [0.72, 0.52, 0.40], [0.45, 0.30, 0.22]])
DARK = (0.05, 0.05, 0.06)


def _c(a) -> tuple[float, float, float]:
    return tuple(float(v) for v in np.clip(a, 0, 1))


def build_parts(rng: np.random.Generator, name: str, lwh: tuple[float, float, float], rider: bool) -> list[Part]:
    """Primitives of one object whose annotation box has size ``lwh`` and bottom at ``BOX_BOTTOM``."""
    m = GEOM_MARGIN
    l, w, h = lwh
    hl, hw = l / 2 - m, w / 2 - m
    zb, zt = BOX_BOTTOM + m, BOX_BOTTOM + h - m
    hh = zt - zb
    paint = _c(_CAR_COLOURS[rng.integers(len(_CAR_COLOURS))] * rng.uniform(0.85, 1.1))
    refl = float(rng.uniform(15, 45))
    parts: list[Part] = []

    def box(x0, x1, y0, y1, z0, z1, color, reflect, pattern=PLAIN):
        parts.append(
            Part(
                "box",
                (x0 + x1) / 2,
                (y0 + y1) / 2,
                z0,
                z1,
                (x1 - x0) / 2,
                (y1 - y0) / 2,
                _c(color),
                float(reflect),
                pattern,
            )
        )

    def cyl(x, y, r, z0, z1, color, reflect, pattern=PLAIN):
        parts.append(Part("cyl", x, y, z0, z1, r, r, _c(color), float(reflect), pattern))

    def axles(xs, dia):
        for x in xs:
            box(x - dia / 2, x + dia / 2, -hw, hw, zb, zb + dia, DARK, 6, WHEEL)

    def person(x, y, r, z0, z1, with_legs=True):
        shirt = _CLOTHES[rng.integers(len(_CLOTHES))]
        pants = _CLOTHES[rng.integers(len(_CLOTHES))] * 0.7
        skin = _SKIN[rng.integers(len(_SKIN))]
        span = z1 - z0
        if with_legs:
            cyl(x, y, 0.75 * r, z0, z0 + 0.47 * span, pants, 20)
        cyl(x, y, r, z0 + (0.47 if with_legs else 0.0) * span, z0 + 0.84 * span, shirt, 25)
        cyl(x, y, min(0.11, 0.6 * r), z0 + 0.86 * span, z1, skin, 20)

    if name == "car":
        dia = min(0.66, 0.4 * hh)
        axles((hl - 0.2 * l, -hl + 0.2 * l), dia)
        box(-hl, hl, -hw, hw, zb + 0.25, zb + 0.55 * hh, paint, refl)
        box(-hl + 0.12 * l, hl - 0.3 * l, -0.92 * hw, 0.92 * hw, zb + 0.55 * hh, zt, paint, refl, CABIN)
    elif name == "truck":
        dia = 0.9
        axles((hl - 0.15 * l, -hl + 0.2 * l, -hl + 0.32 * l), dia)
        box(hl - 0.22 * l, hl, -hw, hw, zb + 0.35, zb + 0.8 * hh, paint, refl, CABIN)
        box(-hl, hl - 0.24 * l, -hw, hw, zb + 0.9, zt, _c(rng.uniform(0.5, 0.95, 3)), refl)
        box(-hl, hl - 0.22 * l, -0.6 * hw, 0.6 * hw, zb + 0.35, zb + 0.9, DARK, 8)
    elif name == "bus":
        axles((hl - 0.18 * l, -hl + 0.22 * l), 1.0)
        box(-hl, hl, -hw, hw, zb + 0.3, zt, paint, refl, BUS)
    elif name == "trailer":
        axles((-hl + 0.12 * l, -hl + 0.24 * l), 0.95)
        box(-hl, hl, -hw, hw, zb + 1.0, zt, _c(rng.uniform(0.5, 0.95, 3)), refl)
        box(hl - 0.6, hl - 0.3, -0.5 * hw, 0.5 * hw, zb, zb + 1.0, DARK, 8)
    elif name == "construction_vehicle":
        yellow = _c(np.array([0.90, 0.68, 0.10]) * rng.uniform(0.85, 1.1))
        box(-hl, hl - 0.25 * l, -hw, hw, zb, zb + 0.8, DARK, 8, WHEEL)
        box(-hl, 0.1 * l, -hw, hw, zb + 0.8, zb + 0.55 * hh, yellow, 35)
        box(-hl + 0.15 * l, 0.05 * l, -0.8 * hw, 0.2 * hw, zb + 0.55 * hh, zt, yellow, 35, CABIN)
        box(0.1 * l, hl - 0.1 * l, -0.2 * hw, 0.2 * hw, zb + 0.6 * hh, zb + 0.75 * hh, yellow, 35)
        box(hl - 0.1 * l, hl, -0.9 * hw, 0.9 * hw, zb, zb + 0.45 * hh, DARK, 10)
    elif name == "pedestrian":
        person(0.0, 0.0, 0.62 * min(hl, hw), zb, zt)
    elif name in CYCLES:
        dia = 0.66 if name == "bicycle" else 0.6
        frame_top = zt - (RIDER_HEIGHT if rider else 0.0)
        for x in (hl - dia / 2, -hl + dia / 2):
            box(x - dia / 2, x + dia / 2, -0.04, 0.04, zb, zb + dia, DARK, 8, WHEEL)
        body_w = 0.05 if name == "bicycle" else 0.6 * hw
        box(-hl + dia / 2, hl - dia / 2, -body_w, body_w, zb + 0.35, frame_top, paint, refl)
        if rider:
            person(-0.1 * l, 0.0, min(0.2, hw), frame_top - 0.05, zt, with_legs=False)
    elif name == "traffic_cone":
        orange = _c(np.array([0.95, 0.40, 0.05]) * rng.uniform(0.9, 1.05))
        box(-hl, hl, -hw, hw, zb, zb + 0.04, orange, 60)
        r = min(hl, hw)
        cyl(0.0, 0.0, 0.75 * r, zb + 0.04, zb + 0.45 * hh, orange, 70, CONE)
        cyl(0.0, 0.0, 0.5 * r, zb + 0.45 * hh, zb + 0.8 * hh, orange, 70, CONE)
        cyl(0.0, 0.0, 0.28 * r, zb + 0.8 * hh, zt, orange, 70)
    elif name == "barrier":
        box(-hl, hl, -hw, hw, zb, zt, (0.9, 0.9, 0.9), 80, STRIPES)
    else:
        raise ValueError(f"unknown detection class {name!r}")
    return parts
