"""Road layout of one scene: streets as centre polylines with lanes, parking strips and sidewalks.

A street's lateral offset ``d`` is measured along its left normal; traffic drives on the right, so
lanes with ``d < 0`` run along the polyline and lanes with ``d > 0`` run against it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LAYOUTS = ("intersection", "curved", "straight")
MAX_EGO_SPEED = 8.0  # m/s; the ego speed is drawn from U(4, MAX_EGO_SPEED)
ROAD_MARGIN = 110.0  # metres of road before and after the ego's travel
CROSS_HALF = 100.0  # half length of the crossing street of an intersection


class Polyline:
    """A dense 2D polyline parameterised by arc length ``s`` (vertex headings are smoothed)."""

    def __init__(self, xy: np.ndarray):
        xy = np.asarray(xy, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 2:
            raise ValueError(f"a polyline needs (K >= 2, 2) points, got {xy.shape}")
        seg = np.diff(xy, axis=0)
        self.xy = xy
        self.s = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
        seg_h = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
        vh = np.empty(len(xy))
        vh[0], vh[-1] = seg_h[0], seg_h[-1]
        vh[1:-1] = 0.5 * (seg_h[:-1] + seg_h[1:])
        self.heading = vh

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def pose(self, s, d=0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(x, y, heading)`` at arc length ``s`` (clipped to the polyline) and lateral offset ``d``."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        h = np.interp(s, self.s, self.heading)
        x = np.interp(s, self.s, self.xy[:, 0]) - np.sin(h) * d
        y = np.interp(s, self.s, self.xy[:, 1]) + np.cos(h) * d
        return x, y, h

    def offset(self, d: float, s0: float = 0.0, s1: float | None = None, step: float = 1.0) -> np.ndarray:
        """Points ``(K, 2)`` of the curve at lateral offset ``d`` between arc lengths ``s0`` and ``s1``."""
        s1 = self.length if s1 is None else s1
        n = max(2, int(np.ceil((s1 - s0) / step)) + 1)
        x, y, _ = self.pose(np.linspace(s0, s1, n), d)
        return np.stack([x, y], 1)

    def shifted(self, dxy: np.ndarray) -> Polyline:
        return Polyline(self.xy + np.asarray(dxy, dtype=np.float64))


@dataclass(frozen=True)
class Street:
    """One street: ``lanes`` per direction of ``lane_w`` metres, optional parking strips, sidewalks."""

    line: Polyline
    lanes: int
    lane_w: float
    park_right: bool
    park_left: bool
    park_w: float
    sidewalk_w: float

    @property
    def drive_half(self) -> float:
        return self.lanes * self.lane_w

    def edge(self, side: int) -> float:
        """Distance from the centre line to the curb on ``side`` (-1 right, +1 left)."""
        park = self.park_right if side < 0 else self.park_left
        return self.drive_half + (self.park_w if park else 0.0)

    def lane_offsets(self) -> list[tuple[float, int]]:
        """``(d, direction)`` of every lane centre; direction +1 runs along the polyline."""
        out = [(-(i + 0.5) * self.lane_w, 1) for i in range(self.lanes)]
        out += [((i + 0.5) * self.lane_w, -1) for i in range(self.lanes)]
        return out


@dataclass(frozen=True)
class Layout:
    """The streets of a scene (``streets[0]`` is the ego route) and where the ego drives on it."""

    kind: str
    streets: tuple[Street, ...]
    ego_d: float  # lateral offset of the ego lane centre on streets[0]
    ego_s0: float  # arc length of the ego at t = 0
    ego_speed: float  # m/s along streets[0]
    crossing_s: float | None  # arc length on streets[0] where streets[1] crosses (intersection)


def _arc_polyline(lengths_curvatures: list[tuple[float, float]], heading0: float, step: float = 1.0) -> np.ndarray:
    """Integrate straight/arc pieces ``(length, curvature)`` into points every ``step`` metres."""
    pts = [np.zeros(2)]
    h = heading0
    for length, kappa in lengths_curvatures:
        n = max(1, int(round(length / step)))
        ds = length / n
        for _ in range(n):
            h_mid = h + 0.5 * kappa * ds
            pts.append(pts[-1] + ds * np.array([np.cos(h_mid), np.sin(h_mid)]))
            h += kappa * ds
    return np.stack(pts)


def _street(rng: np.random.Generator, line: Polyline) -> Street:
    return Street(
        line=line,
        lanes=int(rng.integers(1, 3)),
        lane_w=float(rng.uniform(3.2, 3.7)),
        park_right=bool(rng.random() < 0.6),
        park_left=bool(rng.random() < 0.6),
        park_w=2.6,
        sidewalk_w=float(rng.uniform(2.8, 4.2)),
    )


def make_layout(rng: np.random.Generator, kind: str, duration: float, margin: float = ROAD_MARGIN) -> Layout:
    """Streets around an ego that drives for ``duration`` seconds, with ``margin`` metres of road each way."""
    if kind not in LAYOUTS:
        raise ValueError(f"unknown layout {kind!r}; expected one of {LAYOUTS}")
    ego_speed = float(rng.uniform(4.0, MAX_EGO_SPEED))
    ego_travel = ego_speed * duration
    length = ego_travel + 2 * margin
    heading0 = float(rng.uniform(-np.pi, np.pi))
    if kind == "curved":
        turn = float(rng.uniform(np.radians(40), np.radians(100))) * (1 if rng.random() < 0.5 else -1)
        arc = 0.5 * length
        pieces = [(0.25 * length, 0.0), (arc, turn / arc), (0.25 * length, 0.0)]
    else:
        pieces = [(length, 0.0)]
    route = Polyline(_arc_polyline(pieces, heading0))
    ego_s0 = margin
    main = _street(rng, route)
    streets = [main]
    crossing_s = None
    if kind == "intersection":
        crossing_s = ego_s0 + ego_travel * float(rng.uniform(0.35, 0.65))
        x, y, h = route.pose(crossing_s)
        half = CROSS_HALF
        hc = float(h) + np.pi / 2
        a = np.array([x, y]) - half * np.array([np.cos(hc), np.sin(hc)])
        pts = a + np.arange(0, 2 * half + 0.5, 1.0)[:, None] * np.array([np.cos(hc), np.sin(hc)])
        streets.append(_street(rng, Polyline(pts)))
    lane = int(rng.integers(0, main.lanes))
    ego_d = -(lane + 0.5) * main.lane_w
    return Layout(
        kind=kind,
        streets=tuple(streets),
        ego_d=ego_d,
        ego_s0=ego_s0,
        ego_speed=ego_speed,
        crossing_s=crossing_s,
    )


def shift_layout(layout: Layout, dxy: np.ndarray) -> Layout:
    """The same layout translated by ``dxy`` (so the global frame has positive coordinates)."""
    streets = tuple(
        Street(s.line.shifted(dxy), s.lanes, s.lane_w, s.park_right, s.park_left, s.park_w, s.sidewalk_w)
        for s in layout.streets
    )
    return Layout(layout.kind, streets, layout.ego_d, layout.ego_s0, layout.ego_speed, layout.crossing_s)
