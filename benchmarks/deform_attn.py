"""One MMIM deformable self-attention layer (2 levels = LiDAR and camera volumes), forward + backward.

Compares our ``deform_attn`` gather fast path against a port of the official MSDA3D algorithm
(reference §5: value_proj, one 5-D ``F.grid_sample`` per level on ``[B*H, Dh, X, Y, Z]`` with
``(z, y, x)`` grids, stacked samples times attention weights, output_proj). Both layers share the
same projections and inputs; only the sampling core differs.

Memory: each implementation runs in a fresh subprocess; we report the growth of the process's peak
resident set size (``resource.getrusage(RUSAGE_SELF).ru_maxrss``) over one forward+backward, measured
after the inputs and parameters are allocated (so it is the step's working memory, not the model).

    python benchmarks/deform_attn.py                 # 200x200x2 volumes, 20 000 queries (short)
    python benchmarks/deform_attn.py --full          # all 2*80 000 queries (the real MMIM layer)
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import torch
import torch.nn.functional as F
from torch import nn

from unim2ae.ops.deform_attn import deform_attn, level_starts


class MSDA3DLayer(nn.Module):
    """Projections of an MSDA3D layer; ``core`` = ``"official"`` (grid_sample per level) or ``"ours"``."""

    def __init__(self, dim: int, heads: int, levels: int, points: int, core: str):
        super().__init__()
        self.h, self.lv, self.k, self.core = heads, levels, points, core
        self.value_proj = nn.Linear(dim, dim)
        self.offsets = nn.Linear(dim, heads * levels * points * 3)
        self.weights = nn.Linear(dim, heads * levels * points)
        self.out_proj = nn.Linear(dim, dim)
        nn.init.normal_(self.offsets.weight, std=0.01)

    def forward(self, x, pos, ref_zyx, shapes_xyz, query_index):
        """x, pos ``(B, S, C)`` tokens (each level flattened x-major, like the official code);
        ref_zyx ``(B, S, 3)`` normalised voxel centres in (z, y, x); shapes_xyz ``(Lv, 3)`` = (X, Y, Z)."""
        B, S, C = x.shape
        q = (x + pos)[:, query_index]
        Q = q.shape[1]
        value = self.value_proj(x).view(B, S, self.h, C // self.h)
        off = self.offsets(q).view(B, Q, self.h, self.lv, self.k, 3)
        attn = self.weights(q).view(B, Q, self.h, self.lv * self.k).softmax(-1).view(B, Q, self.h, self.lv, self.k)
        norm = shapes_xyz.flip(1).to(x.dtype)  # (Z, Y, X): offsets are in voxels of each level
        loc = ref_zyx[:, query_index, None, None, None, :] + off / norm[None, None, None, :, None, :]
        if self.core == "official":
            out = _official_core(value, shapes_xyz, loc, attn)
        else:
            out = deform_attn(value, shapes_xyz, level_starts(shapes_xyz), loc, attn, impl="gather")
        return self.out_proj(out)


def _official_core(value, shapes_xyz, loc, attn):
    """The official MSDA3D sampling, written from the reference's description (§5)."""
    B, S, H, Dh = value.shape
    _, Q, _, Lv, K, _ = loc.shape
    per_level = value.split([int(n) for n in shapes_xyz.prod(1)], dim=1)
    grids = 2 * loc - 1
    samples = []
    for lvl, (X, Y, Z) in enumerate(shapes_xyz.tolist()):
        v = per_level[lvl].flatten(2).transpose(1, 2).reshape(B * H, Dh, X, Y, Z)
        g = grids[:, :, :, lvl].transpose(1, 2).reshape(B * H, Q, K, 1, 3)
        s = F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False)
        samples.append(s.squeeze(-1))  # (B*H, Dh, Q, K)
    w = attn.transpose(1, 2).reshape(B * H, 1, Q, Lv * K)
    out = (torch.stack(samples, dim=3).flatten(-2) * w).sum(-1)  # (B*H, Dh, Q)
    return out.view(B, H * Dh, Q).transpose(1, 2)


def _setup(args):
    torch.manual_seed(0)
    X, Y, Z = args.grid
    shapes = torch.tensor([[X, Y, Z]] * 2)
    S = 2 * X * Y * Z
    x = torch.randn(1, S, args.dim, requires_grad=True)
    pos = torch.randn(1, S, args.dim)
    ix, iy, iz = torch.meshgrid(torch.arange(X), torch.arange(Y), torch.arange(Z), indexing="ij")
    ref = torch.stack([(iz + 0.5) / Z, (iy + 0.5) / Y, (ix + 0.5) / X], -1).reshape(-1, 3)
    ref = ref.repeat(2, 1)[None]
    n_q = S if args.full else min(S, args.queries)
    query_index = torch.randperm(S)[:n_q].sort().values
    return shapes, x, pos, ref, query_index


def _worker(args) -> dict:
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    layer = MSDA3DLayer(args.dim, args.heads, 2, args.points, args.impl)
    shapes, x, pos, ref, qi = _setup(args)

    def step():
        out = layer(x, pos, ref, shapes, qi)
        out.square().mean().backward()
        return out

    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    out = step()  # first step in a fresh process: its peak RSS growth is the working memory
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base
    times = []
    for _ in range(args.reps):
        layer.zero_grad(set_to_none=True)
        x.grad = None
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    return {
        "seconds": sorted(times)[len(times) // 2],
        "peak_mib": peak_kib / 1024,
        "checksum": float(out.detach().double().sum()),
        "queries": int(qi.numel()),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--grid", type=int, nargs=3, default=[200, 200, 2], help="X Y Z of each volume")
    p.add_argument("--dim", type=int, default=192)
    p.add_argument("--heads", type=int, default=8)
    p.add_argument("--points", type=int, default=4)
    p.add_argument("--queries", type=int, default=20000, help="queries sampled from the 2*X*Y*Z tokens")
    p.add_argument("--full", action="store_true", help="every token is a query (the real layer)")
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--threads", type=int, default=torch.get_num_threads())
    p.add_argument("--impl", choices=["official", "ours"], help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.impl:
        print(json.dumps(_worker(args)))
        return 0
    res = {}
    for impl in ("official", "ours"):
        cmd = [sys.executable, __file__, "--impl", impl] + sys.argv[1:]
        done = subprocess.run(cmd, check=True, capture_output=True, text=True)
        res[impl] = json.loads(done.stdout.strip().splitlines()[-1])
    o, f = res["official"], res["ours"]
    if abs(o["checksum"] - f["checksum"]) > 1e-3 * max(1.0, abs(o["checksum"])):
        print(f"outputs differ: official {o['checksum']} vs ours {f['checksum']}", file=sys.stderr)
        return 1
    print(f"grid: {'x'.join(map(str, args.grid))} x 2 levels, queries: {f['queries']}, threads: {args.threads}")
    print(f"official_seconds: {o['seconds']:.3f}")
    print(f"ours_seconds: {f['seconds']:.3f}")
    print(f"official_peak_mib: {o['peak_mib']:.1f}")
    print(f"ours_peak_mib: {f['peak_mib']:.1f}")
    print(f"speedup_vs_official: {o['seconds'] / f['seconds']:.2f}")
    print(f"memory_ratio_vs_official: {f['peak_mib'] / max(o['peak_mib'], 1e-6):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
