"""Index of a nuScenes-format dataroot: one typed record per keyframe, cached on disk.

Built once through ``nuscenes-devkit`` (``NuScenes(version, dataroot)``), then read back from a JSON
cache keyed by dataroot + version + ``max_sweeps`` and invalidated when any table file of the version
folder changes (name, size and mtime fingerprint).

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

import hashlib
import json
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from unim2ae.data.errors import DataError
from unim2ae.geometry.transforms import intrinsics_4x4, invert_rigid, rigid_matrix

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
CACHE_FORMAT = 1


def _frozen(a, shape: tuple[int, ...]) -> np.ndarray:
    out = np.array(a, dtype=np.float64).reshape(shape)
    out.flags.writeable = False
    return out


# ---- records ---------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class SweepRecord:
    """One previous (non-key) LiDAR frame of a keyframe.

    Attributes:
        path: absolute path of the ``.pcd.bin``.
        sweep2lidar: ``(4, 4)`` float64, sweep LiDAR -> key LiDAR.
        time_lag: ``t_key - t_sweep`` in seconds (>= 0).
    """

    token: str
    path: str
    timestamp_us: int
    sweep2lidar: np.ndarray
    time_lag: float


@dataclass(frozen=True, eq=False)
class CameraRecord:
    """One camera image of a keyframe, calibrated against the key LiDAR.

    Attributes:
        intrinsics: ``(3, 3)`` float64 camera matrix of the original ``width x height`` image.
        lidar2cam: ``(4, 4)`` float64 key LiDAR -> camera (ego motion between timestamps included).
    """

    name: str
    token: str
    path: str
    timestamp_us: int
    width: int
    height: int
    intrinsics: np.ndarray
    lidar2cam: np.ndarray

    @property
    def lidar2img(self) -> np.ndarray:
        """``(4, 4)`` un-augmented LiDAR -> ``(u*d, v*d, d, 1)`` on the original image."""
        return intrinsics_4x4(self.intrinsics) @ self.lidar2cam


@dataclass(frozen=True, eq=False)
class BoxRecord:
    """One annotated box in the key LiDAR frame (conventions in the module docstring)."""

    token: str
    category_name: str
    class_name: str | None
    label: int
    center: np.ndarray
    size_lwh: np.ndarray
    yaw: float
    velocity: np.ndarray
    num_lidar_pts: int
    num_radar_pts: int


@dataclass(frozen=True, eq=False)
class KeyframeRecord:
    """One keyframe (nuScenes ``sample``): key LiDAR, sweeps (most recent first), cameras, boxes.

    ``cameras`` follows :data:`CAMERAS`; ``sweeps`` holds at most the index's ``max_sweeps``.
    """

    token: str
    scene_token: str
    scene_name: str
    timestamp_us: int
    lidar_token: str
    lidar_path: str
    lidar2ego: np.ndarray
    ego2global: np.ndarray
    sweeps: tuple[SweepRecord, ...]
    cameras: tuple[CameraRecord, ...]
    boxes: tuple[BoxRecord, ...]

    def camera(self, name: str) -> CameraRecord:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise KeyError(f"keyframe {self.token} has no camera {name}")


# ---- JSON (de)serialisation; paths are stored relative to the dataroot --------------------------
def _rel(path: str, root: Path) -> str:
    return os.path.relpath(path, root)


def _keyframe_to_json(k: KeyframeRecord, root: Path) -> dict:
    return {
        "token": k.token,
        "scene_token": k.scene_token,
        "scene_name": k.scene_name,
        "timestamp_us": k.timestamp_us,
        "lidar_token": k.lidar_token,
        "lidar_path": _rel(k.lidar_path, root),
        "lidar2ego": k.lidar2ego.tolist(),
        "ego2global": k.ego2global.tolist(),
        "sweeps": [
            {
                "token": s.token,
                "path": _rel(s.path, root),
                "timestamp_us": s.timestamp_us,
                "sweep2lidar": s.sweep2lidar.tolist(),
                "time_lag": s.time_lag,
            }
            for s in k.sweeps
        ],
        "cameras": [
            {
                "name": c.name,
                "token": c.token,
                "path": _rel(c.path, root),
                "timestamp_us": c.timestamp_us,
                "width": c.width,
                "height": c.height,
                "intrinsics": c.intrinsics.tolist(),
                "lidar2cam": c.lidar2cam.tolist(),
            }
            for c in k.cameras
        ],
        "boxes": [
            {
                "token": b.token,
                "category_name": b.category_name,
                "class_name": b.class_name,
                "label": b.label,
                "center": b.center.tolist(),
                "size_lwh": b.size_lwh.tolist(),
                "yaw": b.yaw,
                # JSON has no NaN: unknown velocity components are stored as null.
                "velocity": [None if not np.isfinite(v) else float(v) for v in b.velocity],
                "num_lidar_pts": b.num_lidar_pts,
                "num_radar_pts": b.num_radar_pts,
            }
            for b in k.boxes
        ],
    }


def _keyframe_from_json(d: dict, root: Path) -> KeyframeRecord:
    return KeyframeRecord(
        token=d["token"],
        scene_token=d["scene_token"],
        scene_name=d["scene_name"],
        timestamp_us=int(d["timestamp_us"]),
        lidar_token=d["lidar_token"],
        lidar_path=str(root / d["lidar_path"]),
        lidar2ego=_frozen(d["lidar2ego"], (4, 4)),
        ego2global=_frozen(d["ego2global"], (4, 4)),
        sweeps=tuple(
            SweepRecord(
                token=s["token"],
                path=str(root / s["path"]),
                timestamp_us=int(s["timestamp_us"]),
                sweep2lidar=_frozen(s["sweep2lidar"], (4, 4)),
                time_lag=float(s["time_lag"]),
            )
            for s in d["sweeps"]
        ),
        cameras=tuple(
            CameraRecord(
                name=c["name"],
                token=c["token"],
                path=str(root / c["path"]),
                timestamp_us=int(c["timestamp_us"]),
                width=int(c["width"]),
                height=int(c["height"]),
                intrinsics=_frozen(c["intrinsics"], (3, 3)),
                lidar2cam=_frozen(c["lidar2cam"], (4, 4)),
            )
            for c in d["cameras"]
        ),
        boxes=tuple(
            BoxRecord(
                token=b["token"],
                category_name=b["category_name"],
                class_name=b["class_name"],
                label=int(b["label"]),
                center=_frozen(b["center"], (3,)),
                size_lwh=_frozen(b["size_lwh"], (3,)),
                yaw=float(b["yaw"]),
                velocity=_frozen([np.nan if v is None else v for v in b["velocity"]], (2,)),
                num_lidar_pts=int(b["num_lidar_pts"]),
                num_radar_pts=int(b["num_radar_pts"]),
            )
            for b in d["boxes"]
        ),
    )


# ---- building from the devkit -------------------------------------------------------------------
def _pose(nusc, sample_data: dict) -> tuple[np.ndarray, np.ndarray]:
    """``(sensor2ego, ego2global)`` ``(4, 4)`` of one sample_data record."""
    cs = nusc.get("calibrated_sensor", sample_data["calibrated_sensor_token"])
    ep = nusc.get("ego_pose", sample_data["ego_pose_token"])
    return rigid_matrix(cs["translation"], cs["rotation"]), rigid_matrix(ep["translation"], ep["rotation"])


def _sweeps(nusc, lidar_sd: dict, global2lidar: np.ndarray, root: Path, max_sweeps: int) -> tuple[SweepRecord, ...]:
    """Follow the ``prev`` links of the key LIDAR_TOP sample_data (most recent first)."""
    out = []
    sd = lidar_sd
    while len(out) < max_sweeps and sd["prev"]:
        sd = nusc.get("sample_data", sd["prev"])
        s2e, e2g = _pose(nusc, sd)
        out.append(
            SweepRecord(
                token=sd["token"],
                path=str(root / sd["filename"]),
                timestamp_us=int(sd["timestamp"]),
                sweep2lidar=_frozen(global2lidar @ e2g @ s2e, (4, 4)),
                time_lag=(int(lidar_sd["timestamp"]) - int(sd["timestamp"])) * 1e-6,
            )
        )
    return tuple(out)


def _cameras(nusc, sample: dict, lidar2global: np.ndarray, root: Path) -> tuple[CameraRecord, ...]:
    out = []
    for name in CAMERAS:
        if name not in sample["data"]:
            raise DataError(root, f"sample {sample['token']} has no {name} image in the tables")
        sd = nusc.get("sample_data", sample["data"][name])
        cam2ego, e2g = _pose(nusc, sd)
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        k = np.asarray(cs["camera_intrinsic"], dtype=np.float64)
        if k.shape != (3, 3):
            raise DataError(root / sd["filename"], f"calibrated_sensor {cs['token']} has no 3x3 camera_intrinsic")
        lidar2cam = invert_rigid(cam2ego) @ invert_rigid(e2g) @ lidar2global
        out.append(
            CameraRecord(
                name=name,
                token=sd["token"],
                path=str(root / sd["filename"]),
                timestamp_us=int(sd["timestamp"]),
                width=int(sd["width"]),
                height=int(sd["height"]),
                intrinsics=_frozen(k, (3, 3)),
                lidar2cam=_frozen(lidar2cam, (4, 4)),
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
                center=_frozen(box.center, (3,)),
                size_lwh=_frozen([l, w, h], (3,)),
                yaw=float(box.orientation.yaw_pitch_roll[0]),
                velocity=_frozen(v_lidar[:2], (2,)),
                num_lidar_pts=int(ann["num_lidar_pts"]),
                num_radar_pts=int(ann["num_radar_pts"]),
            )
        )
    return tuple(out)


def keyframes_from_devkit(nusc, root: Path, max_sweeps: int) -> list[KeyframeRecord]:
    """Every sample of a loaded ``NuScenes`` as a :class:`KeyframeRecord`, sorted by timestamp."""
    scenes = {s["token"]: s["name"] for s in nusc.scene}
    out = []
    for sample in nusc.sample:
        if LIDAR not in sample["data"]:
            raise DataError(root, f"sample {sample['token']} has no {LIDAR} sample_data")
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
                lidar2ego=_frozen(lidar2ego, (4, 4)),
                ego2global=_frozen(ego2global, (4, 4)),
                sweeps=_sweeps(nusc, lidar_sd, invert_rigid(lidar2global), root, max_sweeps),
                cameras=_cameras(nusc, sample, lidar2global, root),
                boxes=_boxes(nusc, sample, lidar2ego, ego2global),
            )
        )
    out.sort(key=lambda k: (k.timestamp_us, k.token))
    return out


def official_splits() -> dict[str, tuple[str, ...]]:
    """The official scene-name lists (:data:`SPLITS`) from ``nuscenes.utils.splits``."""
    from nuscenes.utils.splits import create_splits_scenes

    scenes = create_splits_scenes(verbose=False)
    return {name: tuple(scenes[name]) for name in SPLITS}


# ---- cache ------------------------------------------------------------------------------------
def table_fingerprint(version_dir: Path) -> list[list]:
    """``[name, size, mtime_ns]`` of every table file; any change invalidates the cached index."""
    return [[p.name, p.stat().st_size, p.stat().st_mtime_ns] for p in sorted(version_dir.glob("*.json"))]


def default_cache_dir(dataroot: Path) -> Path:
    """``<dataroot>/.unim2ae_cache`` when the dataroot is writable, else ``$XDG_CACHE_HOME/unim2ae``."""
    if os.access(dataroot, os.W_OK):
        return dataroot / ".unim2ae_cache"
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "unim2ae"


def cache_path(cache_dir: Path, dataroot: Path, version: str, max_sweeps: int) -> Path:
    key = hashlib.sha1(f"{dataroot}|{version}|{max_sweeps}|{CACHE_FORMAT}".encode()).hexdigest()[:16]
    return cache_dir / f"index-{version}-{key}.json"


def _write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


# ---- the index --------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class NuScenesIndex:
    """All keyframes of one dataroot + version.

    Attributes:
        dataroot: absolute path of the dataroot.
        keyframes: every sample, sorted by timestamp.
        splits: official split name -> scene names (``SPLITS``); scenes of this dataroot that are in
            no official split are reachable through :meth:`select` with ``scenes=``.
    """

    dataroot: str
    version: str
    max_sweeps: int
    keyframes: tuple[KeyframeRecord, ...]
    splits: dict[str, tuple[str, ...]] = field(default_factory=dict)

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
            cache_dir: where the JSON cache lives (default :func:`default_cache_dir`).
        Raises:
            DataError: the dataroot or its version folder is missing, or the devkit cannot load it.
        """
        root = Path(dataroot).expanduser().resolve()
        version_dir = root / version
        if not root.is_dir():
            raise DataError(root, "dataroot does not exist or is not a folder")
        if not version_dir.is_dir():
            raise DataError(version_dir, f"version folder '{version}' not found in the dataroot")
        if max_sweeps < 0:
            raise ValueError(f"max_sweeps must be >= 0, got {max_sweeps}")
        fingerprint = table_fingerprint(version_dir)
        cache_file = cache_path(Path(cache_dir) if cache_dir else default_cache_dir(root), root, version, max_sweeps)
        if use_cache and cache_file.is_file():
            try:
                cached = json.loads(cache_file.read_text())
            except (OSError, json.JSONDecodeError):
                cached = None  # an unreadable cache is rebuilt, never trusted
            if cached and cached.get("format") == CACHE_FORMAT and cached.get("fingerprint") == fingerprint:
                return cls._from_json(cached, root)
        index = cls.from_devkit(root, version, max_sweeps)
        if use_cache:
            payload = index._to_json()
            payload["fingerprint"] = fingerprint
            try:
                _write_atomic(cache_file, json.dumps(payload))
            except OSError:
                pass  # a read-only cache location only costs a rebuild next time
        return index

    @classmethod
    def from_devkit(cls, dataroot: str | Path, version: str, max_sweeps: int = 10) -> NuScenesIndex:
        """Build without the cache (loads every table through ``nuscenes-devkit``)."""
        from nuscenes.nuscenes import NuScenes

        root = Path(dataroot).expanduser().resolve()
        version_dir = root / version
        if not version_dir.is_dir():
            raise DataError(version_dir, f"version folder '{version}' not found in the dataroot")
        try:
            nusc = NuScenes(version=version, dataroot=str(root), verbose=False)
        except (AssertionError, FileNotFoundError, KeyError, json.JSONDecodeError) as e:
            raise DataError(version_dir, f"nuscenes-devkit cannot load the tables: {type(e).__name__}: {e}") from e
        keyframes = keyframes_from_devkit(nusc, root, max_sweeps)
        return cls(str(root), version, max_sweeps, tuple(keyframes), official_splits())

    # ---- queries ----
    def __len__(self) -> int:
        return len(self.keyframes)

    def by_token(self, token: str) -> KeyframeRecord:
        for k in self.keyframes:
            if k.token == token:
                return k
        raise KeyError(f"no keyframe {token} in {self.dataroot} {self.version}")

    @property
    def scene_names(self) -> tuple[str, ...]:
        """Scene names present in this dataroot, in keyframe order."""
        return tuple(dict.fromkeys(k.scene_name for k in self.keyframes))

    def select(self, split: str | None = None, scenes: Iterable[str] | None = None) -> list[KeyframeRecord]:
        """Keyframes of an official split (``SPLITS``) and/or of the given scene names; both None: all."""
        keep = None
        if split is not None:
            if split not in self.splits:
                raise KeyError(f"unknown split '{split}'; known: {sorted(self.splits)}")
            keep = set(self.splits[split])
        if scenes is not None:
            names = set(scenes)
            keep = names if keep is None else keep & names
        return [k for k in self.keyframes if keep is None or k.scene_name in keep]

    # ---- JSON ----
    def _to_json(self) -> dict:
        root = Path(self.dataroot)
        return {
            "format": CACHE_FORMAT,
            "dataroot": self.dataroot,
            "version": self.version,
            "max_sweeps": self.max_sweeps,
            "splits": {k: list(v) for k, v in self.splits.items()},
            "keyframes": [_keyframe_to_json(k, root) for k in self.keyframes],
        }

    @classmethod
    def _from_json(cls, d: dict, root: Path) -> NuScenesIndex:
        return cls(
            dataroot=str(root),
            version=d["version"],
            max_sweeps=int(d["max_sweeps"]),
            keyframes=tuple(_keyframe_from_json(k, root) for k in d["keyframes"]),
            splits={k: tuple(v) for k, v in d["splits"].items()},
        )
