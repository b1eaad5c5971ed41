"""Where jobs run: worker processes (each with one inference thread) or a Ray cluster, the results
handed back as each job finishes."""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Iterator

from planner_core.evaluation.jobs import Backend, EvalConfig, EvalError, Job, Row, evaluate_job
from planner_core.runtime.interrupts import ignore_stop_signals
from planner_core.runtime.progress import progress_bar
from planner_core.runtime.threads import inference_threads

Items = list[tuple[Row, dict | None]]


def _indexed(numbered: tuple[int, Job]) -> tuple[int, Items]:
    index, job = numbered
    return index, evaluate_job(job)


def run_jobs(jobs: list[Job], config: EvalConfig, on_done: Callable[[Job, Items], None]) -> None:
    """Run every job; `on_done(job, items)` is called as each finishes (in the order they finish,
    so that an interrupted run keeps what it did)."""
    if not jobs:
        return
    bar = progress_bar(total=len(jobs), desc="eval", unit="scene", disable=not config.progress)

    def finished(index: int, items: Items) -> None:
        on_done(jobs[index], items)
        bar.update()

    try:
        if config.backend is Backend.RAY:
            for index, items in _run_ray(jobs):
                finished(index, items)
        elif config.workers == 1:
            with inference_threads():  # as the worker processes do (1 thread each), less one core
                for index, job in enumerate(jobs):
                    finished(index, evaluate_job(job))
        else:
            ctx = multiprocessing.get_context("spawn")  # no inherited torch or BLAS threads
            with ctx.Pool(min(config.workers, len(jobs)), initializer=_worker_init) as pool:
                for index, items in pool.imap_unordered(_indexed, enumerate(jobs), chunksize=1):
                    finished(index, items)
            # leaving the block terminates the workers, on Ctrl-C too
    finally:
        bar.close()


def _worker_init() -> None:
    ignore_stop_signals()  # Ctrl-C reaches the whole process group; the parent stops the workers
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass


def _run_ray(jobs: list[Job]) -> Iterator[tuple[int, Items]]:
    """The same jobs as Ray tasks (on the cluster `ray.init()` finds through RAY_ADDRESS, or a
    local one), yielded as (index, items) in the order they finish."""
    try:
        import ray
    except ImportError:
        raise EvalError("--backend ray needs Ray, which is not installed: pip install 'heatviz[ray]'") from None
    if not ray.is_initialized():
        ray.init(address=os.environ.get("RAY_ADDRESS"), ignore_reinit_error=True, log_to_driver=False,
                 include_dashboard=False)
    task = ray.remote(num_cpus=1)(evaluate_job)
    index_of = {task.remote(job): index for index, job in enumerate(jobs)}
    pending = list(index_of)
    try:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                yield index_of[ref], ray.get(ref)
    finally:
        for ref in pending:  # interrupted: stop what has not run
            ray.cancel(ref, force=True)
