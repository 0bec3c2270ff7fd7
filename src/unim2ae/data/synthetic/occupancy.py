"""Footprints over time: rejection placement keeps every pair of solids apart at every instant."""

from __future__ import annotations

import numpy as np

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
