"""Executors run cell and prediction jobs: in-process (1 worker), a local process pool, or Ray.

Each worker sets ``torch.set_num_threads(1)`` (oversubscribed threads were measured 13× slower on
2 cores). Jobs are plain dicts and results plain lists of record dicts, so every executor returns
the same records.
"""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any, Callable, Iterable, Iterator

from ddbench.errors import UserError


def _init_worker(threads: int = 1) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))
    import torch

    torch.set_num_threads(threads)


def _run(job: dict[str, Any]) -> tuple[str, list[dict[str, Any]]]:
    """A cell job (its trials' records) or a prediction job (``kind = "prediction"``: one trained
    model's prediction rows), with its id."""
    from ddbench.eval.matrix import run_cell, score_prediction

    if job.get("kind") == "prediction":
        return job["id"], score_prediction(job)
    return job["cell"]["cell_id"], run_cell(job)


def run_local(jobs: list[dict[str, Any]], workers: int) -> Iterator[tuple[str, list[dict[str, Any]]]]:
    if workers <= 1 or len(jobs) <= 1:
        _init_worker(1)
        for job in jobs:
            yield _run(job)
        return
    import multiprocessing as mp

    ctx = mp.get_context("spawn")  # fork after torch has started threads can deadlock
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker) as pool:
        futs = [pool.submit(_run, j) for j in jobs]
        for f in as_completed(futs):
            yield f.result()


def run_ray(jobs: list[dict[str, Any]], workers: int, address: str | None = None
            ) -> Iterator[tuple[str, list[dict[str, Any]]]]:
    try:
        import ray
    except ImportError:
        raise UserError("--executor ray needs the ray extra: pip install 'ddbench[ray]'") from None
    started = False
    if not ray.is_initialized():
        kw: dict[str, Any] = {"ignore_reinit_error": True, "logging_level": "ERROR", "log_to_driver": False,
                              "include_dashboard": False}
        if address:
            ray.init(address=address, **kw)
        else:
            ray.init(num_cpus=max(1, workers), **kw)
        started = True

    @ray.remote(num_cpus=1)
    def remote(job):
        _init_worker(1)
        return _run(job)

    try:
        pending = [remote.remote(j) for j in jobs]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for d in done:
                yield ray.get(d)
    finally:
        if started:
            ray.shutdown()


def executor(name: str, workers: int, address: str | None = None
             ) -> Callable[[list[dict[str, Any]]], Iterable[tuple[str, list[dict[str, Any]]]]]:
    if name == "local":
        return lambda jobs: run_local(jobs, workers)
    if name == "ray":
        return lambda jobs: run_ray(jobs, workers, address)
    raise UserError(f"unknown executor '{name}'; expected local or ray")
