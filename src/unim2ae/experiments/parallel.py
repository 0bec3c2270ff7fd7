"""The runs of one reproduction side by side: ``unim2ae reproduce --jobs N``.

A plan's runs form a small graph: a fine-tuning run of a pre-trained variant needs that variant's pre-training
(its export), a two-stage fusion run needs its LiDAR-only stage-1 run, and the frozen probe of a pre-trained
encoder needs its first pre-training; nothing else depends on anything. So every run, pre-trainings and probes
included, goes to ``N`` worker processes as soon as the runs it needs are complete: the pre-trainings first
(everything pre-trained waits for them), then the probes, then the fine-tunings, and meanwhile the runs that need
none (scratch) keep the other workers busy. Each worker drives one run at a time with the same
:meth:`Reproduction.ensure_pretrain` / :meth:`Reproduction.ensure_probe` / :meth:`Reproduction.ensure_finetune` as
the sequential path (skip / resume / start, export or evaluate), on ``threads`` torch threads, so a run's
directory is the same whichever path made it. The caller then collects the rows from the completed runs as
usual.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

from unim2ae.experiments.runner import FinetuneJob, PretrainJob, ProbeJob, ReproduceError, Reproduction, stage1_job
from unim2ae.experiments.variants import variant


def _init_worker(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)


Job = PretrainJob | ProbeJob | FinetuneJob


def _run_one(rep: Reproduction, job: Job) -> list[tuple[str, str]]:
    """Worker: make ``job`` complete (exported, or evaluated); the actions it took."""
    rep.log = lambda msg: print(f"[{job.rel_dir}] {msg}", flush=True)
    if isinstance(job, PretrainJob):
        rep.ensure_pretrain(job.variant, job.pretrain_seed)
    elif isinstance(job, ProbeJob):
        rep.ensure_probe(job.variant, job.seeds, job.target)
    else:
        rep.ensure_finetune(job)
    return rep.actions


def dependencies(pretrains: Sequence[PretrainJob], finetunes: Sequence[FinetuneJob],
                 probes: Sequence[ProbeJob] = ()) -> dict[Job, frozenset[Job]]:
    """Every job of the lists -> the jobs of the lists it needs first: a fine-tuning of a pre-trained variant its
    pre-training, a two-stage run its stage-1 run, the probe of a pre-trained encoder its first pre-training (a
    needed job missing from the lists is taken as complete). In the order jobs should start when ready: the
    pre-trainings first, then the probes, then the fine-tunings in plan order."""
    known: set[Job] = {*pretrains, *probes, *finetunes}
    graph: dict[Job, frozenset[Job]] = {p: frozenset() for p in pretrains}
    for probe in probes:
        needs = {PretrainJob(probe.variant)} if variant(probe.variant).pretrained else set()
        graph[probe] = frozenset(n for n in needs if n in known)
    for job in finetunes:
        needs = {stage1_job(job)}
        if variant(job.variant).pretrained:
            needs.add(PretrainJob(job.variant, job.pretrain_seed))
        graph[job] = frozenset(n for n in needs if n in known)
    return graph


def run_jobs(rep: Reproduction, pretrains: Sequence[PretrainJob], finetunes: Sequence[FinetuneJob], workers: int,
             threads: int, log: Callable[[str], None] = print,
             probes: Sequence[ProbeJob] = ()) -> list[tuple[str, str]]:
    """Make every job complete in ``workers`` processes of ``threads`` torch threads each, each job started as soon
    as the jobs it needs (:func:`dependencies`) are complete; the actions taken (run dir, the state found). A failed
    run is a :class:`ReproduceError` naming it (and the runs left waiting for it), after the runs already going
    have finished."""
    if workers < 1 or threads < 1:
        raise ValueError(f"run_jobs: workers {workers} and threads {threads} must be >= 1")
    graph = dependencies(pretrains, finetunes, probes)
    actions: list[tuple[str, str]] = []
    # what a worker gets: a picklable logger (each worker replaces it with a prefixed one) and empty records
    template = dataclasses.replace(rep, log=print, actions=[], commands=[], missing=[])
    context = multiprocessing.get_context("spawn")  # no fork of a process holding torch threads
    log(f"reproduce: {len(pretrains)} pre-trainings, {len(finetunes)} fine-tuning runs and {len(probes)} probes in "
        f"{min(workers, len(graph))} processes x {threads} threads")
    waiting, done, failed = dict(graph), set(), []
    with ProcessPoolExecutor(max_workers=max(1, min(workers, len(graph))), mp_context=context,
                             initializer=_init_worker, initargs=(threads,)) as pool:
        running: dict = {}
        while waiting or running:
            if not failed:
                for job in [j for j, needs in waiting.items() if needs <= done][:workers - len(running)]:
                    running[pool.submit(_run_one, template, job)] = job
                    del waiting[job]
            if not running:
                break
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in finished:
                job = running.pop(future)
                try:
                    actions += future.result()
                    done.add(job)
                except Exception as e:  # noqa: BLE001 -- reported with the run's name below
                    failed.append(f"{job.rel_dir}: {type(e).__name__}: {e}")
    if failed:
        left = "".join(f"\n  not started: {j.rel_dir}" for j in waiting)
        raise ReproduceError("a run failed in a worker process:\n  " + "\n  ".join(failed) + left)
    return actions


__all__ = ["PretrainJob", "ProbeJob", "dependencies", "run_jobs"]
