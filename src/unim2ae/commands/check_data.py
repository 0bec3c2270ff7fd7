"""``unim2ae check-data DATAROOT --version V``: validate the tables, then every sample of a dataroot.

Two stages, each listing every problem it finds (``PROBLEM <file>: ...`` lines) instead of stopping:
1. the tables (:mod:`unim2ae.data.tables`): schema, types, unique tokens, references, finite poses,
   unit quaternions, ... each problem against the table row that holds it;
2. only when the tables are sound, the sensor files of every keyframe
   (:func:`unim2ae.data.validate.validate_keyframe`).
"""

from __future__ import annotations

HELP = "validate the tables, then every sample of a nuScenes-format dataroot (files, sizes, calibration, values)"


def add_arguments(parser) -> None:
    parser.add_argument("dataroot", help="nuScenes-format dataroot (holds the version folder, samples/, sweeps/)")
    parser.add_argument("--version", default="v1.0-mini", help="table folder, e.g. v1.0-mini, v1.0-trainval")
    parser.add_argument("--max-sweeps", type=int, default=10, help="previous LiDAR sweeps indexed per keyframe")
    parser.add_argument("--cache-dir", default=None,
                        help="index cache folder (default: $UNIM2AE_CACHE_DIR, else $XDG_CACHE_HOME/unim2ae, "
                             "else ~/.cache/unim2ae)")
    parser.add_argument("--no-cache", action="store_true", help="rebuild the index, do not read or write a cache")
    parser.add_argument("--split", default=None, help="only the keyframes of this official split")
    parser.add_argument("--no-decode", action="store_true", help="check image headers only, skip the JPEG decode")
    parser.add_argument("--bad-samples-out", default=None, metavar="FILE",
                        help="write the token of every sample with a problem to FILE (one per line, the first "
                             "problem after it), the list --skip-bad-samples reads")


def _table_stage(root, version: str) -> int | None:
    """Print every table problem; 1 when there is any, ``None`` when the tables are sound."""
    from unim2ae.data.nuscenes import CAMERAS, LIDAR
    from unim2ae.data.tables import check_tables

    version_dir = root / version
    _, report = check_tables(version_dir, root, required_channels=(LIDAR, *CAMERAS), camera_channels=CAMERAS)
    problems = report.problems
    for note in report.notes():
        print(f"note: {note}")
    for p in problems:
        print(f"PROBLEM {p}")
    if problems:
        files = len({p.path for p in problems})
        print(f"check-data: FAILED: {len(problems)} problem(s) in {files} table file(s) of {version_dir}; "
              "the sensor files are checked once the tables are sound")
        return 1
    return None


def run(args) -> int:
    from collections import Counter
    from pathlib import Path

    from unim2ae.data.errors import DataError, TableError
    from unim2ae.data.nuscenes import NuScenesIndex
    from unim2ae.data.validate import validate_keyframe

    root = Path(args.dataroot).expanduser().resolve()
    if not root.is_dir():
        print(f"check-data: cannot index {args.dataroot} ({args.version}): {root}: dataroot does not exist "
              "or is not a folder")
        return 1
    if not (root / args.version).is_dir():
        print(f"check-data: cannot index {args.dataroot} ({args.version}): {root / args.version}: version folder "
              f"'{args.version}' not found in the dataroot")
        return 1
    if (failed := _table_stage(root, args.version)) is not None:
        return failed

    try:
        index = NuScenesIndex.build(
            root, args.version, max_sweeps=args.max_sweeps, cache_dir=args.cache_dir, use_cache=not args.no_cache,
        )
        keyframes = index.select(args.split) if args.split else list(index.keyframes)
    except TableError as e:  # values only the indexing sees (sweep time lags)
        for p in e.problems:
            print(f"PROBLEM {p}")
        print(f"check-data: FAILED: {len(e.problems)} problem(s) in the tables of {root / args.version}")
        return 1
    except (DataError, KeyError) as e:
        print(f"check-data: cannot index {args.dataroot} ({args.version}): {e}")
        return 1

    tables_dir = Path(index.dataroot) / args.version
    problems, totals, bad, fewest = [], Counter(), [], None
    for k in keyframes:
        found, stats = validate_keyframe(k, decode_images=not args.no_decode, tables_dir=tables_dir)
        for p in found:
            print(f"PROBLEM {p}")
        problems.extend(found)
        if found:
            bad.append((k.token, found[0]))
        totals.update(sweeps=stats.sweeps, images=stats.images, boxes=stats.boxes, points=stats.points)
        totals["detection_boxes"] += sum(b.label >= 0 for b in k.boxes)
        for cam, n in zip(k.cameras, stats.points_in_image):
            if fewest is None or n < fewest[0]:
                fewest = (n, cam.name, k.token)
    if args.bad_samples_out:
        lines = [f"{token}  # {p.path}: {p.message}".replace("\n", " ") for token, p in bad]
        Path(args.bad_samples_out).write_text("".join(f"{line}\n" for line in lines))
        print(f"check-data: wrote {len(bad)} bad sample token(s) to {args.bad_samples_out}")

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
        print(f"check-data: FAILED: {len(problems)} problem(s) in {len(bad)} of {len(keyframes)} keyframes")
        return 1
    print("check-data: OK")
    return 0
