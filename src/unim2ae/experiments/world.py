"""The data of a reproduction: the synthetic world (smoke / cpu) or nuScenes (full), as train / val sources."""

from __future__ import annotations

import json
from pathlib import Path

from unim2ae.experiments.budgets import Budget, World
from unim2ae.experiments.tasks import Source

SYNTHETIC_VERSION = "v1.0-mini"


def _scenes(root: Path, version: str) -> list[dict]:
    path = Path(root) / version / "scene.json"
    if not path.is_file():
        raise FileNotFoundError(f"{root}: no {version}/scene.json (not a nuScenes-format dataroot)")
    return json.loads(path.read_text())


def scene_names(root: Path, version: str = SYNTHETIC_VERSION) -> tuple[str, ...]:
    """Names of every scene of a dataroot (from ``<version>/scene.json``)."""
    return tuple(s["name"] for s in _scenes(root, version))


def _write_part(root: Path, world: World, part: str, scenes: int, seed: int, log) -> None:
    from unim2ae.data.synthetic import CameraConfig, LidarConfig, SyntheticConfig, write_dataset

    if (root / SYNTHETIC_VERSION / "scene.json").is_file():
        return
    raised = f", walkways raised {world.walkway_height} m" if world.walkway_height else ""
    log(f"reproduce: writing the synthetic {part} world ({scenes} scenes x {world.samples_per_scene}, "
        f"seed {seed}{raised}) to {root}")
    cfg = SyntheticConfig(scenes=scenes, samples_per_scene=world.samples_per_scene, seed=seed,
                          camera=CameraConfig(image_size=tuple(world.image_size)),
                          lidar=LidarConfig(azimuth_steps=world.azimuth_steps), walkway_height=world.walkway_height)
    write_dataset(root, cfg, progress=None, overwrite=False)


def check_walkway_height(root: Path, world: World) -> None:
    """Refuse a dataroot whose walkways are not raised as ``world``'s (its ``synthetic.json``; none: flat)."""
    from unim2ae.data.synthetic.writer import GENERATOR_FILE, generator_record

    have = float(generator_record(root).get("walkway_height", 0.0))
    if abs(have - world.walkway_height) > 1e-9:
        raise ValueError(f"{Path(root) / GENERATOR_FILE}: the world there has walkways raised {have} m, this budget "
                         f"{world.walkway_height} m (another --walkway-height: give it its own --data or --out)")


def write_world(out: Path, world: World, log=print) -> None:
    """``out/train`` and ``out/val``: separate synthetic dataroots from their own seeds (kept if present)."""
    _write_part(out / "train", world, "train", world.train_scenes, world.train_seed, log)
    _write_part(out / "val", world, "val", world.val_scenes, world.val_seed, log)


def scene_tokens(root: Path, version: str = SYNTHETIC_VERSION) -> tuple[str, ...]:
    """Tokens of every scene of a dataroot, in ``scene.json`` order."""
    return tuple(s["token"] for s in _scenes(root, version))


def pretrain_source(budget: Budget, out: Path, data: str | None, train: Source, log=print) -> Source:
    """The pre-training data: ``train`` unless the budget's world has more ``pretrain_scenes``; then the dataroot
    ``<world folder>/pretrain_<N>`` (written if missing) of the train seed, checked to begin with the train scenes."""
    world = budget.world
    if world is None or not world.pretrain_scenes:
        return train
    root = (Path(data) if data else out / "data") / f"pretrain_{world.pretrain_scenes}"
    what = f"pre-training ({world.train_scenes} train + {world.pretrain_scenes - world.train_scenes} unlabelled)"
    _write_part(root, world, what, world.pretrain_scenes, world.train_seed, log)
    check_walkway_height(root, world)
    first, mine = scene_tokens(root)[:world.train_scenes], scene_tokens(train.root)
    if first != mine:
        raise ValueError(f"{root}: its first {world.train_scenes} scenes are not the train scenes of {train.root} "
                         "(another world seed or size?); remove it to have it written again")
    return Source(str(root), SYNTHETIC_VERSION)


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
        check_walkway_height(root / part, budget.world)
    return (Source(str(root / "train"), SYNTHETIC_VERSION),
            Source(str(root / "val"), SYNTHETIC_VERSION, scenes=scene_names(root / "val")))
