"""Rotated BEV and 3-D IoU of boxes, batched over all pairs in plain PyTorch (reference §4.5 IoU3D).

Boxes are the project's ``(x, y, z, l, w, h, yaw[, vx, vy])`` with ``z`` the box centre and ``l`` along the
heading. The official code uses a CUDA kernel; here the intersection of two rotated rectangles is the convex
polygon whose vertices are taken from 24 candidates per pair — the 4 corners of each box and the 16
edge-line crossings — keeping those inside both (closed) boxes, sorted by angle about their centroid and
summed with the shoelace formula. Pairs whose circumscribed circles are apart are 0 without clipping; all
other pairs are clipped at once, in chunks that bound the memory; there is no loop over pairs.

Axis names: ``N`` boxes of ``a``, ``M`` boxes of ``b``.
"""

from __future__ import annotations

import torch

# clipped pairs per chunk: ~2 KiB of temporaries per pair, so a chunk stays around 64 MiB
_MAX_PAIRS = 32768
# pairs per chunk of the circle prefilter (a few floats each)
_MAX_FILTER_PAIRS = 1 << 22


def _tol(dtype: torch.dtype) -> float:
    # closed-box tolerance relative to the pair's size: a corner on the other box's edge counts as inside
    return 64 * torch.finfo(dtype).eps


def _check_boxes(boxes: torch.Tensor, name: str) -> None:
    if boxes.dim() != 2 or boxes.shape[1] not in (7, 9):
        raise ValueError(f"{name}: expected boxes (M, 7) or (M, 9), got shape {tuple(boxes.shape)}")


def _compute_dtype(*tensors: torch.Tensor) -> torch.dtype:
    return torch.float64 if any(t.dtype == torch.float64 for t in tensors) else torch.float32


def box_corners_bev(boxes: torch.Tensor) -> torch.Tensor:
    """BEV corners, counter-clockwise, starting at the front-left corner.

    Args:
        boxes: ``(M, 7|9)`` ``(x, y, z, l, w, h, yaw, ...)``.
    Returns:
        ``(M, 4, 2)`` fp32 (fp64 for fp64 input) ``(x, y)`` of ``centre + R(yaw) (±l/2, ±w/2)``.
    """
    _check_boxes(boxes, "box_corners_bev")
    with torch.autocast(device_type=boxes.device.type, enabled=False):
        b = boxes.to(_compute_dtype(boxes))
        return _corners(b[:, :2], b[:, 3], b[:, 4], b[:, 6])


def _corners(centre: torch.Tensor, l: torch.Tensor, w: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """``centre (..., 2)``, ``l, w, yaw (...)`` -> ``(..., 4, 2)`` counter-clockwise corners."""
    sx = torch.tensor([0.5, -0.5, -0.5, 0.5], dtype=centre.dtype, device=centre.device)
    sy = torch.tensor([0.5, 0.5, -0.5, -0.5], dtype=centre.dtype, device=centre.device)
    dx, dy = l[..., None] * sx, w[..., None] * sy  # (..., 4) in the box frame
    c, s = torch.cos(yaw)[..., None], torch.sin(yaw)[..., None]
    x = centre[..., 0:1] + c * dx - s * dy
    y = centre[..., 1:2] + s * dx + c * dy
    return torch.stack([x, y], dim=-1)


def _cross(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _pair_intersection(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a (P, 7+)``, ``b (P, 7+)`` aligned pairs in the compute dtype -> ``(P,)`` BEV intersection areas."""
    P = a.shape[0]
    # work in box a's frame (area is invariant): a is axis-aligned at the origin, and fp32 keeps its
    # precision for small boxes far from the sensor
    hla, hwa = a[:, 3:4] / 2, a[:, 4:5] / 2  # (P, 1)
    ca, sa = torch.cos(a[:, 6:7]), torch.sin(a[:, 6:7])
    d = b[:, :2] - a[:, :2]
    cb = torch.stack([ca[:, 0] * d[:, 0] + sa[:, 0] * d[:, 1], -sa[:, 0] * d[:, 0] + ca[:, 0] * d[:, 1]], dim=-1)
    yaw_b = b[:, 6] - a[:, 6]
    hlb, hwb = b[:, 3:4] / 2, b[:, 4:5] / 2
    corners_a = _corners(torch.zeros_like(cb), a[:, 3], a[:, 4], torch.zeros_like(yaw_b))  # (P, 4, 2)
    corners_b = _corners(cb, b[:, 3], b[:, 4], yaw_b)  # (P, 4, 2)

    # crossings of b's 4 edge lines (q_j + t e_j) with a's side lines x = ±l/2 and y = ±w/2 (a is axis-aligned)
    q, e = corners_b, corners_b.roll(-1, dims=1) - corners_b  # (P, 4, 2)
    qx, qy, ex, ey = q[:, None, :, 0], q[:, None, :, 1], e[:, None, :, 0], e[:, None, :, 1]  # (P, 1, 4)
    sx, sy = torch.cat([hla, -hla], 1)[:, :, None], torch.cat([hwa, -hwa], 1)[:, :, None]  # (P, 2, 1)
    ex_safe = torch.where(ex == 0, torch.ones_like(ex), ex)
    ey_safe = torch.where(ey == 0, torch.ones_like(ey), ey)
    on_x = torch.stack([sx.expand(P, 2, 4), qy + (sx - qx) / ex_safe * ey], dim=-1)  # (P, 2, 4, 2)
    on_y = torch.stack([qx + (sy - qy) / ey_safe * ex, sy.expand(P, 2, 4)], dim=-1)
    parallel = torch.cat([(ex == 0).expand(P, 2, 4), (ey == 0).expand(P, 2, 4)], dim=1).reshape(P, 16)
    cand = torch.cat([corners_a, corners_b, on_x.reshape(P, 8, 2), on_y.reshape(P, 8, 2)], dim=1)  # (P, 24, 2)

    # a candidate is an intersection vertex (or a point on its boundary) iff it lies in both closed boxes
    tol = _tol(cand.dtype) * (hla + hwa + hlb + hwb + cb.norm(dim=-1, keepdim=True))  # (P, 1)
    valid = (cand[..., 0].abs() <= hla + tol) & (cand[..., 1].abs() <= hwa + tol)
    cyb, syb = torch.cos(yaw_b)[:, None], torch.sin(yaw_b)[:, None]
    rel_b = cand - cb[:, None]
    u = rel_b[..., 0] * cyb + rel_b[..., 1] * syb
    v = rel_b[..., 1] * cyb - rel_b[..., 0] * syb
    valid &= (u.abs() <= hlb + tol) & (v.abs() <= hwb + tol)
    valid[:, 8:] &= ~parallel

    cand = cand.masked_fill(~valid[..., None], 0.0)  # drops the inf/nan of near-parallel crossings too
    count = valid.sum(dim=1, keepdim=True)  # (P, 1)
    centroid = cand.sum(dim=1, keepdim=True) / count.clamp_min(1)[..., None]  # (P, 1, 2)
    rel = cand - centroid
    angle = torch.atan2(rel[..., 1], rel[..., 0]).masked_fill(~valid, 10.0)  # invalid ones sort last
    angle, order = angle.sort(dim=1)
    # invalid slots repeat the first vertex: they close the polygon and add nothing
    order = torch.where(angle < 10.0, order, order[:, :1])
    rel = rel.gather(1, order[..., None].expand(P, 24, 2))
    area = 0.5 * _cross(rel, rel.roll(-1, dims=1)).sum(dim=1)
    return torch.where(count[:, 0] >= 3, area.clamp_min(0), torch.zeros_like(area))


def bev_intersection_area(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Area of the intersection of every pair of rotated BEV rectangles.

    Only pairs whose circumscribed circles overlap are clipped (one host sync to list them); the others are 0.

    Args:
        a: ``(N, 7|9)`` boxes; b: ``(M, 7|9)`` boxes.
    Returns:
        ``(N, M)`` fp32 (fp64 for fp64 input) intersection areas in m², on ``a``'s device; also under autocast.
    """
    _check_boxes(a, "bev_intersection_area(a)")
    _check_boxes(b, "bev_intersection_area(b)")
    dtype = _compute_dtype(a, b)
    with torch.autocast(device_type=a.device.type, enabled=False):
        a, b = a.to(dtype), b.to(dtype)
        area = a.new_zeros(a.shape[0], b.shape[0])
        if area.numel() == 0:
            return area
        radius_a = 0.5 * torch.hypot(a[:, 3], a[:, 4])
        radius_b = 0.5 * torch.hypot(b[:, 3], b[:, 4])
        rows = max(1, _MAX_FILTER_PAIRS // b.shape[0])
        for r in range(0, a.shape[0], rows):
            # direct differences, not cdist (its matmul form loses centimetres at 50 m in fp32)
            dist = (a[r : r + rows, None, :2] - b[None, :, :2]).norm(dim=-1)
            near = dist <= (radius_a[r : r + rows, None] + radius_b[None, :]) * (1 + 1e-3)
            ia, ib = near.nonzero(as_tuple=True)
            ia = ia + r
            for k in range(0, ia.numel(), _MAX_PAIRS):
                i, j = ia[k : k + _MAX_PAIRS], ib[k : k + _MAX_PAIRS]
                area[i, j] = _pair_intersection(a[i], b[j])
        return area


def iou_bev(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Rotated BEV IoU. ``a (N, 7|9)``, ``b (M, 7|9)`` -> ``(N, M)`` ``inter / max(area_a + area_b - inter, 1e-8)``."""
    inter = bev_intersection_area(a, b)
    with torch.autocast(device_type=inter.device.type, enabled=False):
        a, b = a.to(inter.dtype), b.to(inter.dtype)
        area_a, area_b = a[:, 3] * a[:, 4], b[:, 3] * b[:, 4]
        return inter / (area_a[:, None] + area_b[None, :] - inter).clamp_min(1e-8)


def iou_3d(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """3-D IoU of yaw-rotated boxes (official IoU3D: BEV intersection × height overlap).

    Args:
        a: ``(N, 7|9)`` boxes; b: ``(M, 7|9)`` boxes (``z`` the box centre).
    Returns:
        ``(N, M)`` fp32 (fp64 for fp64 input): ``inter / max(vol_a + vol_b - inter, 1e-8)`` with
        ``inter = area_bev · max(0, min(top) - max(bottom))``.
    """
    area = bev_intersection_area(a, b)
    with torch.autocast(device_type=area.device.type, enabled=False):
        a, b = a.to(area.dtype), b.to(area.dtype)
        top = torch.minimum(a[:, None, 2] + a[:, None, 5] / 2, b[None, :, 2] + b[None, :, 5] / 2)
        bottom = torch.maximum(a[:, None, 2] - a[:, None, 5] / 2, b[None, :, 2] - b[None, :, 5] / 2)
        inter = area * (top - bottom).clamp_min(0)
        vol_a = a[:, 3] * a[:, 4] * a[:, 5]
        vol_b = b[:, 3] * b[:, 4] * b[:, 5]
        return inter / (vol_a[:, None] + vol_b[None, :] - inter).clamp_min(1e-8)
