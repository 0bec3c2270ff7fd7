"""``unim2ae check-data DATAROOT --version V``: validate every sample of a nuScenes-format dataroot."""

from __future__ import annotations

HELP = "validate every sample of a nuScenes-format dataroot (files, sizes, calibration, finite values)"


def add_arguments(parser) -> None:
    parser.add_argument("dataroot", help="nuScenes-format dataroot (holds the version folder, samples/, sweeps/)")
    parser.add_argument("--version", default="v1.0-mini", help="table folder, e.g. v1.0-mini, v1.0-trainval")
    parser.add_argument("--max-sweeps", type=int, default=10, help="previous LiDAR sweeps indexed per keyframe")
    parser.add_argument("--cache-dir", default=None, help="index cache folder (default: <dataroot>/.unim2ae_cache)")
    parser.add_argument("--no-cache", action="store_true", help="rebuild the index, do not read or write a cache")
    parser.add_argument("--split", default=None, help="only the keyframes of this official split")
    parser.add_argument("--no-decode", action="store_true", help="check image headers only, skip the JPEG decode")


def run(args) -> int:
    from collections import Counter
    from pathlib import Path

    from unim2ae.data.errors import DataError
    from unim2ae.data.nuscenes import NuScenesIndex
    from unim2ae.data.validate import validate_keyframe

    try:
        index = NuScenesIndex.build(
            args.dataroot, args.version, max_sweeps=args.max_sweeps, cache_dir=args.cache_dir,
            use_cache=not args.no_cache,
        )
        keyframes = index.select(args.split) if args.split else list(index.keyframes)
    except (DataError, KeyError) as e:
        print(f"check-data: cannot index {args.dataroot} ({args.version}): {e}")
        return 1

    tables_dir = Path(index.dataroot) / args.version
    problems, totals, bad, fewest = [], Counter(), 0, None
    for k in keyframes:
        found, stats = validate_keyframe(k, decode_images=not args.no_decode, tables_dir=tables_dir)
        for p in found:
            print(f"PROBLEM {p}")
        problems.extend(found)
        bad += bool(found)
        totals.update(sweeps=stats.sweeps, images=stats.images, boxes=stats.boxes, points=stats.points)
        totals["detection_boxes"] += sum(b.label >= 0 for b in k.boxes)
        for cam, n in zip(k.cameras, stats.points_in_image):
            if fewest is None or n < fewest[0]:
                fewest = (n, cam.name, k.token)

    print(
        f"check-data {index.dataroot} {args.version}: {len(keyframes)} keyframes in {len(index.scene_names)} scenes, "
        f"{totals['sweeps']} sweeps, {totals['images']} images, {totals['points']} key LiDAR points, "
        f"{totals['boxes']} boxes ({totals['detection_boxes']} in detection classes)"
    )
    if fewest is not None:
        print(f"fewest key LiDAR points inside one image: {fewest[0]} ({fewest[1]} of sample {fewest[2]})")
    if not keyframes:
        print("check-data: FAILED: no keyframe to check")
        return 1
    if problems:
        print(f"check-data: FAILED: {len(problems)} problem(s) in {bad} of {len(keyframes)} keyframes")
        return 1
    print("check-data: OK")
    return 0
