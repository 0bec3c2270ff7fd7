"""The whole fine-tuning run as one config: task, data source, detector, data pipeline, training, init.

``RUN_DIR/config.yaml`` is this dataclass (it carries ``task: detection``, which tells fine-tuning checkpoints
from pre-training ones); ``unim2ae finetune --resume RUN_DIR`` rebuilds the run from it alone. Resolution order
(:func:`resolve`): the named preset (model + data + train) -> the image pipeline adapted to the dataroot's image
width (as pre-training) -> ``--label-fraction/--epochs/--steps/--batch-size`` -> dotted overrides.

Presets (:data:`unim2ae.config.PRESETS`):
- ``paper``: TransFusion-L-SST as ``sstv2.yaml`` (official-downstream §3-§4, §8): AdamW lr 1e-4, wd 0.01, betas
  (0.9, 0.999), mmcv cyclic lr (x10 at 40 %) and beta1 cycle, clip 35, 20 epochs, 4 samples per GPU, GT paste in
  epochs 0-14, CBGS.
- ``tiny``: the same structure on a CPU: the tiny detector, 2 sweeps, no GT paste and no CBGS (a few keyframes).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import yaml

from unim2ae.config import ConfigError, apply_overrides, check_preset, from_dict, preset_of, to_dict
from unim2ae.data.config import REFERENCE_IMAGE_WIDTH
from unim2ae.data.detection.config import DetectionDataConfig
from unim2ae.downstream.detection.model import DetectorConfig, with_camera
from unim2ae.downstream.segmentation.model import SegmentationConfig
from unim2ae.train.config import TrainConfig, with_length
from unim2ae.train.run_config import DataSource, read_config_text


def finetune_train_paper() -> TrainConfig:
    """The official LiDAR-only detection schedule (§8.1 ``sstv2``; 8 GPUs x 4 samples)."""
    return dataclasses.replace(
        TrainConfig.paper(), epochs=20, batch_size=4, lr=1e-4, weight_decay=0.01, betas=(0.9, 0.999),
        warmup_steps=0, lr_policy="cyclic", momentum_policy="cyclic", ckpt_interval=2000, keep_last=4,
    )


def fusion_train_paper(fuser: str) -> TrainConfig:
    """BEVFusion-SST (§8.1 ``bevfusion_sst``: AdamW 2e-4, 6 epochs, 4 per GPU) and UniM²AE w/MMIM (``unim2ae_MMIM``:
    1e-4, 10 epochs, 2 per GPU): mmcv CosineAnnealing by epoch, 500-iteration linear warm-up from 1/3, min ratio
    1e-3; the cyclic beta1 policy is still inherited (§8.1)."""
    lr, epochs, batch = (2e-4, 6, 4) if fuser == "conv" else (1e-4, 10, 2)
    return dataclasses.replace(
        finetune_train_paper(), lr=lr, epochs=epochs, batch_size=batch, lr_policy="cosine_epoch",
        warmup_steps=500, warmup_ratio=0.33333333, min_lr_ratio=1e-3,
    )


def finetune_train_tiny() -> TrainConfig:
    """A CPU run of a few minutes: the official schedule shape at a larger rate."""
    return dataclasses.replace(
        TrainConfig.tiny(), epochs=20, batch_size=2, lr=1e-3, weight_decay=0.01, betas=(0.9, 0.999),
        warmup_steps=0, lr_policy="cyclic", momentum_policy="cyclic",
    )


@dataclass(frozen=True)
class FinetuneRunConfig:
    """Everything a fine-tuning run needs; written to ``RUN_DIR/config.yaml`` and every checkpoint.

    Attributes:
        task: ``detection`` (BEV segmentation comes with its own issue).
        init: the weight sources, each ``NAME=PATH`` (:mod:`unim2ae.downstream.init`): ``encoders=`` a pre-training
            export or checkpoint, ``stage1=`` a LiDAR-only fine-tuning run (two-stage fusion recipe); ``()`` = scratch.
        gt_database: the folder written by ``unim2ae build-gt-database`` (needed while GT paste runs).
        cbgs: class-balanced resampling of the training keyframes (official CBGS).
    """

    task: Literal["detection"] = "detection"
    preset: str = "paper"
    source: DataSource = field(default_factory=DataSource)
    model: DetectorConfig = field(default_factory=DetectorConfig)
    data: DetectionDataConfig = field(default_factory=DetectionDataConfig.paper)
    train: TrainConfig = field(default_factory=finetune_train_paper)
    init: tuple[str, ...] = ()
    gt_database: str = ""
    cbgs: bool = True

    def __post_init__(self) -> None:
        check_preset(self.preset, "fine-tuning")


def run_preset(name: str, modalities: str = "lidar", fuser: str = "conv") -> FinetuneRunConfig:
    """The preset ``name`` of the LiDAR-only detector, or (``modalities="both"``) of the fusion detector with
    ``fuser`` ``conv`` (BEVFusion-SST) or ``mmim`` (UniM²AE w/MMIM): images on, no GT paste, CBGS on (paper)."""
    check_preset(name, "fine-tuning")
    if modalities not in ("lidar", "both"):
        raise ConfigError(f"unknown modalities {modalities!r}; known: lidar, both")
    if name == "paper":
        cfg = FinetuneRunConfig()
        if modalities == "both":
            cfg = dataclasses.replace(cfg, model=with_camera(cfg.model, fuser), data=DetectionDataConfig.fusion(),
                                      train=fusion_train_paper(fuser))
        return cfg
    cfg = FinetuneRunConfig(
        preset=name,
        model=preset_of(DetectorConfig, name),
        data=dataclasses.replace(DetectionDataConfig.tiny(), gt_paste_stop_epoch=-1),
        train=finetune_train_tiny(),
        cbgs=False,
    )
    if modalities == "both":
        cfg = dataclasses.replace(cfg, model=with_camera(cfg.model, fuser),
                                  data=dataclasses.replace(cfg.data, load_images=True))
    return cfg


def resolve(
    preset: str,
    source: DataSource,
    *,
    modalities: str = "lidar",
    fuser: str = "conv",
    init: tuple[str, ...] = (),
    gt_database: str = "",
    source_width: int | None = None,
    label_fraction: float | None = None,
    epochs: int | None = None,
    steps: int | None = None,
    batch_size: int | None = None,
    overrides: list[str] = (),
) -> FinetuneRunConfig:
    cfg = dataclasses.replace(run_preset(preset, modalities, fuser), source=source, init=tuple(init),
                              gt_database=gt_database)
    return _adapt(cfg, source_width, label_fraction, epochs, steps, batch_size, overrides)


def _adapt(cfg, source_width, label_fraction, epochs, steps, batch_size, overrides):
    """The resolution steps both tasks share: the image pipeline adapted to the dataroot's width (the presets
    assume 1600-px images), the label fraction, the run length, the batch size, then the dotted overrides."""
    data = cfg.data
    if source_width is not None and source_width != REFERENCE_IMAGE_WIDTH:
        data = dataclasses.replace(data, base=data.base.for_source_width(source_width))
    if label_fraction is not None:
        data = dataclasses.replace(data, label_fraction=label_fraction)
    train = with_length(cfg.train, epochs=epochs, steps=steps)
    if batch_size is not None:
        train = dataclasses.replace(train, batch_size=batch_size)
    return apply_overrides(dataclasses.replace(cfg, data=data, train=train), list(overrides))


def dumps(cfg: FinetuneRunConfig) -> str:
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


def loads(text: str, where: str = "config") -> FinetuneRunConfig:
    try:
        data = yaml.safe_load(text)
        if not isinstance(data, dict):
            raise ConfigError("expected a mapping at the top level")
        if data.get("task") != "detection":
            raise ConfigError(f"not a detection fine-tuning config (task {data.get('task', 'pretrain')!r})")
        return from_dict(FinetuneRunConfig, data)
    except (yaml.YAMLError, ConfigError, TypeError, ValueError) as e:
        raise ConfigError(f"{where}: {e}") from e


def load(path: str | Path) -> FinetuneRunConfig:
    return loads(read_config_text(path), str(path))


def build_model(cfg: FinetuneRunConfig):
    """A freshly initialised detector (seeded by ``train.seed``); ``cfg.init`` is applied by the caller."""
    import torch

    from unim2ae.downstream.detection.model import Detector

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.train.seed)
        return Detector(cfg.model)


def keyframes_of(cfg: FinetuneRunConfig, split: str | None = None, index=None):
    from unim2ae.train.run_config import open_index, select_keyframes

    index = index if index is not None else open_index(cfg.source)
    return select_keyframes(index, cfg.source, split)


def build_dataset(cfg: FinetuneRunConfig, train: bool = True, index=None, split: str | None = None):
    """The training (CBGS-wrapped when ``cfg.cbgs``) or test-mode :class:`DetectionDataset` of the run."""
    from unim2ae.data.detection.cbgs import CBGSDataset
    from unim2ae.data.detection.dataset import DetectionDataset
    from unim2ae.data.detection.gt_database import load_gt_database

    db = None
    if train and cfg.data.gt_paste_stop_epoch > 0:
        if not cfg.gt_database:
            raise ConfigError(f"preset {cfg.preset!r} pastes GT objects in epochs 0-{cfg.data.gt_paste_stop_epoch - 1}"
                              ": give --gt-database DIR (from `unim2ae build-gt-database`) or "
                              "--data.gt_paste_stop_epoch=-1")
        db = load_gt_database(cfg.gt_database)
    dataset = DetectionDataset(keyframes_of(cfg, split, index), cfg.data, cfg.model.lidar.grid, train=train,
                               seed=cfg.train.seed, gt_database=db)
    if train and cfg.cbgs:
        dataset = CBGSDataset(dataset, seed=cfg.train.seed)
    return dataset


# ---- BEV map segmentation --------------------------------------------------------------------------------------
# the official seg configs' paramwise_cfg.custom_keys with decay_mult 0 (substring match on the parameter name)
SEGMENTATION_NO_DECAY_KEYS: tuple[str, ...] = ("absolute_pos_embed", "relative_position_bias_table")


def segmentation_train_paper(modalities: str, fuser: str) -> TrainConfig:
    """§8.1 seg columns: AdamW 1e-4, wd 0.01 except the Swin's position tables (``paramwise_cfg``), cyclic lr and
    beta1; camera 20 epochs x 8, fusion-SST 20 x 4, MMIM 24 x 4 (per GPU)."""
    epochs, batch = (20, 8) if modalities == "camera" else ((20, 4) if fuser == "conv" else (24, 4))
    return dataclasses.replace(finetune_train_paper(), epochs=epochs, batch_size=batch,
                               no_decay_keys=SEGMENTATION_NO_DECAY_KEYS)


@dataclass(frozen=True)
class SegmentationRunConfig:
    """A BEV map-segmentation fine-tuning run (``RUN_DIR/config.yaml`` with ``task: segmentation``).

    ``init`` sources as :class:`FinetuneRunConfig` (``encoders=`` the pre-training export; ``swin=`` an ImageNet /
    nuImages Swin). The data pipeline is the detection one with images on and no GT paste; the rasters come from the
    dataroot's map expansion through ``NuScenesMap`` on ``model.output_grid``."""

    task: Literal["segmentation"] = "segmentation"
    preset: str = "paper"
    source: DataSource = field(default_factory=DataSource)
    model: SegmentationConfig = field(default_factory=SegmentationConfig)
    data: DetectionDataConfig = field(default_factory=DetectionDataConfig.fusion)
    train: TrainConfig = field(default_factory=lambda: segmentation_train_paper("camera", "conv"))
    init: tuple[str, ...] = ()
    raster_cache: str = ""  # a folder for the per-sample rasters ("" = in memory, per worker)

    def __post_init__(self) -> None:
        check_preset(self.preset, "fine-tuning")


def segmentation_run_preset(name: str, modalities: str = "camera", fuser: str = "conv") -> SegmentationRunConfig:
    check_preset(name, "fine-tuning")
    if modalities not in ("camera", "both"):
        raise ConfigError(f"segmentation modalities are camera or both, got {modalities!r}")
    if name == "paper":
        return SegmentationRunConfig(model=SegmentationConfig.paper(modalities, fuser),
                                     train=segmentation_train_paper(modalities, fuser))
    data = dataclasses.replace(DetectionDataConfig.tiny(), load_images=True, gt_paste_stop_epoch=-1)
    train = dataclasses.replace(finetune_train_tiny(), no_decay_keys=SEGMENTATION_NO_DECAY_KEYS)
    return SegmentationRunConfig(preset=name, model=SegmentationConfig.tiny(modalities, fuser), data=data,
                                 train=train)


def resolve_segmentation(preset: str, source: DataSource, *, modalities: str = "camera", fuser: str = "conv",
                         init: tuple[str, ...] = (), source_width: int | None = None,
                         label_fraction: float | None = None, epochs: int | None = None,
                         steps: int | None = None, batch_size: int | None = None,
                         overrides: list[str] = ()) -> SegmentationRunConfig:
    cfg = dataclasses.replace(segmentation_run_preset(preset, modalities, fuser), source=source, init=tuple(init))
    return _adapt(cfg, source_width, label_fraction, epochs, steps, batch_size, overrides)


def load_any(path: str | Path):
    """A fine-tuning config of either task (``task`` decides)."""
    return loads_any(read_config_text(path), str(path))


def loads_any(text: str, where: str = "config"):
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"{where}: {e}") from e
    if isinstance(data, dict) and data.get("task") == "segmentation":
        try:
            return from_dict(SegmentationRunConfig, data)
        except (ConfigError, TypeError, ValueError) as e:
            raise ConfigError(f"{where}: {e}") from e
    return loads(text, where)


def build_segmenter(cfg: SegmentationRunConfig):
    import torch

    from unim2ae.downstream.segmentation.model import Segmenter

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.train.seed)
        return Segmenter(cfg.model)


def build_segmentation_dataset(cfg: SegmentationRunConfig, train: bool = True, index=None, split: str | None = None):
    from unim2ae.data.segmentation import MapGroundTruth, MapRasterCache
    from unim2ae.data.segmentation.dataset import SegmentationDataset

    cache = MapRasterCache(directory=cfg.raster_cache or None)
    gt = MapGroundTruth(cfg.source.root, cfg.source.version, grid=cfg.model.output_grid, cache=cache)
    keyframes = keyframes_of(cfg, split, index)
    grid = cfg.model.lidar.grid
    return SegmentationDataset(keyframes, cfg.data, grid, gt, train=train, seed=cfg.train.seed)
