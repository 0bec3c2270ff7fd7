"""The data of a reproduction: the synthetic world (smoke / cpu) or nuScenes (full), as train / val sources."""

from __future__ import annotations

import json
from pathlib import Path

from unim2ae.experiments.budgets import Budget, World
from unim2ae.experiments.tasks import Source

SYNTHETIC_VERSION = "v1.0-mini"


def scene_names(root: Path, version: str = SYNTHETIC_VERSION) -> tuple[str, ...]:
    """Names of every scene of a dataroot (from ``<version>/scene.json``)."""
    path = Path(root) / version / "scene.json"
    if not path.is_file():
        raise FileNotFoundError(f"{root}: no {version}/scene.json (not a nuScenes-format dataroot)")
    return tuple(s["name"] for s in json.loads(path.read_text()))


def write_world(out: Path, world: World, log=print) -> None:
    """``out/train`` and ``out/val``: separate synthetic dataroots from their own seeds (kept if present)."""
    from unim2ae.data.synthetic import CameraConfig, LidarConfig, SyntheticConfig, write_dataset

    for part, scenes, seed in (("train", world.train_scenes, world.train_seed), ("val", world.val_scenes,
                                                                                  world.val_seed)):
        root = out / part
        if (root / SYNTHETIC_VERSION / "scene.json").is_file():
            continue
        log(f"reproduce: writing the synthetic {part} world ({scenes} scenes x {world.samples_per_scene}, "
            f"seed {seed}) to {root}")
        cfg = SyntheticConfig(scenes=scenes, samples_per_scene=world.samples_per_scene, seed=seed,
                              camera=CameraConfig(image_size=tuple(world.image_size)),
                              lidar=LidarConfig(azimuth_steps=world.azimuth_steps))
        write_dataset(root, cfg, progress=None, overwrite=False)


def sources(budget: Budget, out: Path, data: str | None, log=print) -> tuple[Source, Source]:
    """``(train, val)``: for a synthetic budget ``data`` (or ``out/data``, written if missing) holds ``train/``
    and ``val/`` dataroots, evaluated on all their scenes; for ``full`` it is the nuScenes dataroot."""
    if budget.world is None:
        if not data:
            raise ValueError(f"budget {budget.name} needs --data NUSCENES_ROOT")
        return (Source(str(data), budget.version, split=budget.train_split),
                Source(str(data), budget.version, split=budget.val_split))
    root = Path(data) if data else out / "data"
    if not data:
        write_world(root, budget.world, log)
    for part in ("train", "val"):
        if not (root / part / SYNTHETIC_VERSION).is_dir():
            raise ValueError(f"{root}: expected {part}/{SYNTHETIC_VERSION} (a synthetic world as `unim2ae reproduce` "
                             "writes it under OUT/data)")
    return (Source(str(root / "train"), SYNTHETIC_VERSION),
            Source(str(root / "val"), SYNTHETIC_VERSION, scenes=scene_names(root / "val")))
