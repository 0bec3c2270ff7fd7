"""The three budgets of ``unim2ae reproduce`` and the ``small`` preset.

- ``smoke``: every table's machinery in minutes on two CPU cores: the ``tiny`` preset, one pre-training and
  one fine-tuning step per run, one seed, 20 % and 100 % labels only, a synthetic world of 3 + 1 keyframes.
- ``cpu``: the miniature: the ``small`` preset, a synthetic world of separate train and held-out val scenes
  (world seeds :data:`CPU_WORLD` used nowhere else), 3 seeds, 1200 pre-training steps (after 300, pre-training
  with either LiDAR loss was within noise of scratch once the pre-training was varied; after 1200, with the
  paper's loss, it was above scratch by the claim rule), the same fine-tuning steps at every label fraction
  (with 20 epochs at 20 %, 96 steps, nothing learned): 960 for detection (480 left the runs on a plateau they
  sometimes never left), 480 for segmentation; docs/reproduce.md has the measurements behind the lengths and the
  compute of the default tables.
- ``full``: the paper protocol on nuScenes (``paper`` presets, official splits, torchrun on 8 GPUs); the runner
  writes the commands (``OUT/commands.sh``) and reports the runs that are complete.

``small`` is ``tiny`` with a deeper SST encoder (2 blocks instead of 1, the same widths so that pre-training
exports load into the detector), a 50-query head with the focal-loss prior on its heatmap biases and a fine-tuning
rate of 2e-4 -- overrides, not a preset of :mod:`unim2ae.config`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from unim2ae.experiments.probe import ProbeConfig

SMALL_PRETRAIN_OVERRIDES: tuple[str, ...] = ("model.lidar.encoder_blocks=2",)
# the detector: 50 queries (a held-out synthetic keyframe holds ~15-20 boxes within +-25.6 m; the tiny head has
# 20), a tenth of the tiny schedule's rate (its cyclic peak, 1e-2, kept the training loss flat) and the focal-loss
# prior on the heatmap biases (without it a sixth of the runs stayed on a plateau of the heatmap loss;
# docs/reproduce.md)
SMALL_FINETUNE_OVERRIDES: tuple[str, ...] = ("model.lidar.encoder_blocks=2", "model.head.num_proposals=50",
                                             "train.lr=0.0002", "model.head.heatmap_init_bias=-2.19")

FRACTIONS: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)


@dataclass(frozen=True)
class World:
    """A synthetic world: separate train and val dataroots, each from its own seed (``make-demo-data``).

    ``pretrain_scenes`` (``0``: the train scenes): the pre-training reads a larger dataroot of the train seed whose
    first ``train_scenes`` scenes are the fine-tuning scenes and the rest are unlabelled for the downstream runs
    (a scene depends on its seed and index only), as the paper pre-trains on far more keyframes than 20 % labels.
    ``walkway_height`` (m, ``0``: one flat ground on which the map is only painted): every dataroot of the world has
    its walkways raised that high above the road (``make-demo-data --walkway-height``), a map with geometry.
    """

    train_scenes: int
    val_scenes: int
    samples_per_scene: int
    train_seed: int
    val_seed: int
    image_size: tuple[int, int] = (352, 198)
    azimuth_steps: int = 256
    pretrain_scenes: int = 0
    walkway_height: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.walkway_height < 1.0:
            raise ValueError(f"a synthetic world's walkway height must be in [0, 1) m, got {self.walkway_height}")
        if self.pretrain_scenes and self.pretrain_scenes < self.train_scenes:
            raise ValueError(f"a synthetic world's pre-training scenes ({self.pretrain_scenes}) must include its "
                             f"{self.train_scenes} train scenes")


@dataclass(frozen=True)
class Budget:
    """Attributes:
        preset: the name the report gives (``tiny``/``small``/``paper``); ``base_preset`` is the real preset.
        pretrain_steps / finetune_epochs / finetune_steps: run lengths (``0`` = the preset's); fine-tuning is
            the same schedule for every variant of a fraction (epochs over the kept keyframes, or fixed steps).
        task_finetune_steps: ``(task, steps)`` pairs: the fine-tuning steps of those tasks (exact task names of
            :data:`unim2ae.experiments.tasks.TASKS`) instead of ``finetune_steps``; every variant of the task gets them.
        fractions: label fractions of the data-efficiency table.
        world: the synthetic world written under ``OUT/data`` when ``--data`` is not given; None = nuScenes.
        default_tables: the tables run when ``--only`` is not given.
        torchrun: the launcher prefix of the training commands (``full``); ``""`` = in this process.
        eval_class_range: detection is evaluated with the devkit's ``detection_cvpr_2019`` config, every class range
            capped at this radius in metres (``0`` = the config as it is: 50 m for cars ... 30 m for cones). A
            detector that sees +-25.6 m cannot find the boxes beyond it, and counting them only caps its recall.
        probe: the frozen probe (:mod:`.probe`) of every pre-trained encoder and of a random one (``None``: none;
            in-process budgets only).
    """

    name: str
    preset: str
    base_preset: str
    pretrain_overrides: tuple[str, ...] = ()
    finetune_overrides: tuple[str, ...] = ()
    pretrain_steps: int = 0
    finetune_epochs: int = 0
    finetune_steps: int = 0
    task_finetune_steps: tuple[tuple[str, int], ...] = ()
    batch_size: int | None = None
    seeds: int = 1
    fractions: tuple[float, ...] = FRACTIONS
    world: World | None = None
    default_tables: tuple[str, ...] = ()
    version: str = "v1.0-mini"
    train_split: str = ""
    val_split: str = ""
    torchrun: str = ""
    gt_database: bool = False
    eval_class_range: float = 0.0
    probe: ProbeConfig | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        from unim2ae.experiments.tasks import TASKS

        for task, steps in self.task_finetune_steps:
            if task not in TASKS:
                raise ValueError(f"budget {self.name!r}: task_finetune_steps names unknown task {task!r}; "
                                 f"known: {', '.join(TASKS)}")
            if steps <= 0:
                raise ValueError(f"budget {self.name!r}: task_finetune_steps[{task!r}] must be > 0, got {steps}")

    @property
    def in_process(self) -> bool:
        return not self.torchrun

    def finetune_steps_for(self, task: str) -> int:
        """The fine-tuning steps of ``task`` (``0``: ``finetune_epochs`` or the preset's schedule)."""
        return dict(self.task_finetune_steps).get(task, self.finetune_steps)


ALL_TABLES = ("detection", "data_efficiency", "module_ablation", "masking_ratio", "z_layers", "detection_fusion",
              "segmentation", "lidar_loss", "lidar_loss_segmentation", "module_ablation_paper_loss",
              "lidar_width")

SMOKE_WORLD = World(train_scenes=1, val_scenes=1, samples_per_scene=3, train_seed=14_001, val_seed=14_002)
# 8 held-out scenes (64 keyframes): on 2 scenes the evaluation alone added noise (the seed spread of the scratch
# detector's mAP fell from 4.1 to 2.5 points when the same checkpoints were scored on 8; docs/reproduce.md)
CPU_WORLD = World(train_scenes=6, val_scenes=8, samples_per_scene=8, train_seed=14_101, val_seed=14_102)

BUDGETS: dict[str, Budget] = {
    "smoke": Budget(
        name="smoke", preset="tiny", base_preset="tiny", pretrain_steps=1, finetune_steps=1, batch_size=1, seeds=1,
        fractions=(0.2, 1.0), world=SMOKE_WORLD, default_tables=ALL_TABLES,
        finetune_overrides=("train.ckpt_interval=1",), probe=ProbeConfig(steps=3, batch=2),
        notes=("machinery only: one step per run, numbers are meaningless",),
    ),
    "cpu": Budget(
        name="cpu", preset="small", base_preset="tiny", pretrain_overrides=SMALL_PRETRAIN_OVERRIDES,
        finetune_overrides=SMALL_FINETUNE_OVERRIDES, pretrain_steps=1200, finetune_steps=480,
        task_finetune_steps=(("detection", 960),), batch_size=2, seeds=3,
        fractions=(0.2, 1.0), world=CPU_WORLD, default_tables=("detection", "data_efficiency"),
        eval_class_range=25.0, probe=ProbeConfig(),
        notes=("the miniature: small models and a small synthetic world; directions, not magnitudes",),
    ),
    "full": Budget(
        name="full", preset="paper", base_preset="paper", seeds=3, default_tables=ALL_TABLES,
        version="v1.0-trainval", train_split="train", val_split="val",
        torchrun="torchrun --nproc_per_node=8 -m unim2ae", gt_database=True,
        notes=("the paper protocol: paper presets and schedules, nuScenes train -> val",),
    ),
}


def budget(name: str) -> Budget:
    if name not in BUDGETS:
        raise ValueError(f"unknown budget {name!r}; known: {', '.join(BUDGETS)}")
    return BUDGETS[name]


def with_pretraining(b: Budget, steps: int | None = None, scenes: int | None = None) -> Budget:
    """``b`` with its pre-training changed (``unim2ae reproduce --pretrain-steps / --pretrain-scenes``): ``steps``
    pre-training steps, and ``scenes`` synthetic scenes to pre-train on (the train scenes and unlabelled ones,
    :class:`World`). ``None`` keeps the budget's; the folder of such a reproduction records the changed budget."""
    if steps is not None:
        if steps < 1:
            raise ValueError(f"--pretrain-steps must be >= 1, got {steps}")
        b = replace(b, pretrain_steps=int(steps))
    if scenes is not None:
        if b.world is None:
            raise ValueError(f"--pretrain-scenes needs a synthetic world; budget {b.name!r} reads nuScenes")
        if scenes < b.world.train_scenes:
            raise ValueError(f"--pretrain-scenes must be >= the {b.world.train_scenes} train scenes of budget "
                             f"{b.name!r} (they are its first scenes), got {scenes}")
        b = replace(b, world=replace(b.world, pretrain_scenes=0 if scenes == b.world.train_scenes else int(scenes)))
    return b


def with_walkway_height(b: Budget, height: float | None) -> Budget:
    """``b`` whose synthetic world has its walkways raised ``height`` m (``unim2ae reproduce --walkway-height``;
    ``None`` keeps the budget's flat world); the folder of such a reproduction records the changed budget."""
    if height is None:
        return b
    if b.world is None:
        raise ValueError(f"--walkway-height needs a synthetic world; budget {b.name!r} reads nuScenes")
    return replace(b, world=replace(b.world, walkway_height=float(height)))
