"""Value transforms between the official conventions and ours (pure functions on tensors; inputs never modified).

Box code of the TransFusion prediction heads (official-downstream §4.4, docs/data.md): the official ``dim`` head
predicts ``[log w, log l, log h]`` and ``rot`` predicts ``[sin θ, cos θ]`` with ``θ = −yaw − π/2``; ours predict
``[log l, log w, log h]`` and ``[sin yaw, cos yaw]``. Since ``sin(−θ − π/2) = −cos θ`` and ``cos(−θ − π/2) =
−sin θ``, our ``(sin yaw, cos yaw) = (−out[1], −out[0])`` of the official output, so the last conv's rows are
swapped and negated (a 1x1 conv is linear in its weight and bias). Centre, height (the gravity-centre z in both),
velocity and the class heatmap (the same class order) are identical.

Swin PatchMerging (official-downstream §13.8): mmdet's merge concatenates the 2x2 block with ``nn.Unfold``, channel
``c * 4 + p`` with ``p = 2 * row + col``; ours (= Microsoft Swin and the official pre-training) concatenates the
children ``[(0,0), (1,0), (0,1), (1,1)]`` (row, col), channel ``m * C + c``. So ``p = (0, 2, 1, 3)[m]``.
"""

from __future__ import annotations

import torch

# our dim rows (l, w, h) read the official rows (w, l, h)
DIM_ROWS: tuple[int, ...] = (1, 0, 2)
# our rot rows (sin yaw, cos yaw) = (-cos θ, -sin θ): official rows (1, 0), negated
ROT_ROWS: tuple[int, ...] = (1, 0)
ROT_SIGNS: tuple[float, ...] = (-1.0, -1.0)
# Unfold position p of our (Microsoft) block child m
UNFOLD_POSITION: tuple[int, ...] = (0, 2, 1, 3)


def select_rows(value: torch.Tensor, rows: tuple[int, ...], signs: tuple[float, ...] | None = None) -> torch.Tensor:
    """``value (O, ...)`` -> ``(len(rows), ...)``: row ``r`` of the result is ``signs[r] * value[rows[r]]``."""
    if value.shape[0] != len(rows):
        raise ValueError(f"select_rows: expected {len(rows)} rows, got shape {tuple(value.shape)}")
    out = value.index_select(0, torch.tensor(rows, device=value.device))
    if signs is not None:
        s = torch.tensor(signs, dtype=value.dtype, device=value.device)
        out = out * s.view(-1, *([1] * (value.dim() - 1)))
    return out


def official_dim_to_ours(tensor: str, value: torch.Tensor) -> torch.Tensor:
    """Last conv of the ``dim`` head: weight ``(3, I, 1)`` or bias ``(3,)``, rows (w, l, h) -> (l, w, h)."""
    return select_rows(value, DIM_ROWS)


def official_rot_to_ours(tensor: str, value: torch.Tensor) -> torch.Tensor:
    """Last conv of the ``rot`` head: weight ``(2, I, 1)`` or bias ``(2,)``, (sin θ, cos θ) -> (sin yaw, cos yaw)."""
    return select_rows(value, ROT_ROWS, ROT_SIGNS)


def unfold_merge_to_ours(tensor: str, value: torch.Tensor) -> torch.Tensor:
    """mmdet PatchMerging tensors, Unfold channel order -> ours: ``reduction.weight (O, 4C)`` columns, or
    ``norm.weight / norm.bias (4C,)``."""
    if value.shape[-1] % 4:
        raise ValueError(f"unfold_merge_to_ours: last dim {value.shape[-1]} is not 4 * C")
    C = value.shape[-1] // 4
    lead = value.shape[:-1]
    # (..., C, 4) indexed [c, p] -> (..., 4, C) indexed [m, c] with p = UNFOLD_POSITION[m]
    by_position = value.reshape(*lead, C, 4).index_select(-1, torch.tensor(UNFOLD_POSITION, device=value.device))
    return by_position.transpose(-1, -2).reshape(*lead, 4 * C)


def conv1d_to_linear(tensor: str, value: torch.Tensor) -> torch.Tensor:
    """A 1x1 ``Conv1d`` weight ``(O, I, 1)`` -> ``nn.Linear`` ``(O, I)``; a bias as it is."""
    return value[..., 0] if tensor == "weight" else value


def negated_conv1d_to_linear(tensor: str, value: torch.Tensor) -> torch.Tensor:
    """The occupancy head (docs/fidelity.md L1): the official logit is for "fake / empty" and ours for "real",
    ``logit_ours = -logit_official``, so weight and bias are negated (and the 1x1 Conv1d becomes a Linear)."""
    return -conv1d_to_linear(tensor, value)


def flatten_token(tensor: str, value: torch.Tensor) -> torch.Tensor:
    """A ``(1, 1, C)`` mask token -> ``(C,)``."""
    return value.reshape(-1)


def z_major_queries_to_x_major(grid_xyz: tuple[int, int, int]):
    """``VolumeTransform.volume_embedding`` rows are ordered ``(z, y, x)`` (row ``(iz * Y + iy) * X + ix``; the
    official reshape is ``(B, Z, H=Y, W=X, C)``); ours are x-major (row ``(ix * Y + iy) * Z + iz``)."""
    X, Y, Z = grid_xyz

    def transform(tensor: str, value: torch.Tensor) -> torch.Tensor:
        if value.shape[0] != X * Y * Z:
            raise ValueError(f"volume queries: {value.shape[0]} rows, the camera grid has {X}x{Y}x{Z} cells")
        return value.reshape(Z, Y, X, -1).permute(2, 1, 0, 3).reshape(X * Y * Z, -1)

    return transform
