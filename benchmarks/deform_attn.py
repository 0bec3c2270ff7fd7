"""One MMIM deformable self-attention layer (2 levels = LiDAR and camera volumes), forward + backward.

Compares our ``deform_attn`` gather fast path against a port of the official MSDA3D algorithm
(reference §5: value_proj, one 5-D ``F.grid_sample`` per level on ``[B*H, Dh, X, Y, Z]`` with
``(z, y, x)`` grids, stacked samples times attention weights, output_proj). Both layers share the
same projections and inputs; only the sampling core differs.

Memory: each implementation runs in a fresh subprocess; on the CPU we report the growth of the process's
peak resident set size (``resource.getrusage(RUSAGE_SELF).ru_maxrss``) over one forward+backward, measured
after the inputs and parameters are allocated (so it is the step's working memory, not the model); on CUDA
``torch.cuda.max_memory_allocated(device)`` above what was allocated before the step.

``--impl gather`` (default) times the eager gather path, ``--impl compiled`` the ``torch.compile`` one
(its first step, the compile, is printed as ``ours_warmup_s``; the timed steps come after it).

    python benchmarks/deform_attn.py                 # 200x200x2 volumes, 20 000 queries (short)
    python benchmarks/deform_attn.py --full          # all 2*80 000 queries (the real MMIM layer)
    python benchmarks/deform_attn.py --full --impl compiled --device cuda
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
from timing import add_device_args, autocast, is_cuda, peak_mib, reset_peak, sync
from torch import nn

from unim2ae.ops.deform_attn import deform_attn, level_starts


class MSDA3DLayer(nn.Module):
    """Projections of an MSDA3D layer; ``core`` = ``"official"`` (grid_sample per level) or ``"ours"``."""

    def __init__(self, dim: int, heads: int, levels: int, points: int, core: str, ours: str = "gather"):
        super().__init__()
        self.h, self.lv, self.k, self.core, self.ours = heads, levels, points, core, ours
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
        norm = shapes_xyz.flip(1).to(x.device, x.dtype)  # (Z, Y, X): offsets are in voxels of each level
        loc = ref_zyx[:, query_index, None, None, None, :] + off / norm[None, None, None, :, None, :]
        if self.core == "official":
            out = _official_core(value, shapes_xyz, loc, attn)
        else:
            out = deform_attn(value, shapes_xyz, level_starts(shapes_xyz), loc, attn, impl=self.ours)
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
    shapes = torch.tensor([[X, Y, Z]] * 2)  # static level sizes stay on the host
    S = 2 * X * Y * Z
    dev = torch.device(args.device)
    x = torch.randn(1, S, args.dim).to(dev).requires_grad_(True)
    pos = torch.randn(1, S, args.dim).to(dev)
    ix, iy, iz = torch.meshgrid(torch.arange(X), torch.arange(Y), torch.arange(Z), indexing="ij")
    ref = torch.stack([(iz + 0.5) / Z, (iy + 0.5) / Y, (ix + 0.5) / X], -1).reshape(-1, 3)
    ref = ref.repeat(2, 1)[None].to(dev)
    n_q = S if args.full else min(S, args.queries)
    query_index = torch.randperm(S)[:n_q].sort().values.to(dev)
    return shapes, x, pos, ref, query_index


def _worker(args) -> dict:
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    dev = torch.device(args.device)
    layer = MSDA3DLayer(args.dim, args.heads, 2, args.points, args.worker, args.impl).to(dev)
    shapes, x, pos, ref, qi = _setup(args)

    def step():
        with autocast(dev, args.amp):
            out = layer(x, pos, ref, shapes, qi)
        out.float().square().mean().backward()
        return out

    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    cuda_base = reset_peak(dev)
    sync(dev)
    t0 = time.perf_counter()
    out = step()  # first step in a fresh process: its peak growth is the working memory (and any compile)
    sync(dev)
    warmup = time.perf_counter() - t0
    rss_growth = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base) / 1024
    peak = peak_mib(dev, cuda_base) if is_cuda(dev) else rss_growth
    times = []
    for _ in range(args.reps):
        layer.zero_grad(set_to_none=True)
        x.grad = None
        sync(dev)
        t0 = time.perf_counter()
        step()
        sync(dev)
        times.append(time.perf_counter() - t0)
    return {
        "seconds": sorted(times)[len(times) // 2],
        "warmup_seconds": warmup,
        "peak_mib": peak,
        "grad_checksum": float(x.grad.double().abs().sum()),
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
    p.add_argument("--impl", choices=["gather", "compiled", "fused"], default="gather", help="our sampling core")
    add_device_args(p)
    p.add_argument("--worker", choices=["official", "ours"], help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        print(json.dumps(_worker(args)))
        return 0
    res = {}
    for impl in ("official", "ours"):
        cmd = [sys.executable, __file__, "--worker", impl] + sys.argv[1:]
        done = subprocess.run(cmd, check=True, capture_output=True, text=True)
        res[impl] = json.loads(done.stdout.strip().splitlines()[-1])
    o, f = res["official"], res["ours"]
    if abs(o["checksum"] - f["checksum"]) > 1e-3 * max(1.0, abs(o["checksum"])):
        print(f"outputs differ: official {o['checksum']} vs ours {f['checksum']}", file=sys.stderr)
        return 1
    if abs(o["grad_checksum"] - f["grad_checksum"]) > 1e-3 * max(1.0, abs(o["grad_checksum"])):
        print(f"input gradients differ: official {o['grad_checksum']} vs ours {f['grad_checksum']}", file=sys.stderr)
        return 1
    print(f"grid: {'x'.join(map(str, args.grid))} x 2 levels, queries: {f['queries']}, threads: {args.threads}, "
          f"device: {args.device}, amp: {args.amp}, ours: {args.impl}")
    print(f"official_warmup_s: {o['warmup_seconds']:.3f}")
    print(f"ours_warmup_s: {f['warmup_seconds']:.3f}")
    print(f"official_seconds: {o['seconds']:.3f}")
    print(f"ours_seconds: {f['seconds']:.3f}")
    print(f"official_peak_mib: {o['peak_mib']:.1f}")
    print(f"ours_peak_mib: {f['peak_mib']:.1f}")
    print(f"speedup_vs_official: {o['seconds'] / f['seconds']:.2f}")
    print(f"memory_ratio_vs_official: {f['peak_mib'] / max(o['peak_mib'], 1e-6):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
