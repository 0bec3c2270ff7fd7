"""Columnar storage of an index: every record field as one numpy array, records built on access.

Why: nuScenes trainval has ~34k keyframes, ~340k sweeps and ~1.2M boxes. As Python objects (or JSON)
that is gigabytes, slow to load, and DataLoader workers copy it page by page as reference counts
change. As ~30 numpy arrays it is ~150 MB, one ``.npz`` file (no pickle), loaded in a second and
shared copy-on-write with the workers. :class:`KeyframeTable` is a read-only sequence of
:class:`~unim2ae.data.records.KeyframeRecord`: ``table[i]`` builds record ``i`` (~0.1 ms).

Layout: ``kf_*`` one row per keyframe; ``sw_*``, ``cam_*``, ``box_*`` one row per sweep, camera image
and box, grouped by keyframe; ``kf_{sweep,cam,box}_offsets (K + 1,)`` delimit each keyframe's rows.
Strings are UTF-8 bytes (``S`` dtype); paths are relative to the dataroot.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from unim2ae.data.records import BoxRecord, CameraRecord, KeyframeRecord, SweepRecord, frozen_array

NO_CLASS = b""  # class name stored for boxes outside the detection classes


def _strings(values: Sequence[str]) -> np.ndarray:
    if not values:
        return np.zeros((0,), dtype="S1")
    return np.array([v.encode("utf-8") for v in values])


def _text(b: bytes) -> str:
    return b.decode("utf-8")


def _offsets(counts: Sequence[int]) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(np.asarray(counts, dtype=np.int64))]).astype(np.int64)


def _stack(arrays: list[np.ndarray], shape: tuple[int, ...]) -> np.ndarray:
    return np.stack(arrays).astype(np.float64) if arrays else np.zeros((0, *shape))


def columns_from_records(records: Sequence[KeyframeRecord], root: Path) -> dict[str, np.ndarray]:
    """Keyframe records -> the column dict (paths made relative to ``root``)."""

    def rel(p: str) -> str:
        return os.path.relpath(p, root)

    sweeps = [s for k in records for s in k.sweeps]
    cams = [c for k in records for c in k.cameras]
    boxes = [b for k in records for b in k.boxes]
    return {
        "kf_token": _strings([k.token for k in records]),
        "kf_scene_token": _strings([k.scene_token for k in records]),
        "kf_scene_name": _strings([k.scene_name for k in records]),
        "kf_timestamp_us": np.array([k.timestamp_us for k in records], dtype=np.int64),
        "kf_lidar_token": _strings([k.lidar_token for k in records]),
        "kf_lidar_path": _strings([rel(k.lidar_path) for k in records]),
        "kf_lidar2ego": _stack([k.lidar2ego for k in records], (4, 4)),
        "kf_ego2global": _stack([k.ego2global for k in records], (4, 4)),
        "kf_sweep_offsets": _offsets([len(k.sweeps) for k in records]),
        "kf_cam_offsets": _offsets([len(k.cameras) for k in records]),
        "kf_box_offsets": _offsets([len(k.boxes) for k in records]),
        "sw_token": _strings([s.token for s in sweeps]),
        "sw_path": _strings([rel(s.path) for s in sweeps]),
        "sw_timestamp_us": np.array([s.timestamp_us for s in sweeps], dtype=np.int64),
        "sw_sweep2lidar": _stack([s.sweep2lidar for s in sweeps], (4, 4)),
        "sw_time_lag": np.array([s.time_lag for s in sweeps], dtype=np.float64),
        "cam_name": _strings([c.name for c in cams]),
        "cam_token": _strings([c.token for c in cams]),
        "cam_path": _strings([rel(c.path) for c in cams]),
        "cam_timestamp_us": np.array([c.timestamp_us for c in cams], dtype=np.int64),
        "cam_size": np.array([[c.width, c.height] for c in cams], dtype=np.int64).reshape(-1, 2),
        "cam_intrinsics": _stack([c.intrinsics for c in cams], (3, 3)),
        "cam_lidar2cam": _stack([c.lidar2cam for c in cams], (4, 4)),
        "box_token": _strings([b.token for b in boxes]),
        "box_category": _strings([b.category_name for b in boxes]),
        "box_class": _strings([b.class_name or "" for b in boxes]),
        "box_label": np.array([b.label for b in boxes], dtype=np.int64),
        "box_center": _stack([b.center for b in boxes], (3,)),
        "box_size_lwh": _stack([b.size_lwh for b in boxes], (3,)),
        "box_yaw": np.array([b.yaw for b in boxes], dtype=np.float64),
        "box_velocity": _stack([b.velocity for b in boxes], (2,)),
        "box_num_pts": np.array([[b.num_lidar_pts, b.num_radar_pts] for b in boxes], dtype=np.int64).reshape(-1, 2),
    }


def record_at(cols: dict[str, np.ndarray], root: Path, i: int) -> KeyframeRecord:
    """Build keyframe ``i``'s record from the columns (absolute paths under ``root``)."""
    s0, s1 = cols["kf_sweep_offsets"][i : i + 2]
    c0, c1 = cols["kf_cam_offsets"][i : i + 2]
    b0, b1 = cols["kf_box_offsets"][i : i + 2]
    sweeps = tuple(
        SweepRecord(
            token=_text(cols["sw_token"][j]),
            path=str(root / _text(cols["sw_path"][j])),
            timestamp_us=int(cols["sw_timestamp_us"][j]),
            sweep2lidar=frozen_array(cols["sw_sweep2lidar"][j], (4, 4)),
            time_lag=float(cols["sw_time_lag"][j]),
        )
        for j in range(s0, s1)
    )
    cameras = tuple(
        CameraRecord(
            name=_text(cols["cam_name"][j]),
            token=_text(cols["cam_token"][j]),
            path=str(root / _text(cols["cam_path"][j])),
            timestamp_us=int(cols["cam_timestamp_us"][j]),
            width=int(cols["cam_size"][j, 0]),
            height=int(cols["cam_size"][j, 1]),
            intrinsics=frozen_array(cols["cam_intrinsics"][j], (3, 3)),
            lidar2cam=frozen_array(cols["cam_lidar2cam"][j], (4, 4)),
        )
        for j in range(c0, c1)
    )
    boxes = tuple(
        BoxRecord(
            token=_text(cols["box_token"][j]),
            category_name=_text(cols["box_category"][j]),
            class_name=None if cols["box_class"][j] == NO_CLASS else _text(cols["box_class"][j]),
            label=int(cols["box_label"][j]),
            center=frozen_array(cols["box_center"][j], (3,)),
            size_lwh=frozen_array(cols["box_size_lwh"][j], (3,)),
            yaw=float(cols["box_yaw"][j]),
            velocity=frozen_array(cols["box_velocity"][j], (2,)),
            num_lidar_pts=int(cols["box_num_pts"][j, 0]),
            num_radar_pts=int(cols["box_num_pts"][j, 1]),
        )
        for j in range(b0, b1)
    )
    return KeyframeRecord(
        token=_text(cols["kf_token"][i]),
        scene_token=_text(cols["kf_scene_token"][i]),
        scene_name=_text(cols["kf_scene_name"][i]),
        timestamp_us=int(cols["kf_timestamp_us"][i]),
        lidar_token=_text(cols["kf_lidar_token"][i]),
        lidar_path=str(root / _text(cols["kf_lidar_path"][i])),
        lidar2ego=frozen_array(cols["kf_lidar2ego"][i], (4, 4)),
        ego2global=frozen_array(cols["kf_ego2global"][i], (4, 4)),
        sweeps=sweeps,
        cameras=cameras,
        boxes=boxes,
    )


class KeyframeTable(Sequence):
    """A read-only sequence of :class:`KeyframeRecord` over shared columns; slicing gives a view.

    Args:
        cols: the column dict (see the module docstring).
        root: the dataroot the relative paths hang from.
        rows: ``(N,)`` keyframe rows of this view (default: all).
    """

    def __init__(self, cols: dict[str, np.ndarray], root: str | Path, rows: np.ndarray | None = None) -> None:
        self.cols = cols
        self.root = Path(root)
        n = len(cols["kf_token"])
        self.rows = np.arange(n, dtype=np.int64) if rows is None else np.asarray(rows, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return KeyframeTable(self.cols, self.root, self.rows[i])
        return record_at(self.cols, self.root, int(self.rows[i]))

    def __iter__(self) -> Iterator[KeyframeRecord]:
        for r in self.rows:
            yield record_at(self.cols, self.root, int(r))

    def __repr__(self) -> str:
        return f"KeyframeTable({len(self)} keyframes under {self.root})"

    @property
    def tokens(self) -> list[str]:
        return [_text(t) for t in self.cols["kf_token"][self.rows]]

    @property
    def scene_names(self) -> list[str]:
        return [_text(t) for t in self.cols["kf_scene_name"][self.rows]]

    def where(self, mask: np.ndarray) -> KeyframeTable:
        """The view of the rows where ``mask (len(self),)`` is true."""
        return KeyframeTable(self.cols, self.root, self.rows[np.asarray(mask, dtype=bool)])


# ---- the .npz file ----------------------------------------------------------------------------
META = "meta_json"


def save_columns(path: Path, cols: dict[str, np.ndarray], meta: dict) -> None:
    """Write the columns and a JSON ``meta`` dict to one ``.npz``, atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        np.savez(f, **cols, **{META: np.frombuffer(json.dumps(meta).encode("utf-8"), dtype=np.uint8)})
    os.replace(tmp, path)


def load_meta(path: Path) -> dict:
    """Only the ``meta`` dict of a saved index (cheap: the columns are not read)."""
    with np.load(path, allow_pickle=False) as z:
        return json.loads(z[META].tobytes().decode("utf-8"))


def load_columns(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    """``(columns, meta)`` of a saved index. Never unpickles anything."""
    with np.load(path, allow_pickle=False) as z:
        cols = {k: z[k] for k in z.files if k != META}
        meta = json.loads(z[META].tobytes().decode("utf-8"))
    return cols, meta
