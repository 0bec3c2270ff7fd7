"""BEV pooling: the index_add fast path and the fused lift-splat vs the per-camera dense reference and a per-point
loop, with peak memory.

Reduced size (default): B 1, 6 cameras, D 30 depth bins (1-60 m by 2 m), an 8 x 22 feature map (a quarter of the
official 32 x 88 per axis), C 80, a 90 x 90 x 1 grid (+-54 m by 1.2 m): the dense reference multiplies a
(5 280 x 8 100) one-hot per camera, which bounds the size. The frustum comes from a ring of six synthetic
cameras, so the point -> cell pattern (most points in range, clustered near the cameras) is realistic.
``--paper`` adds the official size (D 118, 32 x 88, C 80, 720 x 720 x 1): fused lift-splat vs pooling the
materialised ``[B, N, D, fH, fW, C]`` product (no dense reference there: it would need 10^11 floats).

Peak memory: CUDA ``max_memory_allocated``; CPU the process high-water mark (VmHWM, reset between methods
through ``/proc/self/clear_refs``) above the RSS before the call.

    python benchmarks/bev_pool.py                 # CPU, one thread
    python benchmarks/bev_pool.py --paper --device cuda --repeats 10
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import torch
from timing import add_device_args, best_time, is_cuda, peak_mib, reset_peak, sync

from unim2ae.downstream.camera.bev_pool import DROPPED, bev_pool_fast, bev_pool_reference, frustum_cells, lift_splat
from unim2ae.downstream.camera.frustum import frustum, frustum_to_lidar, num_depth_bins
from unim2ae.geometry.voxel_grid import VoxelGrid


def ring_lidar2img(num_cameras: int, image_hw: tuple[int, int]) -> torch.Tensor:
    """``(1, N, 4, 4)``: pinhole cameras 1.5 m up, looking outwards at evenly spaced yaws (focal = W / 2)."""
    H, W = image_hw
    K = torch.tensor([[W / 2, 0, W / 2, 0], [0, W / 2, H / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    out = torch.zeros(1, num_cameras, 4, 4)
    for n in range(num_cameras):
        c, s = math.cos(2 * math.pi * n / num_cameras), math.sin(2 * math.pi * n / num_cameras)
        out[0, n] = K @ torch.tensor([[s, -c, 0, 0], [0, 0, -1, 1.5], [c, s, 0, 0], [0, 0, 0, 1.0]])
    return out


def case(dbound: tuple[float, float, float], feat_hw: tuple[int, int], C: int, grid: VoxelGrid, device: str,
         seed: int = 0):
    """Cells ``(1, 6, D, fH, fW)``, a depth distribution ``(1, 6, D, fH, fW)``, context ``(1, 6, fH, fW, C)``."""
    g = torch.Generator().manual_seed(seed)
    fh, fw = feat_hw
    image_hw = (fh * 8, fw * 8)
    D = num_depth_bins(dbound)
    cells = frustum_cells(frustum_to_lidar(frustum(image_hw, feat_hw, dbound), ring_lidar2img(6, image_hw)), grid)
    depth = torch.rand(1, 6, D, fh, fw, generator=g).softmax(2)
    ctx = torch.randn(1, 6, fh, fw, C, generator=g)
    return cells.to(device), depth.to(device), ctx.to(device)


def per_point_loop(feats: torch.Tensor, cells: torch.Tensor, grid: VoxelGrid, limit: int) -> float:
    """Seconds per point of a Python loop adding one point at a time (timed on the first ``limit`` points)."""
    import time

    C = feats.shape[-1]
    out = torch.zeros(grid.num_cells, C, device=feats.device)
    f, c = feats.reshape(-1, C)[:limit], cells.reshape(-1)[:limit].tolist()
    sync(feats.device)
    t = time.perf_counter()
    for p, cell in enumerate(c):
        if cell != DROPPED:
            out[cell] += f[p]
    sync(feats.device)
    return (time.perf_counter() - t) / len(c)


def _rss_mb(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def peak_mb(fn, device: str) -> float:
    """Peak memory of one call above what was held before it (MB)."""
    if is_cuda(device):
        base = reset_peak(device)
        fn()
        return peak_mib(device, base)
    try:
        Path("/proc/self/clear_refs").write_text("5")  # reset VmHWM to the current RSS
    except OSError:
        return float("nan")
    base = _rss_mb("VmRSS")
    fn()
    return _rss_mb("VmHWM") - base


def run(name: str, fn, args) -> tuple[float, float]:
    fn()  # warm-up
    t = best_time(fn, args.repeats, args.device)
    m = peak_mb(fn, args.device)
    print(f"{name}_ms: {t * 1e3:.2f}")
    print(f"{name}_peak_mb: {m:.1f}")
    return t, m


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_device_args(p, default="cpu")  # --amp: pooling accumulates in fp32 (accepted for uniformity)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--loop-points", type=int, default=20000, help="points timed in the per-point loop")
    p.add_argument("--paper", action="store_true", help="also the official size (fused vs materialised)")
    p.add_argument("--threads", type=int, default=1,
                   help="CPU intra-op threads (1: on a shared machine more threads spin and time 20x worse)")
    args = p.parse_args()
    dev = args.device
    torch.set_num_threads(args.threads)
    print(f"device: {dev}; threads {torch.get_num_threads()}")

    grid = VoxelGrid((-54.0, -54.0, -10.0, 54.0, 54.0, 10.0), (1.2, 1.2, 20.0))
    dbound, hw, C = (1.0, 61.0, 2.0), (8, 22), 80
    D = num_depth_bins(dbound)
    cells, depth, ctx = case(dbound, hw, C, grid, dev)
    feats = depth[..., None] * ctx[:, :, None]
    kept = float((cells != DROPPED).float().mean())
    print(f"reduced: B 1, N 6, D {D}, fHxfW {hw[0]}x{hw[1]}, C {C}, grid {grid.grid_size}; "
          f"points {cells.numel()}, in range {kept:.1%}")
    with torch.no_grad():
        ref_t, _ = run("reference_dense_per_camera", lambda: bev_pool_reference(feats, cells, grid), args)
        fast_t, _ = run("fast_index_add", lambda: bev_pool_fast(feats, cells, grid), args)
        fused_t, _ = run("fused_lift_splat", lambda: lift_splat(depth, ctx, cells, grid), args)
        err = float((bev_pool_fast(feats, cells, grid) - bev_pool_reference(feats, cells, grid)).abs().max())
    loop_t = per_point_loop(feats, cells, grid, args.loop_points) * cells.numel()
    print(f"per_point_loop_ms (extrapolated from {args.loop_points} points): {loop_t * 1e3:.0f}")
    print(f"max_abs_diff_fast_vs_reference: {err:.2e}")
    print(f"speedup_vs_reference: {ref_t / fast_t:.1f}")
    print(f"speedup_vs_per_point_loop: {loop_t / fast_t:.0f}")
    print(f"fused_vs_fast_time_ratio: {fused_t / fast_t:.2f}")

    d_req, c_req = depth.clone().requires_grad_(True), ctx.clone().requires_grad_(True)
    run("fused_lift_splat_fwd_bwd", lambda: lift_splat(d_req, c_req, cells, grid).sum().backward(), args)

    if args.paper:
        grid = VoxelGrid((-54.0, -54.0, -10.0, 54.0, 54.0, 10.0), (0.15, 0.15, 20.0))
        cells, depth, ctx = case((1.0, 60.0, 0.5), (32, 88), 80, grid, dev)
        print(f"paper: B 1, N 6, D 118, fHxfW 32x88, C 80, grid {grid.grid_size}; outer product "
              f"{6 * 118 * 32 * 88 * 80 * 4 / 2**20:.0f} MB")
        with torch.no_grad():
            run("paper_materialised_then_fast", lambda: bev_pool_fast(depth[..., None] * ctx[:, :, None], cells, grid),
                args)
            run("paper_fused_lift_splat", lambda: lift_splat(depth, ctx, cells, grid), args)
        d_req, c_req = depth.clone().requires_grad_(True), ctx.clone().requires_grad_(True)
        run("paper_fused_lift_splat_fwd_bwd", lambda: lift_splat(d_req, c_req, cells, grid).sum().backward(), args)


if __name__ == "__main__":
    main()
