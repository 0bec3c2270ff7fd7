"""Records of the 13 nuScenes tables, in the field order and formats of the real v1.0 tables.

Tokens are 32 hex digits hashed from the seed and the record's identity, so the same seed gives the
same tokens in any build order. Only the generator's own fixed strings go into the descriptions.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from unim2ae.data.synthetic.objects import CLASS_SPECS
from unim2ae.data.synthetic.rig import SENSORS

TABLES = (
    "attribute",
    "calibrated_sensor",
    "category",
    "ego_pose",
    "instance",
    "log",
    "map",
    "sample",
    "sample_annotation",
    "sample_data",
    "scene",
    "sensor",
    "visibility",
)
ATTRIBUTES = (
    ("vehicle.moving", "Vehicle is moving."),
    ("vehicle.stopped", "Vehicle is stationary with a driver, about to move."),
    ("vehicle.parked", "Vehicle is parked."),
    ("cycle.with_rider", "A cycle with a rider on it."),
    ("cycle.without_rider", "A cycle with nobody on it."),
    ("pedestrian.sitting_lying_down", "Pedestrian sitting or lying down."),
    ("pedestrian.standing", "Pedestrian standing still."),
    ("pedestrian.moving", "Pedestrian walking."),
)
VISIBILITY = (
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
)


def token(seed: int, *parts) -> str:
    """A 32-hex-digit token from the seed and the record's identity."""
    key = "/".join(str(p) for p in (seed, *parts))
    return hashlib.md5(f"unim2ae-synthetic:{key}".encode()).hexdigest()


def yaw_quaternion(yaw: float) -> list[float]:
    """Rotation about +z as a (w, x, y, z) quaternion (what nuScenes stores for boxes and ego poses)."""
    return [round(float(np.cos(yaw / 2)), 12), 0.0, 0.0, round(float(np.sin(yaw / 2)), 12)]


def visibility_token(fraction: float) -> str:
    """nuScenes visibility bin of the visible fraction of an object over all cameras."""
    return "1" if fraction < 0.4 else "2" if fraction < 0.6 else "3" if fraction < 0.8 else "4"


def fixed_tables(seed: int) -> dict[str, list[dict]]:
    """attribute, category, visibility and sensor (the same for every scene)."""
    return {
        "attribute": [{"token": token(seed, "attribute", n), "name": n, "description": d} for n, d in ATTRIBUTES],
        "category": [
            {
                "token": token(seed, "category", c.category),
                "name": c.category,
                "description": f"Synthetic {c.name.replace('_', ' ')}.",
            }
            for c in CLASS_SPECS.values()
        ],
        "visibility": [{"description": d, "token": t, "level": lv} for t, lv, d in VISIBILITY],
        "sensor": [
            {"token": token(seed, "sensor", s.channel), "channel": s.channel, "modality": s.modality} for s in SENSORS
        ],
    }


def write_tables(version_dir: Path, tables: dict[str, list[dict]]) -> None:
    """One JSON file per table (deterministic: fixed key order, indent 0)."""
    missing = [t for t in TABLES if t not in tables]
    if missing:
        raise ValueError(f"tables {missing} were not built")
    version_dir.mkdir(parents=True, exist_ok=True)
    for name in TABLES:
        (version_dir / f"{name}.json").write_text(json.dumps(tables[name], indent=0) + "\n")
