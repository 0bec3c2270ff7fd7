"""Fine-tuning runs of one reproduction side by side: ``unim2ae reproduce --jobs N``.

The fine-tuning runs of a plan are independent once the pre-training exports exist, except a two-stage fusion
run, which starts from its LiDAR-only stage-1 run. So the pre-trainings stay in the calling process, then the runs
without a stage 1 go to ``N`` worker processes, then the runs with one. Each worker drives one run at a time with
the same :meth:`Reproduction.ensure_finetune` as the sequential path (skip / resume / start, then evaluate), on
``threads`` torch threads, so a run's directory is the same whichever path made it. The caller then collects the
rows from the completed runs as usual.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor

from unim2ae.experiments.runner import FinetuneJob, ReproduceError, Reproduction, stage1_job


def _init_worker(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)


def _finetune_one(rep: Reproduction, job: FinetuneJob) -> list[tuple[str, str]]:
    """Worker: make ``job`` complete and evaluated; the actions it took."""
    rep.log = lambda msg: print(f"[{job.rel_dir}] {msg}", flush=True)
    rep.ensure_finetune(job)
    return rep.actions


def waves(jobs: Sequence[FinetuneJob]) -> list[list[FinetuneJob]]:
    """``jobs`` in the order they may run: those without a stage-1 run, then those with one (whose stage 1 is in
    the first wave or already complete)."""
    first = [j for j in jobs if stage1_job(j) is None]
    second = [j for j in jobs if stage1_job(j) is not None]
    return [w for w in (first, second) if w]


def run_finetunes(rep: Reproduction, jobs: Sequence[FinetuneJob], workers: int, threads: int,
                  log: Callable[[str], None] = print) -> list[tuple[str, str]]:
    """Make every job of ``jobs`` complete in ``workers`` processes of ``threads`` torch threads each; the actions
    taken (run dir, the state found). A failed run is a :class:`ReproduceError` naming it, after the other runs of
    its wave have finished."""
    if workers < 1 or threads < 1:
        raise ValueError(f"run_finetunes: workers {workers} and threads {threads} must be >= 1")
    actions: list[tuple[str, str]] = []
    # what a worker gets: a picklable logger (each worker replaces it with a prefixed one) and empty records
    template = dataclasses.replace(rep, log=print, actions=[], commands=[], missing=[])
    context = multiprocessing.get_context("spawn")  # no fork of a process holding torch threads
    for wave in waves(jobs):
        log(f"reproduce: {len(wave)} fine-tuning runs in {min(workers, len(wave))} processes x {threads} threads")
        failed: list[str] = []
        with ProcessPoolExecutor(max_workers=min(workers, len(wave)), mp_context=context,
                                 initializer=_init_worker, initargs=(threads,)) as pool:
            futures = [(job, pool.submit(_finetune_one, template, job)) for job in wave]
            for job, future in futures:
                try:
                    actions += future.result()
                except Exception as e:  # noqa: BLE001 -- reported with the run's name below
                    failed.append(f"{job.rel_dir}: {type(e).__name__}: {e}")
        if failed:
            raise ReproduceError("fine-tuning failed in a worker process:\n  " + "\n  ".join(failed))
    return actions


__all__ = ["run_finetunes", "waves"]
