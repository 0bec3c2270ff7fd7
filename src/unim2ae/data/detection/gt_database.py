"""GT database (points of every training box) and the ``ObjectSample`` paste (reference §2.4).

Axis names: ``P`` points, ``M`` boxes, ``K`` database objects, ``N`` database points.

**Build**: for every valid training box of the 10 classes (``num_lidar_pts + num_radar_pts > 0``), the
points of the key frame and all its sweeps (10 by default, one more than training uses) that lie inside
the box, stored **relative to the box centre** (``xyz - centre``; the official database stores them
relative to the bottom centre, an equivalent choice in the project's centre convention), with the box,
its label and its point count.

**Files** (a folder, no pickle): ``points.npy`` ``(N, 5)`` float32 ``(dx, dy, dz, intensity, dt)``
(memory-mapped when read, so DataLoader workers share the page cache), ``objects.npz`` (``offsets
(K + 1,)``, ``boxes (K, 9)`` float32, ``labels (K,)`` int64 into ``DETECTION_CLASSES``, ``frame_tokens``,
``box_tokens``) and ``meta.json`` (format, classes, counts, where it was built from).

**Paste** (:class:`ObjectSampler`): per class, in the official ``sample_groups`` order, draw
``max(0, group - #GT of that class)`` objects with at least ``min_points`` points from a per-class
cycling permutation; test them in BEV against the scene's boxes and everything accepted so far (a
candidate colliding with anything still present is dropped, and then blocks nothing); remove the scene
points inside accepted boxes, prepend the objects' points, append their boxes and labels. The
permutation is seeded by ``(seed, epoch, class)`` and the window read from it by the item's key, so a
sample stays a pure function of ``(seed, epoch, key)`` in any worker.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from unim2ae.data.config import DataConfig
from unim2ae.data.dataset import load_multisweep
from unim2ae.data.detection.box_ops import bev_overlap, points_in_boxes
from unim2ae.data.errors import DataError
from unim2ae.data.records import KeyframeRecord
from unim2ae.downstream.detection.classes import DETECTION_CLASSES, detection_label

DB_FORMAT = 1
POINTS_FILE, OBJECTS_FILE, META_FILE = "points.npy", "objects.npz", "meta.json"
# reference §2.4: class -> objects wanted per frame (the dict order is the sampling order)
OFFICIAL_SAMPLE_GROUPS: tuple[tuple[str, int], ...] = (
    ("car", 2),
    ("truck", 3),
    ("construction_vehicle", 7),
    ("bus", 4),
    ("trailer", 6),
    ("barrier", 2),
    ("motorcycle", 6),
    ("bicycle", 6),
    ("pedestrian", 2),
    ("traffic_cone", 2),
)


# ---- annotations ------------------------------------------------------------------------------------
def detection_annotations(keyframe: KeyframeRecord, use_valid_flag: bool) -> tuple[np.ndarray, np.ndarray]:
    """The official ``get_ann_info`` (reference §2.1): boxes kept by the validity mask, all categories.

    Args:
        use_valid_flag: training mask ``num_lidar_pts + num_radar_pts > 0``; else ``num_lidar_pts > 0``.
    Returns:
        ``boxes (M, 9)`` float64 ``(x, y, z, l, w, h, yaw, vx, vy)`` (NaN velocity -> 0) and
        ``labels (M,)`` int64 into ``DETECTION_CLASSES``, -1 for other categories (dropped later, after
        the paste's collision test has seen them).
    """
    kept = [
        b for b in keyframe.boxes
        if (b.num_lidar_pts + b.num_radar_pts > 0 if use_valid_flag else b.num_lidar_pts > 0)
    ]
    if not kept:
        return np.zeros((0, 9)), np.zeros((0,), dtype=np.int64)
    boxes = np.stack(
        [np.concatenate([b.center, b.size_lwh, [b.yaw], np.nan_to_num(b.velocity, nan=0.0)]) for b in kept]
    )
    return boxes, np.array([detection_label(b.class_name) for b in kept], dtype=np.int64)


# ---- the database -------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class GTDatabase:
    """The objects of a GT database (see the module docstring for the arrays)."""

    points: np.ndarray
    offsets: np.ndarray
    boxes: np.ndarray
    labels: np.ndarray
    frame_tokens: np.ndarray
    box_tokens: np.ndarray
    meta: dict

    def __len__(self) -> int:
        return len(self.labels)

    @property
    def num_points(self) -> np.ndarray:
        """``(K,)`` int64 points of each object."""
        return np.diff(self.offsets)

    def object_points(self, k: int) -> np.ndarray:
        """``(n, 5)`` float32 points of object ``k`` placed back at its box (absolute xyz)."""
        pts = np.array(self.points[self.offsets[k] : self.offsets[k + 1]], dtype=np.float32)
        pts[:, :3] += self.boxes[k, :3].astype(np.float32)
        return pts


def build_gt_database(
    keyframes: Iterable[KeyframeRecord],
    cfg: DataConfig,
    source: dict | None = None,
    progress: Callable[[int], None] | None = None,
) -> GTDatabase:
    """Cut every valid detection box out of its frame's multi-sweep cloud.

    Args:
        keyframes: the training keyframes.
        cfg: sweeps (``num_sweeps``, the most recent ones) and the close filter of the point loader.
        source: extra facts written to ``meta.json`` (dataroot, version, split).
        progress: called with the number of keyframes done.
    Raises:
        DataError: a bad ``.pcd.bin``.
    """
    chunks, offsets, boxes, labels, frames, tokens = [], [0], [], [], [], []
    n_frames = 0
    for n_frames, kf in enumerate(keyframes, start=1):
        kept = [b for b in kf.boxes if b.num_lidar_pts + b.num_radar_pts > 0 and detection_label(b.class_name) >= 0]
        if kept:
            b9, lab = detection_annotations(kf, use_valid_flag=True)
            valid = lab >= 0
            b9, lab = b9[valid], lab[valid]
            points = load_multisweep(kf, cfg, rng=None)
            inside = points_in_boxes(points[:, :3], b9)
            for j, box in enumerate(b9):
                pts = points[inside[:, j]].copy()
                pts[:, :3] -= box[:3].astype(np.float32)
                chunks.append(pts)
                offsets.append(offsets[-1] + len(pts))
            boxes.append(b9)
            labels.append(lab)
            frames.extend([kf.token] * len(kept))
            tokens.extend(b.token for b in kept)
        if progress is not None:
            progress(n_frames)
    labels_a = np.concatenate(labels) if labels else np.zeros((0,), dtype=np.int64)
    meta = {
        "format": DB_FORMAT,
        "classes": list(DETECTION_CLASSES),
        "num_objects": int(len(labels_a)),
        "num_points": int(offsets[-1]),
        "num_keyframes": n_frames,
        "num_sweeps": cfg.num_sweeps,
        "close_radius": cfg.close_radius,
        "points_relative_to": "box centre",
        "per_class": {c: int((labels_a == i).sum()) for i, c in enumerate(DETECTION_CLASSES)},
        **(source or {}),
    }
    return GTDatabase(
        points=np.concatenate(chunks).astype(np.float32) if chunks else np.zeros((0, 5), dtype=np.float32),
        offsets=np.asarray(offsets, dtype=np.int64),
        boxes=(np.concatenate(boxes) if boxes else np.zeros((0, 9))).astype(np.float32),
        labels=labels_a.astype(np.int64),
        frame_tokens=np.array([t.encode() for t in frames], dtype="S64").reshape(-1),
        box_tokens=np.array([t.encode() for t in tokens], dtype="S64").reshape(-1),
        meta=meta,
    )


def save_gt_database(folder: str | Path, db: GTDatabase) -> Path:
    """Write ``db`` into ``folder`` (created); ``meta.json`` is written last. Returns the folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    pid = os.getpid()
    for name, write in (
        (POINTS_FILE, lambda f: np.save(f, db.points)),
        (OBJECTS_FILE, lambda f: np.savez(f, offsets=db.offsets, boxes=db.boxes, labels=db.labels,
                                         frame_tokens=db.frame_tokens, box_tokens=db.box_tokens)),
        (META_FILE, lambda f: f.write(json.dumps(db.meta, indent=1).encode())),
    ):
        tmp = folder / f"{name}.tmp{pid}"
        with open(tmp, "wb") as f:
            write(f)
        os.replace(tmp, folder / name)
    return folder


def load_gt_database(folder: str | Path) -> GTDatabase:
    """Read a folder written by :func:`save_gt_database`; ``points`` is memory-mapped.

    Raises:
        DataError: naming the file that is missing, unreadable or inconsistent with the others.
    """
    folder = Path(folder)
    meta_path, obj_path, pts_path = folder / META_FILE, folder / OBJECTS_FILE, folder / POINTS_FILE
    for p in (meta_path, obj_path, pts_path):
        if not p.is_file():
            raise DataError(p, f"GT database file missing (expected {META_FILE}, {OBJECTS_FILE}, {POINTS_FILE})")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as e:
        raise DataError(meta_path, f"not a readable GT database meta file: {e}") from e
    if not isinstance(meta, dict) or meta.get("format") != DB_FORMAT:
        raise DataError(meta_path, f"GT database format {meta.get('format') if isinstance(meta, dict) else meta!r}, "
                                   f"this code reads format {DB_FORMAT}")
    if meta.get("classes") != list(DETECTION_CLASSES):
        raise DataError(meta_path, f"GT database classes {meta.get('classes')} differ from {list(DETECTION_CLASSES)}")
    try:
        with np.load(obj_path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in ("offsets", "boxes", "labels", "frame_tokens", "box_tokens")}
    except (OSError, ValueError, KeyError) as e:
        raise DataError(obj_path, f"not a readable GT database object table: {e}") from e
    try:
        points = np.load(pts_path, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError) as e:
        raise DataError(pts_path, f"not a readable GT database point file: {e}") from e
    k = int(meta.get("num_objects", -1))
    off = arrays["offsets"]
    if points.ndim != 2 or points.shape[1] != 5:
        raise DataError(pts_path, f"GT database points must be (N, 5), got {points.shape}")
    shapes_ok = (
        off.shape == (k + 1,) and arrays["boxes"].shape == (k, 9) and arrays["labels"].shape == (k,)
        and len(arrays["frame_tokens"]) == k and len(arrays["box_tokens"]) == k
    )
    if not shapes_ok:
        raise DataError(obj_path, f"GT database object table does not hold the {k} objects {META_FILE} announces")
    bad_labels = (arrays["labels"] < 0) | (arrays["labels"] >= len(DETECTION_CLASSES))
    if k and (off[0] != 0 or (np.diff(off) < 0).any() or bad_labels.any()):
        raise DataError(obj_path, "GT database offsets are not non-decreasing from 0 or labels are out of range")
    if int(off[-1]) != len(points) or len(points) != int(meta.get("num_points", -1)):
        raise DataError(pts_path, f"GT database holds {len(points)} points but {OBJECTS_FILE} / {META_FILE} "
                                  f"announce {int(off[-1])} / {meta.get('num_points')}")
    return GTDatabase(points=points, meta=meta, **arrays)


# ---- paste ----------------------------------------------------------------------------------------------
def drop_colliding(existing: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """Which candidates survive the official collision rule (reference §2.4).

    Candidates are visited in order; one that overlaps (BEV, positive area) anything still present -- an
    existing box or another candidate not yet dropped, earlier or later -- is dropped and stops blocking.

    Args:
        existing: ``(M, >=7)`` boxes; candidates: ``(C, >=7)`` boxes.
    Returns:
        ``(C,)`` bool, accepted.
    """
    allb = np.concatenate([np.asarray(existing, np.float64)[:, :7], np.asarray(candidates, np.float64)[:, :7]])
    coll = bev_overlap(allb, allb)
    np.fill_diagonal(coll, False)
    m = len(existing)
    accepted = np.zeros(len(candidates), dtype=bool)
    for i in range(m, len(allb)):
        if coll[i].any():
            coll[i, :] = False
            coll[:, i] = False
        else:
            accepted[i - m] = True
    return accepted


class ObjectSampler:
    """Pastes database objects into a frame (reference §2.4); see the module docstring.

    Args:
        db: the database.
        sample_groups: ``(class name, objects wanted per frame)`` in sampling order.
        min_points: objects with fewer points are never drawn (official 5).
        seed: seed of the per-class permutations.
    """

    def __init__(
        self, db: GTDatabase, sample_groups: Sequence[tuple[str, int]] = OFFICIAL_SAMPLE_GROUPS,
        min_points: int = 5, seed: int = 0,
    ) -> None:
        self.db = db
        self.groups = [(detection_label(name), int(n)) for name, n in sample_groups]
        for (label, _), (name, _) in zip(self.groups, sample_groups):
            if label < 0:
                raise ValueError(f"sample_groups: '{name}' is not one of {DETECTION_CLASSES}")
        enough = db.num_points >= min_points
        self.pools = {label: np.flatnonzero(enough & (db.labels == label)) for label, _ in self.groups}
        self.seed = int(seed)
        self._perm_epoch, self._perms = None, {}

    def _permutation(self, label: int, epoch: int) -> np.ndarray:
        if self._perm_epoch != epoch:
            self._perm_epoch, self._perms = epoch, {}
        if label not in self._perms:
            pool = self.pools[label]
            self._perms[label] = pool[np.random.default_rng((self.seed, epoch, label)).permutation(len(pool))]
        return self._perms[label]

    def draw(self, label: int, n: int, group: int, epoch: int, key: int) -> np.ndarray:
        """``(min(n, pool),)`` object ids: the window ``[key * group, key * group + n)`` of this epoch's
        permutation of the class pool, cycling (consecutive keys read consecutive windows)."""
        perm = self._permutation(label, epoch)
        n = min(n, len(perm))
        if n <= 0:
            return np.zeros((0,), dtype=np.int64)
        return perm[(key * group + np.arange(n)) % len(perm)]

    def paste(
        self, points: np.ndarray, boxes: np.ndarray, labels: np.ndarray, epoch: int, key: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Paste objects into one frame; inputs untouched.

        Args:
            points: ``(P, 5)`` float32 frame points; boxes ``(M, 9)``; labels ``(M,)`` int64 (-1 allowed).
            epoch, key: select the objects (see :meth:`draw`).
        Returns:
            ``points (P', 5)`` float32 (pasted objects' points first), ``boxes (M + S, 9)`` float64,
            ``labels (M + S,)`` int64.
        """
        present = np.asarray(boxes, dtype=np.float64).reshape(-1, 9)
        accepted_ids: list[np.ndarray] = []
        for label, group in self.groups:
            n = group - int((labels == label).sum())
            ids = self.draw(label, n, group, epoch, key)
            if len(ids) == 0:
                continue
            cand = self.db.boxes[ids].astype(np.float64)
            keep = drop_colliding(present, cand)
            accepted_ids.append(ids[keep])
            present = np.concatenate([present, cand[keep]])
        ids = np.concatenate(accepted_ids) if accepted_ids else np.zeros((0,), dtype=np.int64)
        if len(ids) == 0:
            return points, present, np.asarray(labels, dtype=np.int64)
        new_boxes = self.db.boxes[ids].astype(np.float64)
        outside = ~points_in_boxes(points[:, :3], new_boxes).any(axis=1)
        pasted = [self.db.object_points(int(k)) for k in ids]
        out_points = np.concatenate([*pasted, points[outside]]).astype(np.float32)
        out_labels = np.concatenate([np.asarray(labels, dtype=np.int64), self.db.labels[ids]])
        return out_points, present, out_labels
