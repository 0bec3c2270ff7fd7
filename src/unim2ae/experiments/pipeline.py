"""One reproduction end to end: data -> plan -> runs -> results.csv -> report.md (what ``unim2ae reproduce`` runs)."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from unim2ae.experiments.budgets import budget as get_budget
from unim2ae.experiments.budgets import with_pretraining, with_walkway_height
from unim2ae.experiments.report import write_report, write_results
from unim2ae.experiments.runner import ReproduceError, Reproduction, check_budget_folder, make_plan, training_records
from unim2ae.experiments.tables import table as get_table
from unim2ae.experiments.world import pretrain_source, sources


@dataclass(frozen=True)
class Outcome:
    """What a reproduction did: ``actions`` (run dir, state found), the results rows, the report, pending commands."""

    actions: tuple[tuple[str, str], ...]
    rows: tuple[dict, ...]
    report: Path
    commands: tuple[str, ...]


def reproduce(budget_name: str, out: str | Path, *, data: str | None = None, only: Sequence[str] = (),
              seeds: int | None = None, pretrain_seeds: int = 1, pretrain_steps: int | None = None,
              pretrain_scenes: int | None = None, walkway_height: float | None = None, report_only: bool = False,
              jobs: int = 1,
              log: Callable[[str], None] = print) -> Outcome:
    """Run (or, for ``full``, write the commands of) every run the chosen tables need, then report.

    ``report_only``: train, pre-train and probe nothing; evaluate the complete runs that need it and report them,
    listing the incomplete ones (a look at a reproduction still in progress, or one stopped early).
    ``pretrain_seeds``: pre-trainings per variant (:func:`.runner.make_plan`); the frozen probe reads the first.
    ``pretrain_steps`` / ``pretrain_scenes``: the budget's pre-training made longer or given unlabelled synthetic
    scenes (:func:`.budgets.with_pretraining`), and ``walkway_height`` a synthetic world whose walkways are raised
    (:func:`.budgets.with_walkway_height`); ``OUT`` records the changed budget, so it needs its own folder.
    ``jobs``: runs side by side in that many processes (:mod:`.parallel`), the torch threads of this process shared
    among them, each run started once the runs it needs are complete (a fine-tuning its pre-training, a fusion run
    its stage 1, the frozen probe of a pre-trained encoder its pre-training)."""
    start = time.perf_counter()
    budget = with_walkway_height(with_pretraining(get_budget(budget_name), pretrain_steps, pretrain_scenes),
                                 walkway_height)
    out = Path(out)
    tables = tuple(only) or budget.default_tables
    for name in tables:
        get_table(name)  # unknown names fail before any work
    seeds = budget.seeds if seeds is None else int(seeds)
    if seeds < 1:
        raise ValueError(f"--seeds must be >= 1, got {seeds}")
    if jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {jobs}")
    if pretrain_seeds < 1:
        raise ValueError(f"--pretrain-seeds must be >= 1, got {pretrain_seeds}")
    if jobs > 1 and not budget.in_process:
        raise ValueError(f"--jobs runs in-process budgets (smoke, cpu); budget {budget.name!r} writes its commands "
                         "to OUT/commands.sh instead")
    check_budget_folder(out, budget)
    train, val = sources(budget, out, data, log)
    pretrain_data = pretrain_source(budget, out, data, train, log)
    gt_database = ""
    pending: list[str] = []
    if budget.gt_database:
        gt_database = str(out / "gt_database")
        if not (out / "gt_database").is_dir():
            pending.append(f"python -m unim2ae build-gt-database --data {train.root} --version {train.version} "
                           f"--split {train.split} --out {gt_database}")
    plan = make_plan(budget, tables, seeds, pretrain_seeds)
    log(f"reproduce: budget {budget.name}, tables {', '.join(tables)}: "
        f"{len(plan.pretrain) * plan.pretrain_seeds} pre-trainings, {len(plan.finetune)} fine-tunings")
    rep = Reproduction(budget, out, train, val, gt_database=gt_database, pretrain_data=pretrain_data, log=log,
                       train_missing=not report_only)
    probe_jobs = plan.probe_jobs(budget, seeds)
    if jobs > 1 and budget.in_process and not report_only and plan.finetune:
        rows, probes = _run_parallel(rep, plan, probe_jobs, jobs, log)
    else:
        rows, probes = rep.run(plan), []
        for job in probe_jobs:
            if report_only:
                found = rep.stored_probe(job.variant, job.seeds, job.target)
                probes += found
                if not found:
                    rep.missing.append(f"{job.rel_dir} (frozen probe)")
            else:
                probes += rep.ensure_probe(job.variant, job.seeds, job.target)
    pending += rep.commands
    if rep.missing:
        again = (f"unim2ae reproduce --budget {budget.name} --out {out}" + (f" --only {' '.join(only)}" if only else "")
                 + (f" --seeds {seeds}" if seeds != budget.seeds else "")
                 + (f" --pretrain-seeds {pretrain_seeds}" if pretrain_seeds != 1 else "")
                 + (f" --pretrain-steps {pretrain_steps}" if pretrain_steps is not None else "")
                 + (f" --pretrain-scenes {pretrain_scenes}" if pretrain_scenes is not None else "")
                 + (f" --walkway-height {walkway_height}" if walkway_height is not None else ""))
        pending += [f"# not complete: {m}" for m in rep.missing] + [again]
    if pending:
        (out / "commands.sh").write_text("#!/bin/sh\nset -e\n" + "\n".join(pending) + "\n")
        log(f"reproduce: {len(pending)} commands to run are in {out / 'commands.sh'}")
    merged = write_results(out / "results.csv", rows)
    mine = {j.rel_dir for j in plan.finetune}
    curves: dict[str, dict[str, list[dict]]] = {"pretrain": {}}
    for run in (rep.pretrain_dir(j.variant, j.pretrain_seed) for j in plan.pretrain_jobs):
        if (run / "metrics.jsonl").is_file():
            curves["pretrain"][run.name] = training_records(run)
    for t in plan.tables:
        curves[t.name] = {j.rel_dir: training_records(rep.finetune_dir(j)) for j in plan.finetune
                          if any(t.row_task(r) == j.task and r.variant == j.variant
                                 and abs(r.fraction - j.fraction) < 1e-9 for r in t.rows)
                          and (rep.finetune_dir(j) / "metrics.jsonl").is_file()}
    data_text = (f"synthetic world: train {train.root}, held-out val {val.root} ({len(val.scenes)} scenes)"
                 if budget.world else f"nuScenes {train.root} ({train.version}): {train.split} -> {val.split}")
    if budget.world and budget.world.walkway_height:
        data_text += f"; walkways raised {budget.world.walkway_height} m above the road"
    if pretrain_data is not train:
        data_text += (f"; pre-training on {pretrain_data.root} ({budget.world.pretrain_scenes} scenes: the "
                      f"{budget.world.train_scenes} train scenes and "
                      f"{budget.world.pretrain_scenes - budget.world.train_scenes} unlabelled ones)")
    report = write_report(out, budget, plan.tables, [r for r in merged if r["run"] in mine], data=data_text,
                          seeds=seeds, wall_s=time.perf_counter() - start, curves=curves, pending=pending,
                          probes=probes, pretrain_seeds=plan.pretrain_seeds)
    log(f"reproduce: wrote {out / 'results.csv'} and {report}")
    return Outcome(tuple(rep.actions), tuple(rows), report, tuple(pending))


def _run_parallel(rep: Reproduction, plan, probe_jobs, jobs: int, log: Callable[[str], None]):
    """Every run of ``plan`` in ``jobs`` processes, pre-trainings and ``probe_jobs`` included (:mod:`.parallel`),
    then the rows of the complete runs and the probe results; the actions are those the runs needed (the final
    collection finds every run complete and adds nothing)."""
    import torch

    from unim2ae.experiments.parallel import run_jobs

    threads = max(1, torch.get_num_threads() // jobs)
    worker_actions = run_jobs(rep, plan.pretrain_jobs, plan.finetune, jobs, threads, log, probes=probe_jobs)
    rows = rep.run(plan)  # every run is complete now: these only collect
    probes = [r for job in probe_jobs for r in rep.ensure_probe(job.variant, job.seeds, job.target)]
    rep.actions[:] = worker_actions
    return rows, probes


__all__ = ["Outcome", "ReproduceError", "reproduce"]
