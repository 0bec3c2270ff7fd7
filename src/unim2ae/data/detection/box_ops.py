"""Box geometry the detection data path needs, in numpy float64: points in boxes, BEV corners, BEV overlap.

Axis names: ``P`` points, ``M, N, K`` boxes. Boxes follow the project convention (docs/data.md):
``(M, 9)`` ``(x, y, z, l, w, h, yaw, vx, vy)``, ``z`` the box centre, ``l`` along the heading, ``yaw``
counter-clockwise from +x. Only the first 7 columns are read.

The overlap test is the separating-axis theorem on rotated rectangles: two convex polygons are
disjoint iff their projections on one of the edge normals (two per rectangle) do not overlap.
Rectangles that only touch count as not overlapping.
"""

from __future__ import annotations

import numpy as np

# Corner order (local l-axis, w-axis signs), counter-clockwise: front-left, rear-left, rear-right, front-right.
_CORNER_SIGNS = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])


def _as_boxes(boxes: np.ndarray, name: str = "boxes") -> np.ndarray:
    b = np.asarray(boxes, dtype=np.float64)
    if b.ndim != 2 or b.shape[1] < 7:
        raise ValueError(f"{name} must be (M, >=7) (x, y, z, l, w, h, yaw, ...), got shape {b.shape}")
    return b


def points_in_boxes(xyz: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Which points lie inside which box (closed boxes: points on a face count as inside).

    Args:
        xyz: ``(P, 3)`` points.
        boxes: ``(M, >=7)`` ``(x, y, z_centre, l, w, h, yaw, ...)``.
    Returns:
        ``(P, M)`` bool.
    """
    b = _as_boxes(boxes)
    p = np.asarray(xyz, dtype=np.float64)[:, :3]
    out = np.zeros((len(p), len(b)), dtype=bool)
    for j, (cx, cy, cz, length, width, height, yaw) in enumerate(b[:, :7]):
        # cheap circumscribed-square pre-filter, then the exact test in the box frame
        r = 0.5 * np.hypot(length, width)
        near = (np.abs(p[:, 0] - cx) <= r) & (np.abs(p[:, 1] - cy) <= r) & (np.abs(p[:, 2] - cz) <= 0.5 * height)
        near = np.flatnonzero(near)
        if len(near) == 0:
            continue
        dx, dy = p[near, 0] - cx, p[near, 1] - cy
        c, s = np.cos(yaw), np.sin(yaw)
        along, across = dx * c + dy * s, -dx * s + dy * c
        out[near[(np.abs(along) <= 0.5 * length) & (np.abs(across) <= 0.5 * width)], j] = True
    return out


def bev_corners(boxes: np.ndarray) -> np.ndarray:
    """``(M, >=7)`` boxes -> ``(M, 4, 2)`` float64 BEV corners, counter-clockwise."""
    b = _as_boxes(boxes)
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    rot = np.stack([np.stack([c, -s], axis=-1), np.stack([s, c], axis=-1)], axis=-2)  # (M, 2, 2)
    local = _CORNER_SIGNS[None] * b[:, None, 3:5]  # (M, 4, 2) (along, across)
    return np.einsum("mij,mkj->mki", rot, local) + b[:, None, :2]


def _edge_normals(corners: np.ndarray) -> np.ndarray:
    """``(M, 4, 2)`` corners -> ``(M, 2, 2)`` the two edge directions of each rectangle (its SAT axes)."""
    return np.stack([corners[:, 0] - corners[:, 1], corners[:, 0] - corners[:, 3]], axis=1)


def bev_overlap(a: np.ndarray, b: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    """Whether rotated BEV rectangles overlap with positive area.

    Args:
        a: ``(N, >=7)`` boxes; b: ``(K, >=7)`` boxes.
        eps: projections overlapping by less than this (metres, along an edge direction) are separate.
    Returns:
        ``(N, K)`` bool.
    """
    ca, cb = bev_corners(a), bev_corners(b)
    if len(ca) == 0 or len(cb) == 0:
        return np.zeros((len(ca), len(cb)), dtype=bool)
    axes = np.concatenate(
        [np.broadcast_to(_edge_normals(ca)[:, None], (len(ca), len(cb), 2, 2)),
         np.broadcast_to(_edge_normals(cb)[None], (len(ca), len(cb), 2, 2))],
        axis=2,
    )  # (N, K, 4, 2); rectangles' normals are their edge directions
    axes = axes / np.maximum(np.linalg.norm(axes, axis=-1, keepdims=True), 1e-12)
    pa = np.einsum("nkad,ncd->nkac", axes, ca)  # (N, K, 4 axes, 4 corners)
    pb = np.einsum("nkad,kcd->nkac", axes, cb)
    separated = (pa.max(-1) <= pb.min(-1) + eps) | (pb.max(-1) <= pa.min(-1) + eps)
    return ~separated.any(-1)
