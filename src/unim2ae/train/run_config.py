"""The whole pre-training run as one config: data source, model, data pipeline, training.

``RUN_DIR/config.yaml`` is this dataclass; ``--resume RUN_DIR`` rebuilds the run from it alone.
Resolution order (:func:`resolve`): the named preset (model + data + train) → the data pipeline
adapted to the dataroot's image width (``DataConfig.for_source_width``: the presets are written for
1600-px nuScenes images) → ``--epochs/--steps/--batch-size`` → dotted overrides.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from unim2ae.config import ConfigError, apply_overrides, check_preset, from_dict, preset_of, to_dict
from unim2ae.data.config import REFERENCE_IMAGE_WIDTH, DataConfig
from unim2ae.models.unim2ae import UniM2AEConfig
from unim2ae.train.config import TrainConfig, train_preset, with_length


@dataclass(frozen=True)
class DataSource:
    """Where the samples come from.

    Attributes:
        root: nuScenes-format dataroot.
        version: table folder (``v1.0-mini``, ``v1.0-trainval`` …).
        split: official split name (``train``, ``mini_train`` …) or ``""`` for every keyframe.
        max_sweeps: sweeps indexed per keyframe (the pipeline uses ``data.num_sweeps`` of them).
        cache_dir: index cache folder (``""``: the user cache folder,
            :func:`unim2ae.data.index_cache.default_cache_dir`).
        skip_samples: a file of sample tokens to leave out (``--skip-bad-samples``; ``""``: none), one per line
            (:mod:`unim2ae.data.sample_list`; ``check-data --bad-samples-out`` writes one).
    """

    root: str = ""
    version: str = "v1.0-mini"
    split: str = ""
    max_sweeps: int = 10
    cache_dir: str = ""
    skip_samples: str = ""


@dataclass(frozen=True)
class RunConfig:
    """Everything a pre-training run needs; written to ``RUN_DIR/config.yaml`` and every checkpoint."""

    preset: str = "paper"
    source: DataSource = field(default_factory=DataSource)
    model: UniM2AEConfig = field(default_factory=UniM2AEConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self) -> None:
        check_preset(self.preset, "run")  # a config.yaml naming an unknown preset is refused on load


def data_preset(name: str) -> DataConfig:
    """The data-pipeline preset ``name``; unknown names are an error (never a silent ``paper``)."""
    return preset_of(DataConfig, name)


def run_preset(name: str) -> RunConfig:
    """The model, data and training presets of one name (:data:`unim2ae.config.PRESETS`)."""
    from unim2ae.presets import preset as model_preset

    check_preset(name, "run")
    return RunConfig(preset=name, model=model_preset(name), data=data_preset(name), train=train_preset(name))


def resolve(
    preset: str,
    source: DataSource,
    *,
    source_width: int | None = None,
    epochs: int | None = None,
    steps: int | None = None,
    batch_size: int | None = None,
    overrides: list[str] = (),
) -> RunConfig:
    """The resolved run config (see the module docstring for the order)."""
    cfg = dataclasses.replace(run_preset(preset), source=source)
    if source_width is not None and source_width != REFERENCE_IMAGE_WIDTH:
        cfg = dataclasses.replace(cfg, data=cfg.data.for_source_width(source_width))
    train = with_length(cfg.train, epochs=epochs, steps=steps)
    if batch_size is not None:
        train = dataclasses.replace(train, batch_size=batch_size)
    cfg = dataclasses.replace(cfg, train=train)
    return apply_overrides(cfg, list(overrides))


def dumps(cfg: RunConfig) -> str:
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


def loads(text: str, where: str = "config") -> RunConfig:
    """Parse a config written by :func:`dumps`; errors name ``where``."""
    try:
        data = yaml.safe_load(text)
        if not isinstance(data, dict):
            raise ConfigError("expected a mapping at the top level")
        return from_dict(RunConfig, data)
    except (yaml.YAMLError, ConfigError, TypeError, ValueError) as e:
        raise ConfigError(f"{where}: {e}") from e


def read_config_text(path: str | Path) -> str:
    """The text of a run's ``config.yaml``; an unreadable file is a ConfigError naming it."""
    path = Path(path)
    try:
        return path.read_text()
    except OSError as e:
        raise ConfigError(f"{path}: cannot read the run config ({e})") from e


def load(path: str | Path) -> RunConfig:
    return loads(read_config_text(path), str(path))


def build_model(cfg: RunConfig):
    """A freshly initialised :class:`~unim2ae.models.unim2ae.UniM2AE` (seeded by ``train.seed``)."""
    import torch

    from unim2ae.models.unim2ae import UniM2AE

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.train.seed)
        return UniM2AE(cfg.model)


def open_index(source: DataSource):
    from unim2ae.data.nuscenes import NuScenesIndex

    return NuScenesIndex.build(source.root, source.version, max_sweeps=source.max_sweeps,
                               cache_dir=source.cache_dir or None)


def select_keyframes(index, source: DataSource, split: str | None = None):
    """The keyframes of ``split`` (default ``source.split``; ``""``: all) without ``source.skip_samples``.

    Raises:
        ConfigError: nothing is left.
    """
    from unim2ae.data.sample_list import read_sample_list

    split = source.split if split is None else split
    skip = read_sample_list(source.skip_samples) if source.skip_samples else ()
    keyframes = index.select(split or None, skip=skip) if (split or skip) else index.keyframes
    if len(keyframes) == 0:
        raise ConfigError(f"{source.root}: no keyframes in split {split or '(all)'!r}"
                          + (f" after leaving out the {len(skip)} samples of {source.skip_samples}" if skip else ""))
    return keyframes


def build_dataset(cfg: RunConfig, train: bool = True, index=None):
    """The :class:`~unim2ae.data.dataset.PretrainDataset` of the run (training augmentation when ``train``)."""
    from unim2ae.data.dataset import PretrainDataset

    index = index if index is not None else open_index(cfg.source)
    keyframes = select_keyframes(index, cfg.source)
    return PretrainDataset(keyframes, cfg.data, cfg.model.lidar.grid, train=train, seed=cfg.train.seed,
                           modalities=cfg.model.modalities)


def source_width(index) -> int:
    """Width in pixels of the dataroot's camera images (from the first keyframe's first camera)."""
    return int(index.keyframes[0].cameras[0].width)
