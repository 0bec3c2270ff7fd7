"""One full UniM2AE pre-training step (forward, backward, AdamW) on this machine, per component.

Per forward stage (the model's own named steps, in the order of ``UniM2AE.forward``): seconds,
FLOPs (``torch.utils.flop_counter.FlopCounterMode``) and achieved FLOP/s; then backward and the
optimizer step as a whole. Timings and FLOP counts come from two separate passes on the same batch
and masks (counting slows every op). Peak memory of the step = growth of the process's peak resident
set size (``ru_maxrss``) over the timed step, after the model, optimizer state and batch exist; per
stage = the highest resident set size seen during the stage (``/proc/self/statm`` sampled every
2 ms by a thread) minus the one at its start, i.e. what the stage needs on top of what is held (memory the
allocator freed earlier and hands out again does not show, so later stages read low).
FlopCounterMode has no formula for ``embedding_bag`` / ``grid_sample`` / ``index_add``, so the
deformable-attention sampling, scatters and gathers are not in the FLOP column (matmuls and convs are).

The reference in the same run is the whole step: the stage times must add up to it.

    python benchmarks/pretrain_step.py                    # paper preset, batch 1, the real frame
    python benchmarks/pretrain_step.py --preset tiny      # seconds instead of minutes
"""

from __future__ import annotations

import argparse
import contextlib
import os
import resource
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from unim2ae.data import DataConfig, NuScenesIndex, PretrainDataset, collate
from unim2ae.losses import weighted_sum
from unim2ae.models.lidar.losses import lidar_losses
from unim2ae.models.unim2ae import UniM2AE, Volumes
from unim2ae.presets import preset

DEFAULT_ROOT = Path(__file__).resolve().parents[2] / "shared" / "data" / "nuscenes-real-frame"


class RssPeak:
    """Resident set size (bytes) sampled by a background thread; ``mark()`` starts a new window."""

    def __init__(self, interval_s: float = 0.002) -> None:
        self.page = os.sysconf("SC_PAGE_SIZE")
        self.interval_s = interval_s
        self.peak = self.start = self.now()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, daemon=True)
        self._thread.start()

    def now(self) -> int:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * self.page

    def _poll(self) -> None:
        while not self._stop.wait(self.interval_s):
            self.peak = max(self.peak, self.now())

    def mark(self) -> None:
        self.start = self.peak = self.now()

    def growth_mib(self) -> float:
        return (max(self.peak, self.now()) - self.start) / 2**20

    def close(self) -> None:
        self._stop.set()
        self._thread.join()


def load_batch(root: Path, name: str, grid, cache: Path):
    index = NuScenesIndex.build(root, "v1.0-mini", cache_dir=cache)
    dcfg = DataConfig.paper()
    if name == "tiny":
        dcfg = replace(dcfg, image_size=(64, 192), resize_lim=(0.12, 0.125))
    return collate([PretrainDataset(index, dcfg, grid, train=True, seed=0)[0]])


def step(model: UniM2AE, opt, batch, seed: int, measure) -> None:
    """The model's forward, one named stage at a time (same calls as ``UniM2AE.forward``)."""
    gen = torch.Generator().manual_seed(seed)
    with measure("lidar_encode_decode"):  # voxelize, VFE, mask, SST encoder + decoder
        lidar = model.encode_lidar(batch, gen)
    with measure("camera_encoder"):  # mask, masked Swin, full grid
        camera = model.encode_camera(batch, gen)
    with measure("lidar_to_volume"):
        vol_l = model.lidar_to_volume(lidar.feats, lidar.coords_bzyx, batch.batch_size)
    with measure("camera_to_volume"):
        vol_c = model.camera_to_volume(camera.grid, batch.lidar2img, batch.image_size)
    with measure("mmim"):
        vols = model.interact(Volumes(lidar=vol_l, camera=vol_c))
    with measure("lidar_heads_loss"):
        pred = model.lidar_heads(model.volume_to_lidar_tokens(vols.lidar, lidar))
        terms = lidar_losses(pred, lidar.targets, lidar.fake, lidar.masked)
    with measure("volume_to_image"):
        tokens = model.volume_to_camera_tokens(vols.camera, batch, camera)
    with measure("camera_decoder_loss"):
        terms["camera_pixel"] = model.camera_loss(model.camera_decoder(tokens), camera)
        loss = weighted_sum(terms, model.loss_weights)
    with measure("backward"):
        opt.zero_grad(set_to_none=True)
        loss.backward()
    with measure("optimizer"):
        opt.step()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="paper", choices=["paper", "tiny"])
    p.add_argument("--dataroot", type=Path, default=Path(os.environ.get("UNIM2AE_REAL_FRAME", DEFAULT_ROOT)))
    p.add_argument("--threads", type=int, default=torch.get_num_threads())
    p.add_argument("--no-flops", action="store_true", help="skip the FLOP-counting pass")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = preset(args.preset)
    if cfg.modalities != "both":
        raise SystemExit("pretrain_step: the benchmark runs both modalities")
    batch = load_batch(args.dataroot, args.preset, cfg.lidar.grid, Path("/tmp") / f"unim2ae_bench_{os.getuid()}")
    model = UniM2AE(cfg).train()
    opt = torch.optim.AdamW(model.parameters(), lr=2.5e-4, betas=(0.95, 0.99), weight_decay=1e-3)
    for p_ in model.parameters():  # optimizer state exists before the measured step
        opt.state[p_]["step"] = torch.tensor(0.0)
        opt.state[p_]["exp_avg"] = torch.zeros_like(p_)
        opt.state[p_]["exp_avg_sq"] = torch.zeros_like(p_)

    seconds: dict[str, float] = {}
    stage_mib: dict[str, float] = {}
    rss = RssPeak() if os.path.exists("/proc/self/statm") else None

    @contextlib.contextmanager
    def timed(name):
        if rss is not None:
            rss.mark()
        t0 = time.perf_counter()
        yield
        seconds[name] = time.perf_counter() - t0
        if rss is not None:
            stage_mib[name] = rss.growth_mib()

    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    step(model, opt, batch, 0, timed)
    total = time.perf_counter() - t0
    peak_mib = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base) / 1024
    if rss is not None:
        rss.close()

    flops: dict[str, int] = {}
    if not args.no_flops:
        @contextlib.contextmanager
        def counted(name):
            with FlopCounterMode(display=False) as fc:
                yield
            flops[name] = fc.get_total_flops()

        step(model, opt, batch, 0, counted)

    n_pts, n_img = batch.points.shape[0], batch.images.shape[0] * batch.images.shape[1]
    print(f"preset: {args.preset}, batch 1, {n_pts} points, {n_img} images {tuple(batch.images.shape[-2:])}, "
          f"threads {args.threads}, params {sum(p_.numel() for p_ in model.parameters()) / 1e6:.2f}M")
    for name, s in seconds.items():
        print(f"{name}_seconds: {s:.3f}")
        if name in stage_mib:
            print(f"{name}_peak_growth_mib: {stage_mib[name]:.0f}")
        if name in flops:
            print(f"{name}_gflop: {flops[name] / 1e9:.2f}")
            print(f"{name}_gflop_per_s: {flops[name] / max(s, 1e-9) / 1e9:.2f}")
    print(f"stage_sum_seconds: {sum(seconds.values()):.3f}")
    print(f"step_seconds: {total:.3f}")
    print(f"peak_memory_mib: {peak_mib:.0f}")
    if flops:
        tot = sum(flops.values())
        print(f"step_gflop: {tot / 1e9:.2f}")
        print(f"step_gflop_per_s: {tot / total / 1e9:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
