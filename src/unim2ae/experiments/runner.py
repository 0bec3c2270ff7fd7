"""Plan the run directories of a reproduction and make each one complete: skip, resume or start.

Layout under ``OUT``::

    budget.json                        the budget of this folder (another budget is refused)
    data/train, data/val               the synthetic world (smoke / cpu, when --data is not given)
    pretrain/<variant>/                a pre-training run directory (+ encoders.safetensors, its export)
    pretrain/<variant>_pre<p>/         the same variant pre-trained with ``train.seed=p`` (``--pretrain-seeds``)
    <task>/<variant>/f<pct>/seed<k>/   a fine-tuning run directory (+ eval/: the devkit's metrics)
    <task>/<variant>/f<pct>/seed<k>_pre<p>/   one that starts from pre-training ``p`` (``p`` > 0)
    results.csv, report.md, *.png      see :mod:`.report`

Every run is an ordinary run directory of ``unim2ae pretrain`` / ``finetune``, driven in this process through
:func:`unim2ae.cli.main`. A run is complete when its ``metrics.jsonl`` says ``done`` at the step of its newest
checkpoint (and that step reaches the budget's length); a run with a checkpoint that is not complete is resumed
(``--resume``), one without is started. So rerunning costs nothing, an interrupted reproduction continues, and a
grid with more seeds or tables reuses the runs it shares with a smaller one.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from unim2ae.experiments.budgets import Budget
from unim2ae.experiments.tables import TABLES, Table
from unim2ae.experiments.tasks import TASKS, Segmentation, Source, lidar_detector_overrides, variant_parts
from unim2ae.experiments.variants import random_twin, variant
from unim2ae.train.checkpoint import latest_checkpoint
from unim2ae.train.logging import read_metrics


class ReproduceError(RuntimeError):
    """A step of the reproduction failed or the output folder does not fit; the message says which."""


@dataclass(frozen=True)
class FinetuneJob:
    """One fine-tuning run: ``variant``'s encoder fine-tuned for ``task`` on ``fraction`` of the labels, from the
    variant's pre-training ``pretrain_seed`` (0 for ``scratch``)."""

    task: str
    variant: str
    fraction: float
    seed: int
    pretrain_seed: int = 0

    @property
    def rel_dir(self) -> str:
        pre = f"_pre{self.pretrain_seed}" if self.pretrain_seed else ""
        return f"{self.task}/{self.variant}/f{round(self.fraction * 100):03d}/seed{self.seed}{pre}"


def pretrain_name(name: str, pretrain_seed: int = 0) -> str:
    """The run-directory name of ``name``'s pre-training ``pretrain_seed`` (seed 0: the variant's own name)."""
    return f"{name}_pre{pretrain_seed}" if pretrain_seed else name


@dataclass(frozen=True)
class PretrainJob:
    """One pre-training run (and its export): variant ``variant``, ``train.seed`` ``pretrain_seed``."""

    variant: str
    pretrain_seed: int = 0

    @property
    def rel_dir(self) -> str:
        return f"pretrain/{pretrain_name(self.variant, self.pretrain_seed)}"


@dataclass(frozen=True)
class ProbeJob:
    """The frozen probe (:mod:`.probe`) of variant ``variant``'s LiDAR encoder (camera encoder for ``camera_map``,
    :mod:`.probe_camera`), ``seeds`` probe seeds: its first pre-training's export, or a random encoder for
    ``scratch``; ``target`` (:data:`.probe.TARGETS`) what it predicts (``objects``: ``probe/<variant>.json``;
    ``map`` / ``camera_map``: ``probe/<target>/<variant>.json``)."""

    variant: str
    seeds: int = 1
    target: str = "objects"

    @property
    def rel_dir(self) -> str:
        return probe_rel_path(self.variant, self.target)


def probe_rel_path(name: str, target: str = "objects") -> str:
    from unim2ae.experiments.probe import TARGETS

    if target not in TARGETS:
        raise ValueError(f"unknown probe target {target!r}; known: {TARGETS}")
    return f"probe/{name}.json" if target == "objects" else f"probe/{target}/{name}.json"


@dataclass(frozen=True)
class Plan:
    """The runs the chosen tables need, de-duplicated: pre-training variants and fine-tuning jobs."""

    tables: tuple[Table, ...]
    pretrain: tuple[str, ...]
    finetune: tuple[FinetuneJob, ...]
    pretrain_seeds: int = 1  # pre-trainings per variant: fine-tuning seed k starts from pre-training k mod this

    @property
    def pretrain_jobs(self) -> tuple[PretrainJob, ...]:
        """Every pre-training: each variant, pre-training seeds ``0..pretrain_seeds-1``."""
        return tuple(PretrainJob(name, p) for name in self.pretrain for p in range(self.pretrain_seeds))

    def probe_jobs(self, budget: Budget, seeds: int) -> tuple[ProbeJob, ...]:
        """The frozen probes of ``budget`` (none without its probe protocol, or when it writes commands): the
        random encoder (one per model shape of the pre-trainings, :func:`.variants.random_twin`) and each
        pre-training with a LiDAR encoder, predicting objects, and, when the plan has a
        segmentation run, the same encoders predicting the map layers and the random camera encoder and each
        pre-training with a camera encoder predicting them from the ground under each cell (``camera_map``)."""
        if budget.probe is None or not budget.in_process:
            return ()
        randoms = tuple(dict.fromkeys(("scratch", *(random_twin(variant(v)) for v in self.pretrain))))
        lidar = (*randoms, *(v for v in self.pretrain if variant(v).has_lidar))
        if not any(isinstance(TASKS[j.task], Segmentation) for j in self.finetune):
            return tuple(ProbeJob(name, seeds) for name in lidar)
        camera = (*randoms, *(v for v in self.pretrain if "camera" in variant_parts(variant(v))))
        return tuple(ProbeJob(name, seeds, target) for target, names in
                     (("objects", lidar), ("map", lidar), ("camera_map", camera)) for name in names)


def stage1_job(job: FinetuneJob) -> FinetuneJob | None:
    """The run ``job`` starts from (two-stage fusion detection: the LiDAR-only detector), or None."""
    task = TASKS[job.task]
    if not task.stage1_task:
        return None
    first = task.stage1_variant(variant(job.variant))
    return FinetuneJob(task.stage1_task, first, job.fraction, job.seed,
                       job.pretrain_seed if variant(first).pretrained else 0)


def make_plan(budget: Budget, tables: Sequence[str], seeds: int, pretrain_seeds: int = 1) -> Plan:
    """The runs of ``tables`` at this budget: each runnable row at each budget fraction, seeds ``0..seeds-1``;
    a job's stage-1 run comes before it. ``pretrain_seeds`` > 1: each pre-trained variant is pre-trained that
    many times (``train.seed`` 0, 1, ...) and fine-tuning seed ``k`` starts from pre-training ``k % pretrain_seeds``,
    so the spread over seeds includes the pre-training's own (scratch has none)."""
    if pretrain_seeds < 1:
        raise ValueError(f"--pretrain-seeds must be >= 1, got {pretrain_seeds}")
    chosen = tuple(TABLES[t] for t in tables)
    jobs: dict[FinetuneJob, None] = {}
    for t in chosen:
        for row in t.runnable_rows:
            if not any(abs(row.fraction - f) < 1e-9 for f in budget.fractions):
                continue
            for s in range(seeds):
                job = FinetuneJob(t.row_task(row), row.variant, row.fraction, s,
                                  s % pretrain_seeds if variant(row.variant).pretrained else 0)
                first = stage1_job(job)
                if first is not None:
                    jobs[first] = None
                jobs[job] = None
    pre = {j.variant: None for j in jobs if variant(j.variant).pretrained}
    return Plan(chosen, tuple(pre), tuple(jobs), min(pretrain_seeds, seeds))  # only the pre-trainings a seed uses


# ------------------------------------------------------------------------------------------- run state
def checkpoint_step(run_dir: Path) -> int | None:
    """Optimizer steps of the newest checkpoint in ``run_dir`` (None: no checkpoint)."""
    latest = latest_checkpoint(Path(run_dir) / "checkpoints")
    return None if latest is None else int(latest.name.split("_")[1])


def run_state(run_dir: Path, target_steps: int = 0) -> str:
    """``complete`` | ``partial`` (a checkpoint to resume from) | ``new``."""
    step = checkpoint_step(run_dir)
    if step is None:
        return "new"
    if target_steps > 0 and step < target_steps:
        return "partial"
    done = [r for r in read_metrics(run_dir) if r.get("event") == "done"]
    return "complete" if done and done[-1]["step"] == step else "partial"


def eval_is_fresh(run_dir: Path, eval_dir: Path) -> bool:
    """Whether ``eval_dir`` holds metrics written after the run's newest checkpoint."""
    summary = Path(eval_dir) / "metrics_summary.json"
    latest = latest_checkpoint(Path(run_dir) / "checkpoints")
    return latest is not None and summary.is_file() and summary.stat().st_mtime >= latest.stat().st_mtime


def training_records(run_dir: Path) -> list[dict]:
    """The step records (``loss``, ``step_s`` ...) of a run, the last one per step (a resumed run may repeat)."""
    by = {}
    for r in read_metrics(run_dir):
        if "loss" in r and "step" in r:
            by[r["step"]] = r
    return [by[k] for k in sorted(by)]


# ------------------------------------------------------------------------------------------- the runner
@dataclass
class Reproduction:
    """Drives the runs of one :class:`Plan`; ``actions`` records what each run needed (for the log and tests)."""

    budget: Budget
    out: Path
    train: Source
    val: Source
    gt_database: str = ""
    pretrain_data: Source | None = None  # the pre-trainings' data (None: ``train``; :func:`.world.pretrain_source`)
    log: Callable[[str], None] = print
    train_missing: bool = True  # False (``--report-only``): report what is complete, train nothing
    actions: list[tuple[str, str]] = field(default_factory=list)
    commands: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)  # runs left incomplete by ``train_missing=False``

    # -- helpers
    def _main(self, argv: list[str], what: str) -> None:
        from unim2ae.cli import main

        self.log(f"reproduce: unim2ae {' '.join(argv)}")
        rc = main(argv)
        if rc != 0:
            raise ReproduceError(f"{what}: `unim2ae {' '.join(argv)}` exited with {rc}")

    def _length(self, steps: int, epochs: int = 0) -> list[str]:
        if steps > 0:
            return ["--steps", str(steps)]
        return ["--epochs", str(epochs)] if epochs > 0 else []

    def _train(self, kind: str, run_dir: Path, new_args: list[str], length: list[str], target: int) -> str:
        state = run_state(run_dir, target)
        self.actions.append((str(run_dir.relative_to(self.out)), state))
        if state == "complete":
            self.log(f"reproduce: {run_dir.relative_to(self.out)}: complete, skipped")
            return state
        if state == "partial":
            argv = [kind, "--resume", str(run_dir), *length]
        else:  # a folder left without any checkpoint (stopped before the first one) holds nothing to keep
            fresh = run_dir.is_dir() and any(run_dir.iterdir())
            argv = [kind, *new_args, "--out", str(run_dir), *(["--overwrite"] if fresh else []), *length]
        if not self.budget.in_process:
            self.commands.append(f"{self.budget.torchrun} {' '.join(argv)}")
            return state
        if not self.train_missing:  # --report-only: list it, train nothing
            self.missing.append(f"{run_dir.relative_to(self.out)} ({state})")
            return state
        self._main(argv, f"{kind} {run_dir}")
        if run_state(run_dir, target) != "complete":
            raise ReproduceError(f"{run_dir}: {kind} returned but the run is not complete (interrupted?)")
        return state

    # -- pre-training
    def pretrain_dir(self, name: str, pretrain_seed: int = 0) -> Path:
        return self.out / PretrainJob(name, pretrain_seed).rel_dir

    def export_path(self, name: str, pretrain_seed: int = 0) -> Path:
        return self.pretrain_dir(name, pretrain_seed) / "encoders.safetensors"

    def ensure_pretrain(self, name: str, pretrain_seed: int = 0) -> Path:
        """The variant's pre-training run ``pretrain_seed`` (``train.seed``; 0 = the preset's), complete, and its
        export (re-exported if the run moved on)."""
        b, v, run = self.budget, variant(name), self.pretrain_dir(name, pretrain_seed)
        data = self.pretrain_data or self.train
        new = ["--data", data.root, "--version", data.version, "--preset", b.base_preset,
               *(["--split", data.split] if data.split else []),
               *(["--batch-size", str(b.batch_size)] if b.batch_size else []),
               *(f"--{o}" for o in (*b.pretrain_overrides, *v.overrides, *v.model_overrides)),
               *([f"--train.seed={pretrain_seed}"] if pretrain_seed else []), "--train.progress=false"]
        self._train("pretrain", run, new, self._length(b.pretrain_steps), b.pretrain_steps)
        state = self.actions[-1][1]
        export = self.export_path(name, pretrain_seed)
        if state != "complete" and not b.in_process:  # the commands go on to export the run they train
            self.commands.append(f"python -m unim2ae export --checkpoint {run} --out {export}")
            return export
        if state != "complete" and not self.train_missing:
            return export
        step = checkpoint_step(run)
        manifest = export.with_suffix(".json")
        fresh = manifest.is_file() and json.loads(manifest.read_text()).get("info", {}).get("step") == step
        if not fresh:
            argv = ["export", "--checkpoint", str(run), "--out", str(export)]
            if b.in_process:
                self._main(argv, f"export {name}")
            else:
                self.commands.append(f"python -m unim2ae {' '.join(argv)}")
        return export

    # -- fine-tuning and evaluation
    def eval_config(self, task) -> str:
        """The devkit config of this budget's evaluations (``""``: the default; else written under ``OUT``)."""
        if self.budget.eval_class_range <= 0:
            return ""
        path = self.out / f"{task.name}_eval_config.json"
        return task.write_eval_config(path, self.budget.eval_class_range)

    def finetune_dir(self, job: FinetuneJob) -> Path:
        return self.out / job.rel_dir

    def ensure_finetune(self, job: FinetuneJob) -> dict[str, float] | None:
        """Fine-tune (skip / resume / start) and evaluate ``job``; its metrics, or None if not run here."""
        b, task, v = self.budget, TASKS[job.task], variant(job.variant)
        init = (str(self.export_path(job.variant, job.pretrain_seed).resolve())
                if v.pretrained and task.loads_export(v) else "")
        first = stage1_job(job)
        stage1 = str(self.finetune_dir(first).resolve()) if first is not None else ""
        run = self.finetune_dir(job)
        new = task.finetune_args(train=self.train, preset=b.base_preset, init=init, fraction=job.fraction,
                                 seed=job.seed, gt_database=self.gt_database, **({"stage1": stage1} if stage1 else {}))
        new += [*(["--batch-size", str(b.batch_size)] if b.batch_size else []),
                *(f"--{o}" for o in (*b.finetune_overrides, *task.model_overrides(v.model_overrides))
                  if task.keeps_override(o)),
                "--train.progress=false"]
        steps = b.finetune_steps_for(job.task)
        state = self._train("finetune", run, new, self._length(steps, b.finetune_epochs), steps)
        eval_dir = run / "eval"
        if state != "complete" and not b.in_process:  # the commands go on to evaluate the run they train
            argv = ["evaluate", *task.evaluate_args(run, self.val, eval_dir, self.eval_config(task))]
            self.commands.append(f"python -m unim2ae {' '.join(argv)}")
            return None
        step = checkpoint_step(run)
        if step is None or run_state(run, steps) != "complete":
            return None
        if not eval_is_fresh(run, eval_dir):
            argv = ["evaluate", *task.evaluate_args(run, self.val, eval_dir, self.eval_config(task))]
            if not b.in_process:
                self.commands.append(f"python -m unim2ae {' '.join(argv)}")
                return None
            self._main(argv, f"evaluate {run}")
        return task.read_metrics(eval_dir)

    # -- the frozen probe
    def probe_path(self, name: str, target: str = "objects") -> Path:
        return self.out / probe_rel_path(name, target)

    def stored_probe(self, name: str, seeds: int, target: str = "objects"):
        """The stored frozen-probe results of ``name`` (predicting ``target``) when they are current (this
        protocol, newer than the export, ``seeds`` seeds), else ``[]``; computes nothing."""
        from unim2ae.experiments import probe

        v, path = variant(name), self.probe_path(name, target)
        export = self.export_path(name) if v.pretrained else None
        if not path.is_file() or (export is not None and (not export.is_file()
                                                         or path.stat().st_mtime < export.stat().st_mtime)):
            return []
        results = probe.read_results(path)
        return [r for r in results if r.seed < seeds] if len({r.seed for r in results}) >= seeds else []

    def ensure_probe(self, name: str, seeds: int, target: str = "objects"):
        """The frozen-probe results of variant ``name`` (its export, or a random encoder for ``scratch``) predicting
        ``target``; recomputed only when missing, older than the export, or with fewer seeds."""
        from unim2ae.data.segmentation import MapGroundTruth
        from unim2ae.downstream.init import load_pretrained
        from unim2ae.downstream.run_config import build_dataset, build_model, resolve
        from unim2ae.experiments import probe
        from unim2ae.train.run_config import DataSource

        b, v, path = self.budget, variant(name), self.probe_path(name, target)
        export = self.export_path(name) if v.pretrained else None
        found = self.stored_probe(name, seeds, target)
        if found:
            self.actions.append((str(path.relative_to(self.out)), "complete"))
            return found
        self.actions.append((str(path.relative_to(self.out)), "new"))
        overrides = [f"--{o}" for o in (*b.finetune_overrides, *lidar_detector_overrides(v.model_overrides))
                     if o.startswith("model.")]
        cfg = resolve(b.base_preset, DataSource(self.train.root, self.train.version, self.train.split),
                      modalities="lidar", overrides=overrides)
        val_source = DataSource(self.val.root, self.val.version, self.val.split)
        self.log(f"reproduce: frozen probe of {name} ({'export ' + str(export) if export else 'random encoder'}), "
                 f"predicting {target}")
        truths = None
        if target != "objects":
            grid = probe.raster_grid(cfg.model.lidar.grid)
            truths = tuple(MapGroundTruth(s.root, s.version, grid=grid) for s in (self.train, self.val))
        if target == "camera_map":
            results = self._camera_probe(name, export, seeds, cfg.model.lidar.grid, truths, val_source)
        else:
            detector = build_model(cfg)  # seeded by train.seed: the same random encoder for every scratch probe
            if export is not None:
                load_pretrained(detector, export)
            val_cfg = dataclasses.replace(cfg, source=val_source)
            results = probe.run_probes(detector, build_dataset(cfg, train=False), build_dataset(val_cfg, train=False),
                                       name, seeds, b.probe, truths)
        probe.write_results(path, results, str(export) if export else "random init")
        return results

    def _camera_probe(self, name: str, export, seeds: int, grid, truths, val_source):
        """The camera map probe (:mod:`.probe_camera`): the camera-only segmentation model's Swin (the export's, or
        its initialisation at seed 0), read on the ground under each cell of the LiDAR ``grid``."""
        from unim2ae.downstream.init import CAMERA_PREFIXES, load_pretrained
        from unim2ae.downstream.run_config import build_segmentation_dataset, build_segmenter, resolve_segmentation
        from unim2ae.experiments import probe, probe_camera
        from unim2ae.train.run_config import DataSource, open_index, source_width

        task = TASKS["segmentation_camera"]
        shape = task.model_overrides(variant(name).model_overrides)
        overrides = [f"--{o}" for o in (*self.budget.finetune_overrides, *shape)
                     if o.startswith("model.") and task.keeps_override(o)]
        source = DataSource(self.train.root, self.train.version, self.train.split)
        cfg = resolve_segmentation(self.budget.base_preset, source, modalities="camera",
                                   source_width=source_width(open_index(source)), overrides=overrides)
        segmenter = build_segmenter(cfg)  # seeded by train.seed
        if export is not None:
            load_pretrained(segmenter, export, CAMERA_PREFIXES)
        val_cfg = dataclasses.replace(cfg, source=val_source)
        tr_x, tr_y = probe_camera.camera_features(segmenter, build_segmentation_dataset(cfg, train=False), grid,
                                                  truths[0])
        va_x, va_y = probe_camera.camera_features(segmenter, build_segmentation_dataset(val_cfg, train=False), grid,
                                                  truths[1])
        return probe.fit_and_score(tr_x, tr_y, va_x, va_y, name, seeds, self.budget.probe, "camera_map")

    # -- the whole plan
    def ensure_pretrains(self, plan: Plan) -> None:
        """Every pre-training of ``plan`` (:attr:`Plan.pretrain_jobs`)."""
        for job in plan.pretrain_jobs:
            self.ensure_pretrain(job.variant, job.pretrain_seed)

    def run(self, plan: Plan) -> list[dict]:
        """Make every run of ``plan`` complete (in order: pre-trainings, then fine-tunings); the results rows."""
        self.ensure_pretrains(plan)
        rows = []
        for job in plan.finetune:
            metrics = self.ensure_finetune(job)
            if metrics is None:
                continue
            run = self.finetune_dir(job)
            recs = training_records(run)
            pre = self.pretrain_dir(job.variant, job.pretrain_seed)
            rows.append({
                "run": job.rel_dir, "task": job.task, "variant": job.variant, "fraction": job.fraction,
                "seed": job.seed, "pretrain_seed": job.pretrain_seed,
                "pretrain_steps": checkpoint_step(pre) if variant(job.variant).pretrained else 0,
                "finetune_steps": checkpoint_step(run), "finetune_s": round(sum(r.get("step_s", 0) for r in recs), 1),
                "final_loss": recs[-1]["loss"] if recs else float("nan"), **metrics,
            })
        return rows


def _with_defaults(recorded: dict, obj) -> dict:
    """``recorded`` (a dataclass ``obj`` as an older ``budget.json`` holds it) with the fields it lacks set to their
    defaults: a field added later with a default keeps the meaning the folder was made with."""
    filled = dict(recorded)
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if f.name not in filled:
            if f.default is not dataclasses.MISSING:
                filled[f.name] = json.loads(json.dumps(f.default))
            elif f.default_factory is not dataclasses.MISSING:
                filled[f.name] = json.loads(json.dumps(f.default_factory()))
        elif dataclasses.is_dataclass(value) and isinstance(filled[f.name], dict):
            filled[f.name] = _with_defaults(filled[f.name], value)
    return filled


def check_budget_folder(out: Path, budget: Budget) -> None:
    """Record the budget in ``OUT/budget.json``; a folder made by another budget (or the same budget with other
    settings, e.g. ``--pretrain-steps``) is a :class:`ReproduceError`. Fields the record lacks (added to the budget
    after the folder was made) compare as their defaults."""
    path = out / "budget.json"
    mine = json.loads(json.dumps(asdict(budget)))
    if path.is_file():
        theirs = _with_defaults(json.loads(path.read_text()), budget)
        if theirs != mine:
            raise ReproduceError(f"{out} holds a reproduction of budget {theirs.get('name')!r} with other settings; "
                                 "use another --out")
        return
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(mine, indent=1) + "\n")


def now() -> float:
    return time.perf_counter()
