"""Write synthetic scenes as a nuScenes-format dataroot (``v1.0-mini`` tables, samples/, sweeps/, maps/).

Per scene: LiDAR sweeps at ``lidar_hz`` with every ``(sweeps_per_keyframe + 1)``-th one a keyframe,
six camera images per keyframe (cameras fire at their rig time offsets around the keyframe), one
annotation per object per keyframe; per location, once all scenes are built, the map expansion JSON
and the semantic-prior PNG of all its scenes. Every pose used for rendering is the rounded pose written to the
tables, so the tables are exactly the truth of the sensor data.
"""

from __future__ import annotations

import io
import json
import shutil
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from unim2ae.data.synthetic.camera import render
from unim2ae.data.synthetic.config import SyntheticConfig
from unim2ae.data.synthetic.expansion import expansion_json
from unim2ae.data.synthetic.lidar import noise_rng, scan
from unim2ae.data.synthetic.maps import SceneMap, map_json_path, semantic_prior_png
from unim2ae.data.synthetic.placement import GLOBAL_MARGIN, LOCATIONS, build_world
from unim2ae.data.synthetic.rig import CAMERAS, LIDAR, SensorSpec
from unim2ae.data.synthetic.tables import TABLES, fixed_tables, token, visibility_token, write_tables, yaw_quaternion
from unim2ae.data.synthetic.world import World
from unim2ae.geometry.transforms import rigid_matrix

BASE_TIMESTAMP_US = 1_577_836_800_000_000  # 2020-01-01 00:00 UTC; scene i starts i hours later
SCENE_SPACING_US = 3_600_000_000


@dataclass(frozen=True)
class DatasetSummary:
    scenes: int
    samples: int
    sweeps: int
    images: int
    annotations: int


def encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    """The JPEG bytes written for an ``(H, W, 3)`` uint8 image (deterministic encoder settings)."""
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def scene_start_us(index: int) -> int:
    return BASE_TIMESTAMP_US + index * SCENE_SPACING_US


def ego_record(world: World, t: float) -> tuple[list[float], list[float]]:
    """Rounded ego ``(translation, rotation)`` at scene time ``t`` (z = 0, yaw only, like nuScenes)."""
    x, y, yaw = world.ego_pose(t)
    return [round(float(x), 6), round(float(y), 6), 0.0], yaw_quaternion(float(yaw))


def points_in_boxes(xyz: np.ndarray, centres: np.ndarray, lwh: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """``(N, P)`` bool: point inside box (global frame; boxes rotate about z only)."""
    d = xyz[None, :, :] - centres[:, None, :]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    lx = c * d[..., 0] + s * d[..., 1]
    ly = -s * d[..., 0] + c * d[..., 1]
    return (
        (np.abs(lx) <= lwh[:, None, 0] / 2)
        & (np.abs(ly) <= lwh[:, None, 1] / 2)
        & (np.abs(d[..., 2]) <= lwh[:, None, 2] / 2)
    )


def annotation_boxes(world: World, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rounded annotation boxes at ``t``: centres (N, 3), sizes (N, 3) as (l, w, h), yaws (N,)."""
    centres, lwh, yaw = world.object_boxes(t)
    q = np.array([yaw_quaternion(float(a)) for a in yaw]).reshape(-1, 4)
    return np.round(centres, 4), lwh, 2 * np.arctan2(q[:, 3], q[:, 0])


def _calibrated(seed: int, index: int, spec: SensorSpec, image_size) -> dict:
    return {
        "token": token(seed, "calibrated_sensor", index, spec.channel),
        "sensor_token": token(seed, "sensor", spec.channel),
        "translation": list(spec.translation),
        "rotation": list(spec.rotation),
        "camera_intrinsic": spec.intrinsics(image_size).tolist() if spec.modality == "camera" else [],
    }


def _link(records: list[dict]) -> None:
    for a, b in zip(records[:-1], records[1:]):
        a["next"], b["prev"] = b["token"], a["token"]


def write_scene(
    out: Path,
    cfg: SyntheticConfig,
    index: int,
    tables: dict[str, list[dict]],
    progress: Callable[[str], None] | None = None,
) -> SceneMapRecord:
    """Simulate scene ``index`` and append its records to ``tables`` (files are written under ``out``).

    Returns what the location's map needs (written by :func:`write_maps` once every scene is built).
    """
    seed = cfg.seed
    world = build_world(cfg, index)
    t0_us = scene_start_us(index)
    logfile = f"synth-s{seed}-{index:03d}"
    log_token = token(seed, "log", index)
    tables["log"].append(
        {
            "token": log_token,
            "logfile": logfile,
            "vehicle": "synth",
            "date_captured": "2020-01-01",
            "location": world.location,
        }
    )
    size = cfg.camera.image_size
    cs = {s.channel: _calibrated(seed, index, s, size) for s in (*CAMERAS, LIDAR)}
    tables["calibrated_sensor"] += list(cs.values())

    timeline = cfg.lidar_timeline()
    per = cfg.sweeps_per_keyframe + 1
    m = cfg.samples_per_scene
    samples = [
        {
            "token": token(seed, "sample", index, k),
            "timestamp": t0_us + timeline[k * per + per - 1][0],
            "prev": "",
            "next": "",
            "scene_token": token(seed, "scene", index),
        }
        for k in range(m)
    ]
    _link(samples)
    tables["sample"] += samples
    n_obj = len(world.objects)
    visible = np.zeros((m, n_obj))
    silhouette = np.zeros((m, n_obj))
    num_pts = np.zeros((m, n_obj), dtype=np.int64)
    lidar2ego = LIDAR.sensor2ego()

    def add_sample_data(channel, ts, key, k, filename, fileformat, w, h, translation, rotation, chain):
        sd_token = token(seed, "sample_data", index, channel, ts)
        tables["ego_pose"].append(
            {"token": sd_token, "timestamp": ts, "rotation": rotation, "translation": translation}
        )
        rec = {
            "token": sd_token,
            "sample_token": samples[k]["token"],
            "ego_pose_token": sd_token,
            "calibrated_sensor_token": cs[channel]["token"],
            "timestamp": ts,
            "fileformat": fileformat,
            "is_key_frame": key,
            "height": h,
            "width": w,
            "filename": filename,
            "prev": "",
            "next": "",
        }
        chain.append(rec)

    lidar_chain: list[dict] = []
    for i, (off_us, key) in enumerate(timeline):
        ts = t0_us + off_us
        t = off_us / 1e6
        translation, rotation = ego_record(world, t)
        s2g = rigid_matrix(translation, rotation) @ lidar2ego
        sweep = scan(world, s2g, t, cfg.lidar, noise_rng(seed, index, ts))
        folder = "samples" if key is not None else "sweeps"
        filename = f"{folder}/LIDAR_TOP/{logfile}__LIDAR_TOP__{ts}.pcd.bin"
        path = out / filename
        path.parent.mkdir(parents=True, exist_ok=True)
        sweep.points.astype("<f4").tofile(path)
        k = key if key is not None else i // per
        add_sample_data("LIDAR_TOP", ts, key is not None, k, filename, "pcd", 0, 0, translation, rotation, lidar_chain)
        if key is not None:
            centres, lwh, yaw = annotation_boxes(world, t)
            xyz = sweep.points[:, :3].astype(np.float64) @ s2g[:3, :3].T + s2g[:3, 3]
            if n_obj and len(xyz):
                num_pts[key] = points_in_boxes(xyz, centres, lwh, yaw).sum(1)
    _link(lidar_chain)
    tables["sample_data"] += lidar_chain

    for cam in CAMERAS:
        chain: list[dict] = []
        k_mat = np.asarray(cs[cam.channel]["camera_intrinsic"])
        for k in range(m):
            ts = samples[k]["timestamp"] + cam.time_offset_us
            t = (ts - t0_us) / 1e6
            translation, rotation = ego_record(world, t)
            c2g = rigid_matrix(translation, rotation) @ cam.sensor2ego()
            frame = render(world, c2g, k_mat, size, t, cfg.camera.far)
            filename = f"samples/{cam.channel}/{logfile}__{cam.channel}__{ts}.jpg"
            path = out / filename
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(encode_jpeg(frame.rgb, cfg.camera.jpeg_quality))
            add_sample_data(cam.channel, ts, True, k, filename, "jpg", size[0], size[1], translation, rotation, chain)
            bodies, counts = np.unique(frame.body, return_counts=True)
            for b, c in zip(bodies.tolist(), counts.tolist()):
                if b >= world.first_object_body:
                    visible[k, b - world.first_object_body] += c
            for b, c in frame.silhouette.items():
                if b >= world.first_object_body:
                    silhouette[k, b - world.first_object_body] += c
        if progress:
            progress(f"scene {index}: {cam.channel}")
        _link(chain)
        tables["sample_data"] += chain

    cat_token = {c: token(seed, "category", c) for c in {o.category for o in world.objects}}
    boxes = [annotation_boxes(world, (samples[k]["timestamp"] - t0_us) / 1e6) for k in range(m)]
    for j, obj in enumerate(world.objects):
        inst = token(seed, "instance", index, j)
        anns = []
        for k in range(m):
            centres, lwh, yaw = boxes[k]
            frac = visible[k, j] / silhouette[k, j] if silhouette[k, j] else 0.0
            anns.append(
                {
                    "token": token(seed, "sample_annotation", index, k, j),
                    "sample_token": samples[k]["token"],
                    "instance_token": inst,
                    "visibility_token": visibility_token(frac),
                    "attribute_tokens": [token(seed, "attribute", obj.attribute)] if obj.attribute else [],
                    "translation": [float(v) for v in centres[j]],
                    "size": [float(lwh[j, 1]), float(lwh[j, 0]), float(lwh[j, 2])],
                    "rotation": yaw_quaternion(float(yaw[j])),
                    "prev": "",
                    "next": "",
                    "num_lidar_pts": int(num_pts[k, j]),
                    "num_radar_pts": 0,
                }
            )
        _link(anns)
        tables["sample_annotation"] += anns
        tables["instance"].append(
            {
                "token": inst,
                "category_token": cat_token[obj.category],
                "nbr_annotations": m,
                "first_annotation_token": anns[0]["token"],
                "last_annotation_token": anns[-1]["token"],
            }
        )
    tables["scene"].append(
        {
            "token": token(seed, "scene", index),
            "log_token": log_token,
            "nbr_samples": m,
            "first_sample_token": samples[0]["token"],
            "last_sample_token": samples[-1]["token"],
            "name": f"synthetic-{index:04d}",
            "description": f"synthetic {world.layout.kind} road, {n_obj} objects, seed {seed}",
        }
    )
    return SceneMapRecord(index, world.location, log_token, world.scene_map, world.bounds)


@dataclass(frozen=True)
class SceneMapRecord:
    """A written scene's part of its location's map."""

    index: int
    location: str
    log_token: str
    scene_map: SceneMap
    bounds: tuple[float, float, float, float]


def write_maps(out: Path, seed: int, scenes: list[SceneMapRecord], tables: dict[str, list[dict]]) -> None:
    """Per location (in ``LOCATIONS`` order): the map expansion JSON, the semantic-prior PNG and its
    ``map`` record (``log_tokens`` = the logs of the location's scenes, as in nuScenes)."""
    (out / "maps").mkdir(parents=True, exist_ok=True)
    for location in LOCATIONS:
        here = [s for s in scenes if s.location == location]
        if not here:
            continue
        edge = (
            max(s.bounds[2] for s in here) + GLOBAL_MARGIN,
            max(s.bounds[3] for s in here) + GLOBAL_MARGIN,
        )
        map_token = token(seed, "map", location)
        map_png = f"maps/{map_token}.png"
        semantic_prior_png([s.scene_map for s in here], edge).save(out / map_png, format="PNG")
        path = map_json_path(out, location)
        path.parent.mkdir(parents=True, exist_ok=True)
        doc = expansion_json(location, [(s.index, s.scene_map) for s in here], edge, seed)
        path.write_text(json.dumps(doc, separators=(",", ":")) + "\n")
        tables["map"].append(
            {
                "category": "semantic_prior",
                "token": map_token,
                "filename": map_png,
                "log_tokens": [s.log_token for s in here],
            }
        )


@contextmanager
def _single_threaded():
    """The ray casting is many small tensor ops: one thread is faster than a contended pool."""
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(prev)


OUTPUT_DIRS = ("samples", "sweeps", "maps")
GENERATOR_FILE = "synthetic.json"  # beside the tables: what wrote the dataroot, with the world's switches


def generator_record(root: Path) -> dict:
    """The ``synthetic.json`` of a dataroot ``write_dataset`` wrote (``{}`` for one without it: an older
    synthetic dataroot, which is a flat world, or a real one)."""
    path = Path(root) / GENERATOR_FILE
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e


def write_dataset(
    out: Path, cfg: SyntheticConfig, progress: Callable[[str], None] | None = None, overwrite: bool = False
) -> DatasetSummary:
    """Write ``cfg.scenes`` scenes under ``out`` as a nuScenes ``cfg.version`` dataroot.

    An existing dataroot (``out/<version>`` present) is refused unless ``overwrite``, which first
    removes ``out/<version>``, ``out/samples``, ``out/sweeps``, ``out/maps`` and ``out/synthetic.json`` (nothing
    else). ``out/synthetic.json`` records the generator's settings (:func:`generator_record`).
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"{out}: exists and is not a directory")
    if (out / cfg.version).exists():
        if not overwrite:
            raise FileExistsError(f"{out / cfg.version}: a dataset is already there (use overwrite / --overwrite)")
        for name in (cfg.version, *OUTPUT_DIRS):
            if (out / name).is_dir():
                shutil.rmtree(out / name)
        (out / GENERATOR_FILE).unlink(missing_ok=True)
    with _single_threaded():
        return _write_dataset(out, cfg, progress)


def _write_dataset(out: Path, cfg: SyntheticConfig, progress: Callable[[str], None] | None) -> DatasetSummary:
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"{out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    fixed = fixed_tables(cfg.seed)
    tables: dict[str, list[dict]] = {name: fixed.get(name, []) for name in TABLES}
    written = []
    for i in range(cfg.scenes):
        written.append(write_scene(out, cfg, i, tables, progress))
        if progress:
            progress(f"scene {i} done")
    write_maps(out, cfg.seed, written, tables)
    write_tables(out / cfg.version, tables)
    record = {"generator": "unim2ae make-demo-data", "version": cfg.version, "seed": cfg.seed, "scenes": cfg.scenes,
              "samples_per_scene": cfg.samples_per_scene, "walkway_height": cfg.walkway_height,
              "image_size": list(cfg.camera.image_size), "azimuth_steps": cfg.lidar.azimuth_steps}
    (out / GENERATOR_FILE).write_text(json.dumps(record, indent=1) + "\n")
    sd = tables["sample_data"]
    return DatasetSummary(
        scenes=cfg.scenes,
        samples=len(tables["sample"]),
        sweeps=sum(1 for r in sd if r["fileformat"] == "pcd"),
        images=sum(1 for r in sd if r["fileformat"] == "jpg"),
        annotations=len(tables["sample_annotation"]),
    )
