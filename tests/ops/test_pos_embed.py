"""Sine embeddings against element-by-element formulas."""

from __future__ import annotations

import math

import torch

from unim2ae.ops.pos_embed import sine_embed_3d, window_sine_embed


def test_window_sine_embed_formula():
    pos = torch.tensor([[0, 0, 0], [15, 3, 0], [7, 12, 0]])  # (x, y, z), window 16x16x1
    dim = 16
    e = window_sine_embed(pos, (16, 16, 1), dim, temperature=10000.0)
    assert e.shape == (3, dim)
    n = dim // 2
    for t in range(3):
        for a in range(2):  # x block then y block; z (window 1) not embedded
            p = float(pos[t, a]) - 8.0
            for i in range(n):
                f = 10000.0 ** (2 * (i // 2) / n)
                want = math.sin(p / f) if i % 2 == 0 else math.cos(p / f)
                assert abs(float(e[t, a * n + i]) - want) < 1e-5


def test_sine_embed_3d_formula():
    X, Y, Z, F = 3, 4, 2, 6
    e = sine_embed_3d((X, Y, Z), F)
    assert e.shape == (3 * F, X, Y, Z)
    for x, y, z in [(0, 0, 0), (2, 3, 1), (1, 2, 0)]:
        for axis, (idx, n) in enumerate(zip((x, y, z), (X, Y, Z))):
            p = (idx + 1) / (n + 1e-6) * 2 * math.pi
            for i in range(F):
                f = 10000.0 ** (2 * (i // 2) / F)
                want = math.sin(p / f) if i % 2 == 0 else math.cos(p / f)
                assert abs(float(e[axis * F + i, x, y, z]) - want) < 1e-5
