"""Synthetic world generator: build the default demo set and time it per keyframe.

Reference in the same run: one camera frame and one LiDAR sweep ray-cast with every ray against every
primitive (no culling) vs the per-primitive ray rectangles the generator uses.

    python benchmarks/synthetic.py                      # 2 scenes x 10 keyframes at the demo image size
    python benchmarks/synthetic.py --image-size 1600 900 --scenes 1
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def _culling_ratio(cfg) -> tuple[float, float]:
    from unim2ae.data.synthetic.camera import camera_rays, camera_rects
    from unim2ae.data.synthetic.config import LidarConfig
    from unim2ae.data.synthetic.lidar import lidar_rays, lidar_rects
    from unim2ae.data.synthetic.placement import build_world
    from unim2ae.data.synthetic.raycast import cast
    from unim2ae.data.synthetic.rig import CAMERAS, LIDAR
    from unim2ae.geometry.transforms import rigid_matrix

    world = build_world(cfg, 0)
    t = 1.0
    prims = world.primitives_at(t)
    x, y, yaw = world.ego_pose(t)
    e2g = rigid_matrix([float(x), float(y), 0.0], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
    size = (160, 90)  # small enough for the all-pairs reference
    cam = CAMERAS[0]
    k = cam.intrinsics(size)
    c2g = e2g @ cam.sensor2ego()
    dirs, _ = camera_rays(k, size)
    full = np.tile([[0, size[1], 0, size[0]]], (prims.num, 1))
    t0 = time.perf_counter()
    cast(dirs, (size[1], size[0]), full, c2g, prims, cfg.camera.far)
    t1 = time.perf_counter()
    cast(dirs, (size[1], size[0]), camera_rects(prims, c2g, k, size, cfg.camera.far), c2g, prims, cfg.camera.far)
    t2 = time.perf_counter()
    lc = LidarConfig(azimuth_steps=256)
    s2g = e2g @ LIDAR.sensor2ego()
    ld = lidar_rays(lc)
    shape = (lc.beams, lc.azimuth_steps)
    t3 = time.perf_counter()
    cast(ld, shape, np.tile([[0, shape[0], 0, shape[1]]], (prims.num, 1)), s2g, prims, lc.max_range)
    t4 = time.perf_counter()
    cast(ld, shape, lidar_rects(prims, s2g, lc), s2g, prims, lc.max_range, wrap_cols=True)
    t5 = time.perf_counter()
    return (t1 - t0) / (t2 - t1), (t4 - t3) / (t5 - t4)


def main() -> None:
    from unim2ae.data.synthetic import DEMO_IMAGE_SIZE, CameraConfig, SyntheticConfig, write_dataset

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--samples-per-scene", type=int, default=10)
    ap.add_argument("--image-size", type=int, nargs=2, default=list(DEMO_IMAGE_SIZE))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    cfg = SyntheticConfig(
        scenes=args.scenes,
        samples_per_scene=args.samples_per_scene,
        seed=args.seed,
        camera=CameraConfig(image_size=tuple(args.image_size)),
    )
    torch.set_num_threads(1)  # what write_dataset uses
    cam_ratio, lidar_ratio = _culling_ratio(cfg)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        summary = write_dataset(Path(tmp) / "demo", cfg)
        elapsed = time.perf_counter() - t0
    keyframes = summary.samples
    print(
        f"dataset: {summary.scenes} scenes x {args.samples_per_scene} keyframes, {summary.sweeps} LiDAR sweeps "
        f"({cfg.lidar.beams} x {cfg.lidar.azimuth_steps} rays), {summary.images} images "
        f"{args.image_size[0]}x{args.image_size[1]}, {summary.annotations} annotations"
    )
    print(f"keyframes: {keyframes}")
    print(f"total_seconds: {elapsed:.1f}")
    print(f"camera_culling_speedup: {cam_ratio:.1f}")
    print(f"lidar_culling_speedup: {lidar_ratio:.1f}")
    print(f"seconds_per_keyframe: {elapsed / keyframes:.2f}")


if __name__ == "__main__":
    main()
