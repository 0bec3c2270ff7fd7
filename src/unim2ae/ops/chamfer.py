"""Chamfer distance between batches of small padded point sets (squared L2, both directions).

Axis names: ``N`` sets (voxels), ``K`` source slots (predictions), ``M`` destination slots
(ground-truth points). Padding slots are ignored in both directions.

Official reductions (reference §2.7), reproduced by :func:`chamfer_loss`:
``src`` = mean over all valid source points of the distance to their nearest valid destination
point; ``dst`` = per set, the mean over its valid destination points of the distance to the nearest
valid source point, then the mean over sets.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class ChamferDistances:
    """Per-point nearest squared distances.

    Attributes:
        src_to_dst: ``(N, K)``, 0 at padded source slots and in sets with no valid destination.
        dst_to_src: ``(N, M)``, 0 at padded destination slots and in sets with no valid source.
        src_valid / dst_valid: ``(N, K)`` / ``(N, M)`` bool, the slots that count.
    """

    src_to_dst: torch.Tensor
    dst_to_src: torch.Tensor
    src_valid: torch.Tensor
    dst_valid: torch.Tensor


def _valid(points: torch.Tensor, padding: torch.Tensor | None) -> torch.Tensor:
    if padding is None:
        return torch.ones(points.shape[:2], dtype=torch.bool, device=points.device)
    if padding.shape != points.shape[:2]:
        raise ValueError(f"chamfer: padding {tuple(padding.shape)} does not match points {tuple(points.shape)}")
    return ~padding.bool()


def chamfer_distance(
    src: torch.Tensor,
    dst: torch.Tensor,
    src_padding: torch.Tensor | None = None,
    dst_padding: torch.Tensor | None = None,
) -> ChamferDistances:
    """Nearest-neighbour squared distances both ways.

    Args:
        src: ``(N, K, 3)``; dst: ``(N, M, 3)``; paddings: ``(N, K)`` / ``(N, M)`` bool, True = empty slot.
    """
    if src.dim() != 3 or dst.dim() != 3 or src.shape[0] != dst.shape[0] or src.shape[2] != dst.shape[2]:
        raise ValueError(f"chamfer: expected (N, K, D) and (N, M, D), got {tuple(src.shape)}, {tuple(dst.shape)}")
    sv, dv = _valid(src, src_padding), _valid(dst, dst_padding)
    if src.shape[0] == 0 or src.shape[1] == 0 or dst.shape[1] == 0:
        z = src.sum() * 0 + dst.sum() * 0  # keep the graph connected
        return ChamferDistances(z.expand(src.shape[:2]), z.expand(dst.shape[:2]), sv & False, dv & False)
    # nearest neighbours from the cheap |a|^2 + |b|^2 - 2ab form without a graph, then the exact
    # squared distance of each chosen pair with a graph: same values and gradients as a min over the
    # full (N, K, M, 3) difference tensor, at a fraction of its memory
    with torch.no_grad():
        d = (
            src.pow(2).sum(-1)[:, :, None] + dst.pow(2).sum(-1)[:, None, :] - 2 * torch.bmm(src, dst.transpose(1, 2))
        )  # (N, K, M)
        inf = torch.finfo(d.dtype).max
        nn_of_src = d.masked_fill(~dv[:, None, :], inf).argmin(dim=2)  # (N, K)
        nn_of_dst = d.masked_fill(~sv[:, :, None], inf).argmin(dim=1)  # (N, M)
    s2d = (src - torch.gather(dst, 1, nn_of_src[..., None].expand_as(src))).pow(2).sum(-1)
    d2s = (dst - torch.gather(src, 1, nn_of_dst[..., None].expand_as(dst))).pow(2).sum(-1)
    has_dst, has_src = dv.any(1, keepdim=True), sv.any(1, keepdim=True)
    s2d = torch.where(sv & has_dst, s2d, torch.zeros_like(s2d))
    d2s = torch.where(dv & has_src, d2s, torch.zeros_like(d2s))
    return ChamferDistances(s2d, d2s, sv & has_dst, dv & has_src)


def chamfer_distance_reference(
    src: torch.Tensor,
    dst: torch.Tensor,
    src_padding: torch.Tensor | None = None,
    dst_padding: torch.Tensor | None = None,
) -> ChamferDistances:
    """Same contract, one set and one point at a time."""
    sv, dv = _valid(src, src_padding), _valid(dst, dst_padding)

    def nearest(points, valid, others, others_valid):
        rows = []
        for n in range(points.shape[0]):
            cand = others[n][others_valid[n]]
            rows.append(
                torch.stack(
                    [
                        ((cand - points[n, i]) ** 2).sum(-1).min()
                        if valid[n, i] and len(cand)
                        else points.new_zeros(())
                        for i in range(points.shape[1])
                    ]
                )
            )
        return torch.stack(rows) if rows else points.new_zeros(points.shape[:2])

    has_dst, has_src = dv.any(1, keepdim=True), sv.any(1, keepdim=True)
    return ChamferDistances(nearest(src, sv, dst, dv), nearest(dst, dv, src, sv), sv & has_dst, dv & has_src)


def chamfer_loss(dist: ChamferDistances) -> tuple[torch.Tensor, torch.Tensor]:
    """Official reductions: ``(loss_src, loss_dst)`` scalars (see module docstring).

    ``loss_src`` averages over every valid source point of every set; ``loss_dst`` averages per set,
    then over the sets that have at least one valid destination point.
    """
    n_src = dist.src_valid.sum().clamp(min=1)
    loss_src = dist.src_to_dst.sum() / n_src
    per_set_n = dist.dst_valid.sum(1)
    has = per_set_n > 0
    per_set = dist.dst_to_src.sum(1)[has] / per_set_n[has]
    loss_dst = per_set.sum() / has.sum().clamp(min=1)
    return loss_src, loss_dst
