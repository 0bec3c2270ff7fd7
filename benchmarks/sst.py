"""SST encoder (8 blocks over the visible voxels) + decoder (6 blocks over all decoder voxels),
forward + backward, at the paper's widths (d 128, 8 heads, FFN 256, 16 x 16 x 1 windows).

Voxels are synthetic cells of the paper grid (denser near the sensor), masked 70% (Bernoulli) with
10% fake voxels, exactly as the branch does. Peak memory: ``torch.cuda.max_memory_allocated`` on
GPU; on CPU the growth of the process's peak RSS over the steps (after model and inputs exist).
The same model with the per-window-loop attention core is timed once for ``speedup_vs_loop``.

    python benchmarks/sst.py                      # 8 000 voxels (short default)
    python benchmarks/sst.py --voxels 30000 --no-loop   # the paper's ~30 000 voxels per sample
    python benchmarks/sst.py --voxels 30000 --batch 2 --device cuda
"""

from __future__ import annotations

import argparse
import resource
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from timing import add_device_args, autocast, best_time, is_cuda, peak_mib, reset_peak, timed  # noqa: E402
from window_attention import synthetic_voxels  # noqa: E402

import unim2ae.models.lidar.sst as sst_module  # noqa: E402
from unim2ae.models.lidar.config import LidarConfig  # noqa: E402
from unim2ae.models.lidar.masking import build_masking  # noqa: E402
from unim2ae.models.lidar.sst import SSTDecoder, SSTEncoder  # noqa: E402
from unim2ae.ops.window_attention import window_attention, window_attention_reference  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--voxels", type=int, default=8000, help="occupied voxels per sample")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--no-loop", action="store_true", help="skip the per-window-loop reference run")
    add_device_args(ap)
    args = ap.parse_args()

    cfg = LidarConfig.paper()
    dev = args.device
    enc, dec = SSTEncoder(cfg).to(dev), SSTDecoder(cfg).to(dev)
    coords = synthetic_voxels(args.voxels, cfg.grid.grid_size, args.batch).to(dev)
    masking = build_masking(
        coords, cfg.grid, args.batch, cfg.mask_ratio, cfg.fake_ratio, generator=torch.Generator().manual_seed(0)
    )
    vis = masking.visible_index
    feats = torch.randn(coords.shape[0], cfg.d_model, device=dev)

    def step() -> None:
        with autocast(dev, args.amp):
            tokens = enc(feats[vis], masking.coords_bzyx[vis])
            out = dec(tokens, masking)
        out.float().pow(2).mean().backward()


    base = reset_peak(dev)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    step()  # warm-up (counted in the peak)
    best = best_time(step, args.repeats, dev)
    if is_cuda(dev):
        peak_mb = peak_mib(dev, base)
    else:
        peak_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024
    loop = None
    if not args.no_loop:
        sst_module.window_attention = window_attention_reference  # same model, per-window loop core
        try:
            loop = best_time(step, 1, dev)
        finally:
            sst_module.window_attention = window_attention
    _, layout_s = timed(lambda: (enc.layouts(masking.coords_bzyx[vis]), dec.layouts(masking.coords_bzyx)), dev)
    print(
        f"device: {dev}; amp {args.amp}; batch {args.batch}; voxels {coords.shape[0]}; visible {len(vis)}; "
        f"decoder {masking.coords_bzyx.shape[0]}"
    )
    print(f"window_layouts_ms: {layout_s * 1e3:.1f}")
    print(f"fwd_bwd_s: {best:.3f}")
    print(f"peak_memory_mb: {peak_mb:.0f}")
    if loop is not None:
        print(f"loop_fwd_bwd_s: {loop:.3f}")
        print(f"speedup_vs_loop: {loop / best:.2f}")


if __name__ == "__main__":
    main()
