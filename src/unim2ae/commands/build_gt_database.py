"""``unim2ae build-gt-database --data D --version V --split S --out DIR``: the GT-paste database (reference §2.4)."""

from __future__ import annotations

HELP = "cut the points of every valid training box out of its frame (all sweeps) into a GT-paste database"


def add_arguments(parser) -> None:
    parser.add_argument("--data", required=True, help="nuScenes-format dataroot")
    parser.add_argument("--version", default="v1.0-trainval", help="table folder, e.g. v1.0-trainval, v1.0-mini")
    parser.add_argument("--split", default="train",
                        help="official split (train, mini_train, ...) or 'all' (every keyframe, e.g. synthetic data)")
    parser.add_argument("--out", required=True, help="output folder (points.npy, objects.npz, meta.json)")
    parser.add_argument("--sweeps", type=int, default=10, help="sweeps merged with the key frame (official 10)")
    parser.add_argument("--close-radius", type=float, default=1.0, help="square close filter per frame, metres")
    parser.add_argument("--cache-dir", default=None,
                        help="index cache folder (default: $UNIM2AE_CACHE_DIR, else ~/.cache/unim2ae)")


def run(args) -> int:
    from dataclasses import replace

    from unim2ae.data.detection.config import official_base
    from unim2ae.data.detection.dataset import frame_labels_of
    from unim2ae.data.detection.gt_database import build_gt_database, save_gt_database
    from unim2ae.data.errors import DataError
    from unim2ae.data.nuscenes import NuScenesIndex

    try:
        index = NuScenesIndex.build(args.data, args.version, max_sweeps=max(args.sweeps, 0), cache_dir=args.cache_dir)
        keyframes = index.keyframes if args.split == "all" else index.select(args.split)
    except (DataError, KeyError, ValueError) as e:
        print(f"build-gt-database: cannot index {args.data} ({args.version}): {e}")
        return 1
    if len(keyframes) == 0:
        print(f"build-gt-database: split '{args.split}' has no keyframe in {index.dataroot} {args.version}")
        return 1
    if not any(len(labels) for labels in frame_labels_of(keyframes, use_valid_flag=True)):
        print(f"build-gt-database: split '{args.split}' of {index.dataroot} {args.version} has no valid box "
              "of the 10 detection classes")
        return 1
    cfg = replace(official_base(), num_sweeps=args.sweeps, random_sweeps=False, pad_empty_sweeps=False,
                  close_radius=args.close_radius)
    source = {"dataroot": index.dataroot, "version": args.version, "split": args.split}
    n = len(keyframes)
    step = max(1, n // 20)

    def progress(done: int) -> None:
        if done % step == 0 or done == n:
            print(f"  {done}/{n} keyframes", flush=True)

    try:
        db = build_gt_database(keyframes, cfg, source=source, progress=progress)
    except DataError as e:
        print(f"build-gt-database: {e}")
        return 1
    out = save_gt_database(args.out, db)
    per_class = ", ".join(f"{c} {k}" for c, k in db.meta["per_class"].items())
    print(f"build-gt-database: {len(db)} objects, {db.meta['num_points']} points from {n} keyframes -> {out}")
    print(f"  per class: {per_class}")
    return 0
