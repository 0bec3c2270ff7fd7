"""``unim2ae demo``: synthetic data → a few minutes of tiny pre-training on CPU → pictures.

1. builds a small synthetic nuScenes-format dataset in ``--data`` unless one is there already;
2. pre-trains the ``tiny`` preset into ``--out`` (resuming when a previous demo run stopped early;
   skipped when it already finished);
3. writes, under ``OUT/viz``, the loss curve and for a few samples the camera reconstructions and the
   LiDAR bird's-eye view — of the trained model (``after/``) and of the same model at initialisation
   (``before/``), so the difference shows what was learned.

``make demo`` runs it with the defaults (about 40 s of data generation and 3–5 minutes of training
on two CPU cores).
"""

from __future__ import annotations

HELP = "build demo data, pre-train the tiny preset on CPU for a few minutes and write reconstructions"


def add_arguments(parser) -> None:
    parser.add_argument("--out", default="runs/demo", help="run directory (default runs/demo)")
    parser.add_argument("--data", default="demo_data", help="synthetic dataroot, built if missing (default demo_data)")
    parser.add_argument("--scenes", type=int, default=2, help="synthetic scenes to build (default 2)")
    parser.add_argument("--samples-per-scene", type=int, default=10, help="keyframes per scene (default 10)")
    parser.add_argument("--image-size", type=int, nargs=2, metavar=("W", "H"), default=None,
                        help="synthetic camera image size (default: the synthetic DEMO_IMAGE_SIZE, 800 450)")
    parser.add_argument("--azimuth-steps", type=int, default=None,
                        help="synthetic LiDAR azimuth steps per sweep (default: the generator's 1084)")
    parser.add_argument("--steps", type=int, default=250, help="optimizer steps of the demo run (default 250)")
    parser.add_argument("--samples", type=int, default=2, help="samples to draw (default 2)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the data world, the run and the masks")


def ensure_data(root, scenes: int, samples_per_scene: int, image_size, seed: int, azimuth_steps=None) -> bool:
    """Build the synthetic dataset at ``root`` unless it has one; True when it was built."""
    import time
    from pathlib import Path

    from unim2ae.data.synthetic import DEMO_IMAGE_SIZE, CameraConfig, LidarConfig, SyntheticConfig, write_dataset

    root = Path(root)
    if (root / "v1.0-mini").is_dir():
        return False
    size = tuple(image_size) if image_size else DEMO_IMAGE_SIZE
    lidar = LidarConfig() if azimuth_steps is None else LidarConfig(azimuth_steps=azimuth_steps)
    cfg = SyntheticConfig(scenes=scenes, samples_per_scene=samples_per_scene, seed=seed,
                          camera=CameraConfig(image_size=size), lidar=lidar)
    print(f"demo: building a synthetic dataset in {root} ({scenes} scenes × {samples_per_scene} keyframes, "
          f"{size[0]}×{size[1]} images)")
    t = time.perf_counter()
    write_dataset(root, cfg, progress=None)
    print(f"demo: dataset built in {time.perf_counter() - t:.0f} s")
    return True


def run(args) -> int:
    import dataclasses
    from pathlib import Path

    import torch

    from unim2ae import viz
    from unim2ae.commands.visualize import draw_sample
    from unim2ae.train import run_config as rc
    from unim2ae.train.checkpoint import latest_checkpoint, load_checkpoint, load_weights, write_atomic
    from unim2ae.train.logging import read_metrics
    from unim2ae.train.loop import pretrain

    out = Path(args.out)
    ensure_data(args.data, args.scenes, args.samples_per_scene, args.image_size, args.seed, args.azimuth_steps)

    # ---- the run: new, resumed, or already finished
    resume = latest_checkpoint(out / "checkpoints") is not None
    if resume:
        cfg = rc.load(out / "config.yaml")
        done = load_checkpoint(out, with_state=False).step
        print(f"demo: found the run in {out} at step {done} of {cfg.train.steps}")
    else:
        source = rc.DataSource(root=str(args.data))
        index = rc.open_index(source)
        cfg = rc.resolve("tiny", source, source_width=rc.source_width(index), steps=args.steps,
                         overrides=[f"train.seed={args.seed}", "train.ckpt_interval=50"])
        done = 0
    dataset = rc.build_dataset(cfg, train=True)
    if done < cfg.train.steps:
        print(f"demo: pre-training the tiny preset for {cfg.train.steps} steps on {len(dataset)} samples "
              f"(batch {cfg.train.batch_size}, CPU; a few minutes)")
        text = rc.dumps(cfg)
        out.mkdir(parents=True, exist_ok=True)
        write_atomic(out / "config.yaml", text)
        pretrain(rc.build_model(cfg), dataset, cfg.train, out, config_yaml=text, resume=resume)

    # ---- pictures: the trained model and the same model at initialisation
    ck = load_checkpoint(out, with_state=False)
    eval_set = rc.build_dataset(dataclasses.replace(cfg), train=False)
    written = []
    for tag, trained in (("after", True), ("before", False)):
        model = rc.build_model(cfg)
        if trained:
            load_weights(model, ck.weights, ck.path)
        model.eval()
        generator = torch.Generator().manual_seed(args.seed)  # the same masks before and after
        for i in range(min(args.samples, len(eval_set))):
            written += draw_sample(model, cfg, eval_set[i], out / "viz" / tag, str(i), generator)
    written.append(viz.plot_loss_curve(out / "metrics.jsonl", out / "viz" / "loss_curve.png",
                                       title="demo: tiny preset on the synthetic world"))
    recs = [r for r in read_metrics(out) if isinstance(r.get("loss"), float)]
    k = max(1, min(10, len(recs) // 5))
    first = sum(r["loss"] for r in recs[:k]) / k
    last = sum(r["loss"] for r in recs[-k:]) / k
    print(f"demo: loss {first:.3f} (mean of the first {k} steps) → {last:.3f} (mean of the last {k}), "
          f"{100 * (1 - last / first):.0f}% lower")
    for p in written:
        print(f"wrote {p}")
    return 0
