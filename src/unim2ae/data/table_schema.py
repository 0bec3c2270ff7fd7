"""The nuScenes table schema this project relies on: required fields per table and their types.

Only the fields that the index (:mod:`unim2ae.data.nuscenes`) or ``nuscenes-devkit`` read are
required; other fields are ignored. Each field kind is a pure check ``value -> why it is wrong``
(``None`` when it is fine). References between tables are of two kinds:

- ``REFS``: a foreign key the index needs (``sample_data.sample_token``); a token that is not in
  the target table is a problem;
- ``LINKS``: a ``prev``/``next``-style link (``""`` = none). A dangling link is tolerated (a subset
  of a larger release): the chain ends there; it is counted as a note, not a problem.
"""

from __future__ import annotations

import math
from collections.abc import Callable

# The tables nuscenes-devkit loads (NuScenes.table_names), in its order.
TABLES = (
    "category",
    "attribute",
    "visibility",
    "instance",
    "sensor",
    "calibrated_sensor",
    "ego_pose",
    "log",
    "scene",
    "sample",
    "sample_data",
    "sample_annotation",
    "map",
)
# | |q| - 1 | allowed for a stored rotation quaternion (rotations are normalised before use; this
# catches zero, garbage and unnormalised-by-mistake quaternions, not float32 rounding).
QUAT_TOL = 1e-3
MODALITIES = ("camera", "lidar", "radar")

Check = Callable[[object], "str | None"]


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _show(v) -> str:
    text = repr(v)
    return text if len(text) <= 80 else text[:77] + "..."


def token(v) -> str | None:
    return None if isinstance(v, str) and v else f"{_show(v)} is not a non-empty string token"


def text(v) -> str | None:
    return None if isinstance(v, str) else f"{_show(v)} is not a string"


def filename(v) -> str | None:
    return None if isinstance(v, str) and v.strip() else f"{_show(v)} is not a non-empty file name"


def link(v) -> str | None:
    return None if isinstance(v, str) else f"{_show(v)} is not a token string ('' for none)"


def integer(v) -> str | None:
    return None if _is_int(v) else f"{_show(v)} is not an integer"


def count(v) -> str | None:
    return None if _is_int(v) and v >= 0 else f"{_show(v)} is not a non-negative integer"


def boolean(v) -> str | None:
    return None if isinstance(v, bool) else f"{_show(v)} is not true or false"


def modality(v) -> str | None:
    return None if v in MODALITIES else f"{_show(v)} is not one of {', '.join(MODALITIES)}"


def _numbers(v, n: int) -> str | None:
    if not isinstance(v, list) or len(v) != n or not all(_is_number(x) for x in v):
        return f"{_show(v)} is not a list of {n} numbers"
    if not all(math.isfinite(x) for x in v):
        return f"{_show(v)} has NaN or infinite values"
    return None


def vec3(v) -> str | None:
    return _numbers(v, 3)


def size3(v) -> str | None:
    if (why := _numbers(v, 3)) is not None:
        return why
    return None if all(x > 0 for x in v) else f"{_show(v)} has a non-positive size"


def quaternion(v) -> str | None:
    if (why := _numbers(v, 4)) is not None:
        return why
    norm = math.sqrt(sum(float(x) * float(x) for x in v))
    if abs(norm - 1.0) > QUAT_TOL:
        return f"{_show(v)} has norm {norm:.6g}, not a unit quaternion (tolerance {QUAT_TOL})"
    return None


def intrinsic(v) -> str | None:
    """``[]`` (LiDAR, radar) or a 3x3 matrix of finite numbers (cameras; checked further by sensor)."""
    if v == []:
        return None
    if not isinstance(v, list) or len(v) != 3 or any(_numbers(r, 3) is not None for r in v):
        return f"{_show(v)} is neither [] nor a 3x3 matrix of finite numbers"
    return None


def token_list(v) -> str | None:
    if not isinstance(v, list) or not all(isinstance(t, str) and t for t in v):
        return f"{_show(v)} is not a list of token strings"
    return None


SCHEMA: dict[str, dict[str, Check]] = {
    "category": {"token": token, "name": text},
    "attribute": {"token": token, "name": text},
    "visibility": {"token": token},
    "instance": {"token": token, "category_token": token},
    "sensor": {"token": token, "channel": text, "modality": modality},
    "calibrated_sensor": {
        "token": token,
        "sensor_token": token,
        "translation": vec3,
        "rotation": quaternion,
        "camera_intrinsic": intrinsic,
    },
    "ego_pose": {"token": token, "timestamp": integer, "translation": vec3, "rotation": quaternion},
    "log": {"token": token, "location": text},
    "scene": {"token": token, "name": text, "log_token": token, "first_sample_token": link, "last_sample_token": link},
    "sample": {"token": token, "timestamp": integer, "scene_token": token, "prev": link, "next": link},
    "sample_data": {
        "token": token,
        "sample_token": token,
        "ego_pose_token": token,
        "calibrated_sensor_token": token,
        "timestamp": integer,
        "is_key_frame": boolean,
        "width": count,
        "height": count,
        "filename": filename,
        "prev": link,
        "next": link,
    },
    "sample_annotation": {
        "token": token,
        "sample_token": token,
        "instance_token": token,
        "translation": vec3,
        "size": size3,
        "rotation": quaternion,
        "num_lidar_pts": count,
        "num_radar_pts": count,
        "prev": link,
        "next": link,
    },
    "map": {"token": token, "log_tokens": token_list, "filename": filename},
}

# (table, field) -> the table its token must be in
REFS: dict[tuple[str, str], str] = {
    ("instance", "category_token"): "category",
    ("calibrated_sensor", "sensor_token"): "sensor",
    ("scene", "log_token"): "log",
    ("sample", "scene_token"): "scene",
    ("sample_data", "sample_token"): "sample",
    ("sample_data", "ego_pose_token"): "ego_pose",
    ("sample_data", "calibrated_sensor_token"): "calibrated_sensor",
    ("sample_annotation", "sample_token"): "sample",
    ("sample_annotation", "instance_token"): "instance",
}
# (table, field) -> the table a non-empty link must point into (dangling: tolerated, counted)
LINKS: dict[tuple[str, str], str] = {
    ("scene", "first_sample_token"): "sample",
    ("scene", "last_sample_token"): "sample",
    ("sample", "prev"): "sample",
    ("sample", "next"): "sample",
    ("sample_data", "prev"): "sample_data",
    ("sample_data", "next"): "sample_data",
    ("sample_annotation", "prev"): "sample_annotation",
    ("sample_annotation", "next"): "sample_annotation",
}
