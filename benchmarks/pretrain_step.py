"""One full UniM2AE pre-training step (forward, backward, AdamW) on this machine, per component, with
our ops and with the official algorithms (``benchmarks/official_ops.py``) in the same run.

Per stage (the model's own named steps, in the order of ``UniM2AE.forward``): forward seconds, then
the backward of each stage (stage outputs are cut into fresh leaves, so each stage's backward is one
timed ``backward`` call with the gradient its consumers left: the same gradients as one backward),
then the optimizer step. FLOPs (``torch.utils.flop_counter.FlopCounterMode``) come from a second,
separate pass (counting slows every op). Peak memory of the step = growth of the process's peak
resident set size (``ru_maxrss``) over the timed step, after the model, optimizer state and batch
exist; per stage = the highest resident set size seen during the stage (``/proc/self/statm``
sampled every 2 ms by a thread) minus the one at its start (memory the allocator freed earlier and
hands out again does not show, so later stages read low). FlopCounterMode has no formula for
``embedding_bag`` / ``grid_sample`` / ``index_add``, so the sampling, scatters and gathers are not in
the FLOP column (matmuls and convs are).

``--ops both`` (default) runs ours and the official algorithms each in a fresh process on the same
batch, weights and masks, checks that every loss term agrees (``--rtol``), prints both breakdowns
(``ours_*`` / ``official_*``), per-stage speedups, ``memory_ratio_vs_official_ops`` and last
``speedup_vs_official_ops``. ``--ops ours|official`` runs one variant here. ``--device`` / ``--amp``
(``benchmarks/timing.py``): the step on that device (every stage synchronised; on CUDA the peak is the
allocator's, ``max_memory_allocated`` above what is held before the step), the forward stages under
autocast (no GradScaler: fp16 times the same work, its gradients are not scaled).

    python benchmarks/pretrain_step.py --threads 2 --no-flops     # paper preset, batch 1, real frame
    python benchmarks/pretrain_step.py --preset tiny --no-flops   # seconds instead of minutes
    python benchmarks/pretrain_step.py --preset tiny --ops ours   # one variant, with FLOPs
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import subprocess
import sys
import tempfile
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

sys.path.insert(0, str(Path(__file__).resolve().parent))
from official_ops import official_ops  # noqa: E402  (sibling benchmark modules)
from timing import add_device_args, autocast, is_cuda, peak_mib, reset_peak, sync  # noqa: E402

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


def step(model: UniM2AE, opt, batch, seed: int, measure, amp=contextlib.nullcontext) -> dict[str, float]:
    """The model's forward, one named stage at a time (same calls as ``UniM2AE.forward``), then the
    backward stage by stage in reverse.

    Stage outputs are detached into fresh leaves at every boundary, so each stage's backward is one
    ``backward`` call fed with the gradient its consumers left on those leaves: the same gradients as
    one ``loss.backward()`` (chain rule, split at the boundaries), each stage timed on its own.
    ``amp``: an autocast context factory around every forward stage (the backward runs outside it).
    Returns the unweighted loss terms and the total as floats."""
    gen = torch.Generator().manual_seed(seed)

    def cut(t: torch.Tensor) -> torch.Tensor:
        return t.detach().requires_grad_(t.requires_grad)

    with measure("lidar_encode_decode"), amp():  # voxelize, VFE, mask, SST encoder + decoder
        lidar = model.encode_lidar(batch, gen)
    with measure("camera_encoder"), amp():  # mask, masked Swin, full grid
        camera = model.encode_camera(batch, gen)
    lidar_in = replace(lidar, feats=cut(lidar.feats))
    grid_a, grid_b = cut(camera.grid), cut(camera.grid)  # camera grid: read by camera->volume and volume->image
    with measure("lidar_to_volume"), amp():
        vol_l = model.lidar_to_volume(lidar_in.feats, lidar.coords_bzyx, batch.batch_size)
    with measure("camera_to_volume"), amp():
        vol_c = model.camera_to_volume(grid_a, batch.lidar2img, batch.image_size)
    vol_l_in, vol_c_in = cut(vol_l), cut(vol_c)
    with measure("mmim"), amp():
        vols = model.interact(Volumes(lidar=vol_l_in, camera=vol_c_in))
    fused_l, fused_c = cut(vols.lidar), cut(vols.camera)
    with measure("lidar_heads_loss"), amp():
        pred = model.lidar_heads(model.volume_to_lidar_tokens(fused_l, lidar))
        terms = lidar_losses(pred, lidar.targets, lidar.fake, lidar.masked)
        lidar_loss = weighted_sum(terms, {k: model.loss_weights[k] for k in terms})
    with measure("volume_to_image"), amp():
        tokens = model.volume_to_camera_tokens(fused_c, batch, replace(camera, grid=grid_b))
    tokens_in = cut(tokens)
    with measure("camera_decoder_loss"), amp():
        terms["camera_pixel"] = model.camera_loss(model.camera_decoder(tokens_in), camera)
        camera_loss = model.loss_weights["camera_pixel"] * terms["camera_pixel"]
    values = {k: float(v.detach()) for k, v in terms.items()}
    values["loss"] = float(weighted_sum(terms, model.loss_weights).detach())

    opt.zero_grad(set_to_none=True)
    with measure("camera_decoder_loss_backward"):
        camera_loss.backward()
    with measure("volume_to_image_backward"):
        tokens.backward(tokens_in.grad)
    with measure("lidar_heads_loss_backward"):
        lidar_loss.backward()
    with measure("mmim_backward"):
        torch.autograd.backward([vols.lidar, vols.camera], [fused_l.grad, fused_c.grad])
    with measure("camera_to_volume_backward"):
        vol_c.backward(vol_c_in.grad)
    with measure("lidar_to_volume_backward"):
        vol_l.backward(vol_l_in.grad)
    with measure("camera_encoder_backward"):
        camera.grid.backward(grid_a.grad + grid_b.grad)
    with measure("lidar_encode_decode_backward"):
        lidar.feats.backward(lidar_in.feats.grad)
    with measure("optimizer"):
        opt.step()
    return values


def run_one(args) -> dict:
    """One step in this process with ``args.ops``; returns seconds, stage memory, FLOPs, peak and losses."""
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = preset(args.preset)
    if cfg.modalities != "both":
        raise SystemExit("pretrain_step: the benchmark runs both modalities")
    device = torch.device(args.device)
    batch = load_batch(args.dataroot, args.preset, cfg.lidar.grid, Path("/tmp") / f"unim2ae_bench_{os.getuid()}")
    batch = batch.to(device)
    model = UniM2AE(cfg).train().to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=2.5e-4, betas=(0.95, 0.99), weight_decay=1e-3)
    for p_ in model.parameters():  # optimizer state exists before the measured step
        opt.state[p_]["step"] = torch.tensor(0.0)
        opt.state[p_]["exp_avg"] = torch.zeros_like(p_)
        opt.state[p_]["exp_avg_sq"] = torch.zeros_like(p_)
    ops = official_ops() if args.ops == "official" else contextlib.nullcontext()

    def amp():
        return autocast(device, args.amp)

    seconds: dict[str, float] = {}  # filled by timed(), the latest step
    stage_mib: dict[str, float] = {}
    rss = RssPeak() if os.path.exists("/proc/self/statm") and not is_cuda(device) else None

    @contextlib.contextmanager
    def timed(name):
        if rss is not None:
            rss.mark()
        sync(device)
        t0 = time.perf_counter()
        yield
        sync(device)
        seconds[name] = time.perf_counter() - t0
        if rss is not None:
            stage_mib[name] = rss.growth_mib()

    with ops:
        if args.warmup:  # untimed step first (allocator, caches); the timed step then reuses its memory
            step(model, opt, batch, 0, lambda name: contextlib.nullcontext(), amp)
        base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        cuda_base = reset_peak(device)
        best, losses = None, None
        for _ in range(max(1, args.repeats)):  # the fastest of the repeats (a shared CPU stalls at random)
            seconds.clear()
            stage_mib.clear()
            t0 = time.perf_counter()
            got = step(model, opt, batch, 0, timed, amp)
            total = time.perf_counter() - t0
            losses = losses or got  # the first step's losses: the parity check compares the same weights
            if best is None or total < best[0]:
                best = (total, dict(seconds), dict(stage_mib))
        total, seconds, stage_mib = best
        peak = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base) / 1024
        if is_cuda(device):  # the device's allocator peak above what the model, state and batch hold
            peak = peak_mib(device, cuda_base)
        if rss is not None:
            rss.close()

        flops: dict[str, int] = {}
        if not args.no_flops:
            @contextlib.contextmanager
            def counted(name):
                with FlopCounterMode(display=False) as fc:
                    yield
                flops[name] = fc.get_total_flops()

            step(model, opt, batch, 0, counted, amp)
    return {
        "seconds": seconds, "stage_mib": stage_mib, "flops": flops, "step_seconds": total, "peak_mib": peak,
        "losses": losses, "points": int(batch.points.shape[0]),
        "images": f"{batch.images.shape[0] * batch.images.shape[1]} images {tuple(batch.images.shape[-2:])}",
        "params_m": sum(p_.numel() for p_ in model.parameters()) / 1e6,
    }


def report(r: dict, prefix: str = "") -> None:
    """``name: value`` lines of one run: forward and backward per component, then the step."""
    seconds, flops = r["seconds"], r["flops"]
    for name, s in seconds.items():
        print(f"{prefix}{name}_seconds: {s:.3f}")
        if name in r["stage_mib"]:
            print(f"{prefix}{name}_peak_growth_mib: {r['stage_mib'][name]:.0f}")
        if name in flops:
            print(f"{prefix}{name}_gflop: {flops[name] / 1e9:.2f}")
            print(f"{prefix}{name}_gflop_per_s: {flops[name] / max(s, 1e-9) / 1e9:.2f}")
    fwd = sum(s for n, s in seconds.items() if not n.endswith("_backward") and n != "optimizer")
    bwd = sum(s for n, s in seconds.items() if n.endswith("_backward"))
    print(f"{prefix}forward_seconds: {fwd:.3f}")
    print(f"{prefix}backward_seconds: {bwd:.3f}")
    print(f"{prefix}stage_sum_seconds: {sum(seconds.values()):.3f}")
    print(f"{prefix}step_seconds: {r['step_seconds']:.3f}")
    print(f"{prefix}peak_memory_mib: {r['peak_mib']:.0f}")
    print(f"{prefix}loss: {r['losses']['loss']:.6f}")
    if flops:
        tot = sum(flops.values())
        print(f"{prefix}step_gflop: {tot / 1e9:.2f}")
        print(f"{prefix}step_gflop_per_s: {tot / r['step_seconds'] / 1e9:.2f}")


def child(args, ops: str) -> dict:
    """Run one variant in a fresh process (its own peak RSS, nothing shared with the other)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "r.json"
        cmd = [sys.executable, __file__, "--ops", ops, "--preset", args.preset, "--dataroot", str(args.dataroot),
               "--threads", str(args.threads), "--device", args.device, "--amp", args.amp, "--json", str(out)]
        cmd += ["--no-flops"] if args.no_flops else []
        cmd += ["--warmup"] if args.warmup else []
        cmd += ["--repeats", str(args.repeats)]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        return json.loads(out.read_text())


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="paper", choices=["paper", "tiny"])
    p.add_argument("--ops", default="both", choices=["both", "ours", "official"],
                   help="ours, the official algorithms (benchmarks/official_ops.py), or both in two processes")
    p.add_argument("--dataroot", type=Path, default=Path(os.environ.get("UNIM2AE_REAL_FRAME", DEFAULT_ROOT)))
    p.add_argument("--threads", type=int, default=torch.get_num_threads())
    add_device_args(p, default="cpu")
    p.add_argument("--no-flops", action="store_true", help="skip the FLOP-counting pass")
    p.add_argument("--warmup", action="store_true", help="one untimed step before the timed one")
    p.add_argument("--repeats", type=int, help="timed steps per variant, the fastest reported "
                   "(default: 1 at the paper preset, 5 at tiny)")
    p.add_argument("--rtol", type=float, default=1e-3, help="loss terms of both variants must agree to this")
    p.add_argument("--json", type=Path, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.repeats is None:
        args.repeats = 1 if args.preset == "paper" else 5
    if args.ops != "both":
        r = run_one(args)
        if args.json:
            args.json.write_text(json.dumps(r))
            return 0
        print(f"preset: {args.preset}, ops {args.ops}, device {args.device}, amp {args.amp}, batch 1, "
              f"{r['points']} points, {r['images']}, "
              f"threads {args.threads}, params {r['params_m']:.2f}M")
        report(r)
        if args.preset == "tiny":
            print(f"tiny_step_s: {r['step_seconds']:.3f}")
        return 0

    ours, official = child(args, "ours"), child(args, "official")
    print(f"preset: {args.preset}, batch 1, {ours['points']} points, {ours['images']}, threads {args.threads}, "
          f"params {ours['params_m']:.2f}M; official = benchmarks/official_ops.py")
    report(ours, "ours_")
    report(official, "official_")
    worst = 0.0
    for name, a in ours["losses"].items():
        b = official["losses"][name]
        rel = abs(a - b) / max(abs(b), 1e-12)
        worst = max(worst, rel)
        print(f"loss_diff_{name}: {a - b:.3e} (relative {rel:.2e})")
    if worst > args.rtol:
        raise SystemExit(f"pretrain_step: ours and official losses differ by {worst:.2e} > rtol {args.rtol}")
    comps = [n for n in ours["seconds"] if n in official["seconds"]]
    for n in comps:
        print(f"speedup_{n}: {official['seconds'][n] / max(ours['seconds'][n], 1e-9):.2f}")
    if args.preset == "tiny":
        print(f"tiny_step_s: {ours['step_seconds']:.3f}")
    print(f"memory_ratio_vs_official_ops: {ours['peak_mib'] / max(official['peak_mib'], 1e-9):.2f}")
    print(f"speedup_vs_official_ops: {official['step_seconds'] / ours['step_seconds']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
