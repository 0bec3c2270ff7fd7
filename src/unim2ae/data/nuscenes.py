"""Index of a nuScenes-format dataroot: one typed record per keyframe, cached on disk.

Built once: the tables are read and validated first (:mod:`unim2ae.data.tables`: an unsound table
folder is one :class:`~unim2ae.data.errors.TableError` listing every problem, before the devkit sees
it), dangling ``prev``/``next`` links of a subset dataroot are cut (chains end there, counted and
logged once), then ``nuscenes-devkit`` indexes the parsed tables. The result is stored as numpy
columns (:mod:`unim2ae.data.index_table`) in a pickle-free ``.npz`` cache keyed on the content of
the table files (:mod:`unim2ae.data.index_cache`), in the user cache directory. The records
themselves are in :mod:`unim2ae.data.records`.

Frames (a matrix ``a2b`` maps homogeneous points of frame ``a`` to frame ``b``):
- every point, box and matrix of a keyframe is in its **key LiDAR frame** (LIDAR_TOP at the key time);
- ``sweep2lidar``: sweep LiDAR -> ego(t_sweep) -> global -> ego(t_key) -> key LiDAR;
- ``lidar2cam``: key LiDAR -> ego(t_lidar) -> global -> ego(t_cam) -> camera (the BEVFusion/mmdet3d
  info-file chain, so the ego motion between the LiDAR and camera timestamps is compensated).

Boxes: ``center`` is the box centre (not the bottom), ``size_lwh`` = (length, width, height)
(nuScenes tables store ``[w, l, h]``), ``yaw`` = ``Box.orientation.yaw_pitch_roll[0]`` of the devkit
box in the LiDAR frame (the mmdet3d >= 1.0 convention, counter-clockwise from +x), ``velocity`` =
``(vx, vy)`` in m/s in the LiDAR frame, NaN where the devkit cannot compute it (no neighbouring
annotation). ``label`` indexes :data:`CLASSES` through the mmdet3d category mapping; categories
outside the 10 detection classes are kept with ``label = IGNORE_LABEL (-1)`` and ``class_name None``.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from unim2ae.data.errors import DataError, TableError, TableProblem
from unim2ae.data.index_cache import cache_path, default_cache_dir, tables_digest
from unim2ae.data.index_table import KeyframeTable, columns_from_records, load_columns, load_meta, save_columns
from unim2ae.data.plausibility import time_lag_problem
from unim2ae.data.records import BoxRecord, CameraRecord, KeyframeRecord, SweepRecord, frozen_array
from unim2ae.data.sample_list import exclude_samples
from unim2ae.data.tables import check_tables, cut_dangling_links
from unim2ae.geometry.transforms import invert_rigid, rigid_matrix

LIDAR = "LIDAR_TOP"
# The camera order of the info files (reference §1.1); every per-camera tensor follows it.
CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
# The 10 nuScenes detection classes, in the mmdet3d / BEVFusion order.
CLASSES = (
    "car",
    "truck",
    "trailer",
    "bus",
    "construction_vehicle",
    "bicycle",
    "motorcycle",
    "pedestrian",
    "traffic_cone",
    "barrier",
)
# mmdet3d's NuScenesDataset.NameMapping: nuScenes category -> detection class.
CATEGORY_TO_CLASS = {
    "movable_object.barrier": "barrier",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}
IGNORE_LABEL = -1
# The official scene splits exposed by the index (nuscenes.utils.splits.create_splits_scenes).
SPLITS = ("train", "val", "test", "mini_train", "mini_val")
CACHE_FORMAT = 3
log = logging.getLogger("unim2ae.data")



# ---- building from the devkit -------------------------------------------------------------------
def _pose(nusc, sample_data: dict) -> tuple[np.ndarray, np.ndarray]:
    """``(sensor2ego, ego2global)`` ``(4, 4)`` of one sample_data record."""
    cs = nusc.get("calibrated_sensor", sample_data["calibrated_sensor_token"])
    ep = nusc.get("ego_pose", sample_data["ego_pose_token"])
    return rigid_matrix(cs["translation"], cs["rotation"]), rigid_matrix(ep["translation"], ep["rotation"])


def _sweeps(
    nusc, lidar_sd: dict, global2lidar: np.ndarray, root: Path, max_sweeps: int, problems: list[TableProblem]
) -> tuple[SweepRecord, ...]:
    """Follow the ``prev`` links of the key LIDAR_TOP sample_data (most recent first).

    A chain ends at an empty ``prev`` (dangling ones were cut before). A sweep whose time lag is
    implausible (:data:`~unim2ae.data.plausibility.MAX_TIME_LAG_S`) is added to ``problems``, blamed
    on its ``sample_data`` row's timestamp.
    """
    out = []
    sd = lidar_sd
    while len(out) < max_sweeps and sd["prev"]:
        sd = nusc.get("sample_data", sd["prev"])
        lag = (int(lidar_sd["timestamp"]) - int(sd["timestamp"])) * 1e-6
        if (why := time_lag_problem(lag)) is not None:
            problems.append(TableProblem(str(Path(nusc.table_root) / "sample_data.json"), "sample_data", sd["token"],
                                         "timestamp", f"sweep of key frame {lidar_sd['token']}: {why}"))
        s2e, e2g = _pose(nusc, sd)
        out.append(
            SweepRecord(
                token=sd["token"],
                path=str(root / sd["filename"]),
                timestamp_us=int(sd["timestamp"]),
                sweep2lidar=frozen_array(global2lidar @ e2g @ s2e, (4, 4)),
                time_lag=lag,
            )
        )
    return tuple(out)


def _cameras(nusc, sample: dict, lidar2global: np.ndarray, root: Path) -> tuple[CameraRecord, ...]:
    out = []
    for name in CAMERAS:
        if name not in sample["data"]:
            raise DataError(
                Path(nusc.table_root) / "sample_data.json", f"sample {sample['token']} has no key-frame {name} image"
            )
        sd = nusc.get("sample_data", sample["data"][name])
        cam2ego, e2g = _pose(nusc, sd)
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        k = np.asarray(cs["camera_intrinsic"], dtype=np.float64)
        if k.shape != (3, 3):
            raise DataError(
                Path(nusc.table_root) / "calibrated_sensor.json",
                f"calibrated_sensor {cs['token']} of {name} has no 3x3 camera_intrinsic",
            )
        lidar2cam = invert_rigid(cam2ego) @ invert_rigid(e2g) @ lidar2global
        out.append(
            CameraRecord(
                name=name,
                token=sd["token"],
                path=str(root / sd["filename"]),
                timestamp_us=int(sd["timestamp"]),
                width=int(sd["width"]),
                height=int(sd["height"]),
                intrinsics=frozen_array(k, (3, 3)),
                lidar2cam=frozen_array(lidar2cam, (4, 4)),
            )
        )
    return tuple(out)


def _boxes(nusc, sample: dict, lidar2ego: np.ndarray, ego2global: np.ndarray) -> tuple[BoxRecord, ...]:
    """Annotations in the key LiDAR frame, as the devkit's ``get_sample_data`` computes them."""
    from pyquaternion import Quaternion

    ego_q = Quaternion(matrix=ego2global[:3, :3])
    lidar_q = Quaternion(matrix=lidar2ego[:3, :3])
    # velocity is a direction: rotate only (global -> ego -> lidar).
    global2lidar_rot = lidar2ego[:3, :3].T @ ego2global[:3, :3].T
    out = []
    for token in sample["anns"]:
        ann = nusc.get("sample_annotation", token)
        box = nusc.get_box(token)
        box.translate(-ego2global[:3, 3])
        box.rotate(ego_q.inverse)
        box.translate(-lidar2ego[:3, 3])
        box.rotate(lidar_q.inverse)
        v_global = np.asarray(nusc.box_velocity(token), dtype=np.float64)
        v_global[2] = 0.0 if np.isfinite(v_global[:2]).all() else np.nan
        v_lidar = global2lidar_rot @ v_global
        w, l, h = box.wlh
        cls = CATEGORY_TO_CLASS.get(ann["category_name"])
        out.append(
            BoxRecord(
                token=token,
                category_name=ann["category_name"],
                class_name=cls,
                label=CLASSES.index(cls) if cls is not None else IGNORE_LABEL,
                center=frozen_array(box.center, (3,)),
                size_lwh=frozen_array([l, w, h], (3,)),
                yaw=float(box.orientation.yaw_pitch_roll[0]),
                velocity=frozen_array(v_lidar[:2], (2,)),
                num_lidar_pts=int(ann["num_lidar_pts"]),
                num_radar_pts=int(ann["num_radar_pts"]),
            )
        )
    return tuple(out)


def keyframes_from_devkit(nusc, root: Path, max_sweeps: int) -> list[KeyframeRecord]:
    """Every sample of a loaded ``NuScenes`` as a :class:`KeyframeRecord`, sorted by timestamp.

    Raises:
        TableError: a sweep's time lag is implausible (every such sweep listed).
    """
    scenes = {s["token"]: s["name"] for s in nusc.scene}
    out, problems = [], []
    for sample in nusc.sample:
        if LIDAR not in sample["data"]:
            raise DataError(
                Path(nusc.table_root) / "sample_data.json", f"sample {sample['token']} has no key-frame {LIDAR} sweep"
            )
        lidar_sd = nusc.get("sample_data", sample["data"][LIDAR])
        lidar2ego, ego2global = _pose(nusc, lidar_sd)
        lidar2global = ego2global @ lidar2ego
        out.append(
            KeyframeRecord(
                token=sample["token"],
                scene_token=sample["scene_token"],
                scene_name=scenes[sample["scene_token"]],
                timestamp_us=int(sample["timestamp"]),
                lidar_token=lidar_sd["token"],
                lidar_path=str(root / lidar_sd["filename"]),
                lidar2ego=frozen_array(lidar2ego, (4, 4)),
                ego2global=frozen_array(ego2global, (4, 4)),
                sweeps=_sweeps(nusc, lidar_sd, invert_rigid(lidar2global), root, max_sweeps, problems),
                cameras=_cameras(nusc, sample, lidar2global, root),
                boxes=_boxes(nusc, sample, lidar2ego, ego2global),
            )
        )
    if problems:
        raise TableError(nusc.table_root, problems)
    out.sort(key=lambda k: (k.timestamp_us, k.token))
    return out


def _preloaded_devkit(tables: dict[str, list[dict]], version: str, root: Path):
    """A ``NuScenes`` over already parsed (and validated) tables: the JSON is not read twice."""
    from nuscenes.nuscenes import NuScenes

    class PreloadedNuScenes(NuScenes):
        def __load_table__(self, table_name):  # noqa: N807 - the devkit's own method name
            if table_name in tables:
                return tables[table_name]
            return super().__load_table__(table_name)  # optional tables (lidarseg, ...)

    return PreloadedNuScenes(version=version, dataroot=str(root), verbose=False)


def load_tables(version_dir: Path, root: Path) -> tuple[dict[str, list[dict]], tuple[str, ...]]:
    """Read and validate the tables; ``(tables with dangling links cut, notes)``.

    Raises:
        TableError: any problem in the tables (all of them listed).
    """
    tables, report = check_tables(version_dir, root, required_channels=(LIDAR, *CAMERAS), camera_channels=CAMERAS)
    if report.problems:
        raise TableError(version_dir, report.problems)
    return cut_dangling_links(tables), tuple(report.notes())


def official_splits() -> dict[str, tuple[str, ...]]:
    """The official scene-name lists (:data:`SPLITS`) from ``nuscenes.utils.splits``."""
    from nuscenes.utils.splits import create_splits_scenes

    scenes = create_splits_scenes(verbose=False)
    return {name: tuple(scenes[name]) for name in SPLITS}


# ---- the index --------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class NuScenesIndex:
    """All keyframes of one dataroot + version.

    Attributes:
        dataroot: absolute path of the dataroot.
        keyframes: every sample, sorted by timestamp: a read-only sequence of
            :class:`KeyframeRecord` (built on access from shared numpy columns, see
            :mod:`unim2ae.data.index_table`).
        splits: official split name -> scene names (``SPLITS``); scenes of this dataroot that are in
            no official split are reachable through :meth:`select` with ``scenes=``.
        notes: what was tolerated while indexing (dangling links of a subset dataroot), one line each;
            logged once per :meth:`build`.
    """

    dataroot: str
    version: str
    max_sweeps: int
    keyframes: KeyframeTable
    splits: dict[str, tuple[str, ...]] = field(default_factory=dict)
    notes: tuple[str, ...] = ()

    @classmethod
    def build(
        cls,
        dataroot: str | Path,
        version: str,
        max_sweeps: int = 10,
        cache_dir: str | Path | None = None,
        use_cache: bool = True,
    ) -> NuScenesIndex:
        """Load the index from the cache, or build it through the devkit and cache it.

        Args:
            max_sweeps: previous LiDAR sweeps kept per keyframe (the info converter keeps 10; the
                dataset then uses ``DataConfig.num_sweeps`` of them).
            cache_dir: where the cache file lives (default :func:`default_cache_dir`: the user cache
                directory, never the dataroot).
            use_cache: read and write the cache (keyed on the tables' content).
        Raises:
            TableError: the tables are unsound (every problem listed).
            DataError: the dataroot or its version folder is missing or unreadable.
        """
        root = Path(dataroot).expanduser().resolve()
        version_dir = root / version
        if not root.is_dir():
            raise DataError(root, "dataroot does not exist or is not a folder")
        if not version_dir.is_dir():
            raise DataError(version_dir, f"version folder '{version}' not found in the dataroot")
        if max_sweeps < 0:
            raise ValueError(f"max_sweeps must be >= 0, got {max_sweeps}")
        if not use_cache:
            return cls._logged(cls.from_devkit(root, version, max_sweeps))
        digest = tables_digest(version_dir)
        cache_file = cache_path(Path(cache_dir) if cache_dir else default_cache_dir(), version, max_sweeps, digest,
                                CACHE_FORMAT)
        if cache_file.is_file():
            try:
                meta = load_meta(cache_file)
                if meta.get("format") == CACHE_FORMAT and meta.get("tables_sha256") == digest:
                    cols, meta = load_columns(cache_file)
                    return cls._logged(cls._from_columns(cols, meta, root, version))
            except (OSError, ValueError, KeyError, TypeError, json.JSONDecodeError):
                pass  # an unreadable cache is rebuilt, never trusted
        index = cls._logged(cls.from_devkit(root, version, max_sweeps))
        if tables_digest(version_dir) == digest:  # the tables did not change while indexing
            meta = {
                "format": CACHE_FORMAT,
                "version": version,
                "max_sweeps": max_sweeps,
                "splits": {k: list(v) for k, v in index.splits.items()},
                "notes": list(index.notes),
                "tables_sha256": digest,
            }
            try:
                save_columns(cache_file, index.keyframes.cols, meta)
            except OSError:
                pass  # a read-only cache location only costs a rebuild next time
        return index

    @classmethod
    def from_devkit(cls, dataroot: str | Path, version: str, max_sweeps: int = 10) -> NuScenesIndex:
        """Build without the cache: validate the tables (:func:`load_tables`), index them with the devkit.

        Raises:
            TableError: the tables are unsound (every problem listed).
        """
        root = Path(dataroot).expanduser().resolve()
        version_dir = root / version
        if not version_dir.is_dir():
            raise DataError(version_dir, f"version folder '{version}' not found in the dataroot")
        tables, notes = load_tables(version_dir, root)
        try:
            nusc = _preloaded_devkit(tables, version, root)
        except (AssertionError, FileNotFoundError, KeyError, IndexError, TypeError, ValueError) as e:
            # the validation above covers what the devkit reads; this is a safety net, never a traceback
            raise DataError(version_dir, f"nuscenes-devkit cannot load the tables: {type(e).__name__}: {e}") from e
        records = keyframes_from_devkit(nusc, root, max_sweeps)
        table = KeyframeTable(columns_from_records(records, root), root)
        return cls(str(root), version, max_sweeps, table, official_splits(), notes)

    @classmethod
    def _from_columns(cls, cols: dict[str, np.ndarray], meta: dict, root: Path, version: str) -> NuScenesIndex:
        splits = {k: tuple(v) for k, v in meta["splits"].items()}
        notes = tuple(str(n) for n in meta.get("notes", ()))
        return cls(str(root), version, int(meta["max_sweeps"]), KeyframeTable(cols, root), splits, notes)

    @staticmethod
    def _logged(index: NuScenesIndex) -> NuScenesIndex:
        for note in index.notes:
            log.warning("%s %s: %s", index.dataroot, index.version, note)
        return index

    # ---- queries ----
    def __len__(self) -> int:
        return len(self.keyframes)

    def by_token(self, token: str) -> KeyframeRecord:
        rows = np.flatnonzero(self.keyframes.cols["kf_token"] == token.encode("utf-8"))
        if len(rows) == 0:
            raise KeyError(f"no keyframe {token} in {self.dataroot} {self.version}")
        return self.keyframes[int(rows[0])]

    @property
    def scene_names(self) -> tuple[str, ...]:
        """Scene names present in this dataroot, in keyframe order."""
        return tuple(dict.fromkeys(self.keyframes.scene_names))

    def select(
        self, split: str | None = None, scenes: Iterable[str] | None = None, skip: Iterable[str] = ()
    ) -> KeyframeTable:
        """Keyframes of an official split (``SPLITS``) and/or of the given scene names; both None: all.

        Args:
            skip: sample tokens to leave out (``--skip-bad-samples``; see
                :func:`~unim2ae.data.sample_list.exclude_samples`: logged with the count, never silent).
        Returns a view (a sequence of :class:`KeyframeRecord`) sharing the index's columns.
        """
        skip = tuple(skip)
        if skip:
            return exclude_samples(self.select(split, scenes), skip, f"{self.dataroot} {self.version}")
        keep = None
        if split is not None:
            if split not in self.splits:
                raise KeyError(f"unknown split '{split}'; known: {sorted(self.splits)}")
            keep = set(self.splits[split])
        if scenes is not None:
            names = set(scenes)
            keep = names if keep is None else keep & names
        if keep is None:
            return self.keyframes
        return self.keyframes.where(np.array([n in keep for n in self.keyframes.scene_names], dtype=bool))
