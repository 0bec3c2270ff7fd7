"""Masked Swin-T over visible tokens (75 % removed) vs a dense Swin-T on the full image, forward + backward.

Both run the same parameters. ``masked`` is ``MaskedSwin`` (ragged window op, visible tokens only);
``dense`` is a plain dense Swin-T written here (full 4x4 patch grid, standard window partition with
the same non-cyclic shift, padded keys masked, SDPA per window batch) — what a Swin-T costs without
GreenMIM-style masking. ``ragged_unmasked`` is ``MaskedSwin`` with nothing removed (the op's
overhead against dense at equal work).

Memory: each variant runs in a fresh subprocess; we report the growth of the process's peak resident
set size (``resource.getrusage(RUSAGE_SELF).ru_maxrss``) over the first forward+backward, measured
after the model and inputs are allocated (the step's working memory). On CUDA we report
``torch.cuda.max_memory_allocated`` growth instead.

    python benchmarks/swin.py                       # 2 x 256x704 images (short)
    python benchmarks/swin.py --images 6            # the issue's 6 x 256x704 (one sample's cameras)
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

from unim2ae.models.camera.config import CameraConfig
from unim2ae.models.camera.masking import random_grid_mask
from unim2ae.models.camera.swin import MaskedSwin, stage_window


def _dense_window_attention(attn, x, ws, shift, table_w):
    """x (N, h, w, C) → (N, h, w, C); windows after a non-cyclic shift (pad (ws − shift) % ws before)."""
    n, h, w, c = x.shape
    heads = attn.num_heads
    before = (ws - shift) % ws
    ph, pw = -(-(h + before) // ws) * ws, -(-(w + before) // ws) * ws
    pad = (0, 0, before, pw - w - before, before, ph - h - before)
    xp = F.pad(x, pad)
    valid = F.pad(torch.ones(1, h, w, 1, dtype=torch.bool, device=x.device), pad, value=False)
    nh, nw = ph // ws, pw // ws
    win = xp.view(n, nh, ws, nw, ws, c).permute(0, 1, 3, 2, 4, 5).reshape(n * nh * nw, ws * ws, c)
    key_ok = valid.view(1, nh, ws, nw, ws).permute(0, 1, 3, 2, 4).reshape(nh * nw, 1, 1, ws * ws)
    qkv = attn.qkv(win).view(win.shape[0], ws * ws, 3, heads, c // heads).permute(2, 0, 3, 1, 4)
    yy, xx = torch.meshgrid(torch.arange(ws, device=x.device), torch.arange(ws, device=x.device), indexing="ij")
    yy, xx = yy.flatten(), xx.flatten()
    index = (yy[:, None] - yy[None] + table_w - 1) * (2 * table_w - 1) + (xx[:, None] - xx[None] + table_w - 1)
    bias = attn.relative_position_bias_table[index].permute(2, 0, 1)  # (H, T, T)
    mask = bias[None].masked_fill(~key_ok, float("-inf")).to(x.dtype)  # (n_win, H, T, T)
    mask = mask.repeat(n, 1, 1, 1)
    out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2], attn_mask=mask)
    out = attn.proj(out.transpose(1, 2).reshape(-1, ws * ws, c))
    out = out.view(n, nh, nw, ws, ws, c).permute(0, 1, 3, 2, 4, 5).reshape(n, ph, pw, c)
    return out[:, before : before + h, before : before + w]


def dense_swin(model: MaskedSwin, imgs: torch.Tensor) -> torch.Tensor:
    """Dense Swin-T on the full image with ``model``'s parameters → (N, h·w, C) final tokens."""
    cfg = model.cfg
    pe = model.patch_embed
    x = pe.norm(F.conv2d(imgs, pe.proj.weight, pe.proj.bias, stride=cfg.patch_size).permute(0, 2, 3, 1))
    for stage in model.layers:
        h, w = x.shape[1:3]
        for j, block in enumerate(stage.blocks):
            ws, shift = stage_window((h, w), cfg.window_size, cfg.window_size // 2 if j % 2 else 0)
            x = x + _dense_window_attention(block.attn, block.norm1(x), ws, shift, cfg.window_size)
            x = x + block.mlp(block.norm2(x))
        if stage.downsample is not None:
            x = torch.cat([x[:, 0::2, 0::2], x[:, 1::2, 0::2], x[:, 0::2, 1::2], x[:, 1::2, 1::2]], dim=-1)
            x = stage.downsample.reduction(stage.downsample.norm(x))
    return model.norm(x).flatten(1, 2)


def _current_rss_kib() -> int:
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * resource.getpagesize() // 1024


def _run_variant(args) -> dict:
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device = torch.device(args.device)
    cfg = CameraConfig.tiny() if args.preset == "tiny" else CameraConfig.paper()
    model = MaskedSwin(cfg).to(device)
    imgs = torch.randn(args.images, 3, args.height, args.width, device=device)
    grid = model.grid_hw((args.height, args.width))
    mask = random_grid_mask(args.images, grid, args.mask_ratio, generator=torch.Generator().manual_seed(0)).to(device)

    def step():
        with autocast(device, args.amp):
            if args.variant == "masked":
                out = model(imgs, mask).tokens
            elif args.variant == "ragged_unmasked":
                out = model(imgs).tokens
            else:
                out = dense_swin(model, imgs)
        out.float().square().mean().backward()
        model.zero_grad(set_to_none=True)

    base = reset_peak(device) if is_cuda(device) else _current_rss_kib()
    sync(device)
    t0, c0 = time.perf_counter(), time.process_time()
    step()
    sync(device)
    first, first_cpu = time.perf_counter() - t0, time.process_time() - c0
    if is_cuda(device):
        peak = peak_mib(device, base)
    else:
        peak = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base) / 1024
    times, cpu = [], []
    for _ in range(args.repeats):
        sync(device)
        t0, c0 = time.perf_counter(), time.process_time()
        step()
        sync(device)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {"seconds": min(times or [first]), "cpu_seconds": min(cpu or [first_cpu]), "peak_mib": peak}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--images", type=int, default=2, help="N = B·Ncam images (6 = one sample)")
    p.add_argument("--height", type=int, default=256)
    p.add_argument("--width", type=int, default=704)
    p.add_argument("--mask-ratio", type=float, default=0.75)
    p.add_argument("--repeats", type=int, default=1, help="timed steps after the first (best is kept)")
    p.add_argument("--preset", choices=("paper", "tiny"), default="paper")
    add_device_args(p, default="cpu")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads per variant")
    p.add_argument("--variant", choices=("masked", "dense", "ragged_unmasked"), help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.variant:
        print(json.dumps(_run_variant(args)))
        return 0

    results = {}
    for variant in ("masked", "dense", "ragged_unmasked"):
        cmd = [sys.executable, __file__, "--variant", variant] + [
            f"--images={args.images}", f"--height={args.height}", f"--width={args.width}",
            f"--mask-ratio={args.mask_ratio}", f"--repeats={args.repeats}", f"--preset={args.preset}",
            f"--device={args.device}", f"--amp={args.amp}", f"--threads={args.threads}",
        ]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        results[variant] = json.loads(out.strip().splitlines()[-1])
    m, d, r = results["masked"], results["dense"], results["ragged_unmasked"]
    # on a shared CPU the process CPU time is the steadier clock; on CUDA only wall time means anything
    key = "seconds" if is_cuda(args.device) else "cpu_seconds"
    print(f"setup: {args.images} x 3x{args.height}x{args.width}, preset {args.preset}, mask {args.mask_ratio}, "
          f"device {args.device}, amp {args.amp}, threads {args.threads}, clock {key}, best of {max(args.repeats, 1)}")
    for name, res in (("masked", m), ("dense", d), ("ragged_unmasked", r)):
        print(f"{name}_fwd_bwd_s: {res[key]:.3f}")
        print(f"{name}_fwd_bwd_wall_s: {res['seconds']:.3f}")
    print(f"speedup_vs_dense: {d[key] / m[key]:.2f}")
    print(f"ragged_unmasked_over_dense_time: {r[key] / d[key]:.2f}")
    print(f"masked_peak_mib: {m['peak_mib']:.0f}")
    print(f"dense_peak_mib: {d['peak_mib']:.0f}")
    print(f"ragged_unmasked_peak_mib: {r['peak_mib']:.0f}")
    print(f"memory_ratio_dense_over_masked: {d['peak_mib'] / max(m['peak_mib'], 1e-9):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
