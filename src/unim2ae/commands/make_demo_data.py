"""``unim2ae make-demo-data OUT``: write a synthetic nuScenes-format dataroot (see docs/synthetic.md)."""

HELP = "write a synthetic driving dataset in the nuScenes format (v1.0-mini tables, LiDAR sweeps, 6 cameras)"


def add_arguments(parser) -> None:
    parser.add_argument("out", help="output dataroot (created if missing)")
    parser.add_argument("--scenes", type=int, default=2, help="number of scenes (default 2)")
    parser.add_argument("--samples-per-scene", type=int, default=10, help="keyframes per scene (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="world seed; the same seed gives identical files")
    parser.add_argument(
        "--image-size",
        type=int,
        nargs=2,
        metavar=("W", "H"),
        default=None,
        help="camera image size (default 1600 900; the demo uses 800 450); intrinsics are scaled to match",
    )
    parser.add_argument("--azimuth-steps", type=int, default=None, help="LiDAR azimuth steps per sweep (default 1084)")
    parser.add_argument(
        "--walkway-height",
        type=float,
        default=0.0,
        metavar="M",
        help="raise the walkways M metres above the road (default 0: one flat ground, the map only painted)",
    )
    parser.add_argument(
        "--overwrite", action="store_true", help="replace a dataset already in OUT (its tables, samples, sweeps, maps)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


def run(args) -> int:
    import time
    from pathlib import Path

    from unim2ae.data.synthetic import CameraConfig, LidarConfig, SyntheticConfig, write_dataset

    try:
        camera = CameraConfig() if args.image_size is None else CameraConfig(image_size=tuple(args.image_size))
        lidar = LidarConfig() if args.azimuth_steps is None else LidarConfig(azimuth_steps=args.azimuth_steps)
        cfg = SyntheticConfig(
            scenes=args.scenes, samples_per_scene=args.samples_per_scene, seed=args.seed, camera=camera, lidar=lidar,
            walkway_height=args.walkway_height,
        )
    except ValueError as e:
        print(f"make-demo-data: bad option: {e}")
        return 2
    start = time.perf_counter()
    try:
        summary = write_dataset(Path(args.out), cfg, progress=None if args.quiet else print, overwrite=args.overwrite)
    except (FileExistsError, NotADirectoryError) as e:
        print(f"make-demo-data: {e}")
        return 1
    print(
        f"wrote {args.out}: {summary.scenes} scenes, {summary.samples} samples, {summary.sweeps} LiDAR sweeps, "
        f"{summary.images} images, {summary.annotations} annotations in {time.perf_counter() - start:.1f} s"
    )
    return 0
