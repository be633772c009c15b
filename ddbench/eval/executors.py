"""Executors run cell and prediction jobs: in-process (1 worker), a local process pool, or Ray.

An executor is given the jobs and the ``work`` function that runs one (``work(job) -> (id, records)``;
the matrix passes :func:`ddbench.eval.matrix.run_job`). It must be a module-level function, so that a
spawned worker or a Ray node finds it by name; the executors import no experiment code themselves.

Each worker sets ``torch.set_num_threads(1)`` (oversubscribed threads were measured 13× slower on
2 cores). Jobs are plain dicts and results plain lists of record dicts, so every executor returns
the same records.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing as mp
import os
import signal
import socket
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any, Callable, Iterable, Iterator

import torch

from ddbench.errors import UserError


def die_with_parent(parent: int | None = None) -> bool:
    """Have the kernel SIGKILL this process when its parent dies (Linux ``prctl(PR_SET_PDEATHSIG,
    SIGKILL)`` through ctypes), so a ``kill -9`` of ``eval matrix --workers N`` leaves no worker behind.

    Chosen over a parent-PID watchdog thread: the kernel delivers it at once, even to a worker stuck in
    native code (MuJoCo, a torch kernel), and it costs nothing while the parent lives. No watchdog is
    kept as a fallback, so on other systems this is a no-op (returns False). ``parent``: the PID the
    worker was started by; if it died before the call (the worker was re-parented), exit now. The
    signal follows the parent *thread* that spawned the worker: the pools here are driven from the
    caller's thread, which lives as long as the pool."""

    if not sys.platform.startswith("linux"):
        return False

    PR_SET_PDEATHSIG = 1
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) != 0:
            return False
    except (OSError, AttributeError):
        return False
    if parent is not None and os.getppid() != parent:      # the parent died before prctl: follow it
        os._exit(1)
    return True


def stop_pool(pool: ProcessPoolExecutor) -> None:
    """Cancel a pool's pending jobs and terminate its workers now (their jobs in flight are lost; a
    cell is never stored half, a training resumes from its last checkpoint). The workers ignore SIGINT
    (:func:`_init_worker`), so on Ctrl-C this is what stops them instead of waiting for their jobs."""
    procs = list((getattr(pool, "_processes", None) or {}).values())    # shutdown() drops the table
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.terminate()


def _init_worker(threads: int = 1, parent: int | None = None) -> None:
    """A pool worker's set-up (``parent``: the PID of the process that starts the pool, given only to
    spawned workers: they die with it); called with ``parent=None`` when work runs in this process."""
    if parent is not None:
        die_with_parent(parent)
        signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C is the parent's to handle (it stops us)
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))

    torch.set_num_threads(threads)


#: what runs one job: ``work(job) -> (job id, its records)``
Work = Callable[[dict[str, Any]], tuple[str, list[dict[str, Any]]]]


def run_local(jobs: list[dict[str, Any]], workers: int, threads: int = 1, *, work: Work
              ) -> Iterator[tuple[str, list[dict[str, Any]]]]:
    """Run ``work`` on each of ``jobs`` in ``workers`` spawned processes (here when 1), each with ``threads``
    torch threads."""
    if workers <= 1 or len(jobs) <= 1:
        _init_worker(threads)
        for job in jobs:
            yield work(job)
        return

    ctx = mp.get_context("spawn")  # fork after torch has started threads can deadlock
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                             initargs=(threads, os.getpid())) as pool:
        futs = [pool.submit(work, j) for j in jobs]
        try:
            for f in as_completed(futs):
                yield f.result()
        except BaseException:       # a failed write, Ctrl-C, a closed generator: start no further job
            stop_pool(pool)
            raise


#: seconds to wait for a Ray head to accept a TCP connection before calling its address unreachable
RAY_CONNECT_TIMEOUT_S = 5.0


def _ray():
    try:
        import ray
    except ImportError:
        raise UserError("--executor ray needs the ray extra: pip install 'ddbench[ray]'") from None
    return ray


#: ray.init's options here: quiet, no dashboard
_RAY_KW: dict[str, Any] = {"ignore_reinit_error": True, "logging_level": "ERROR", "log_to_driver": False,
                           "include_dashboard": False}


@contextlib.contextmanager
def _stderr_to_nowhere():
    """Point file descriptor 2 at /dev/null for the block (native code's logging included)."""
    sys.stderr.flush()
    saved = os.dup(2)
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), 2)
    try:
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def check_ray_address(address: str, what: str = "--ray") -> str:
    """``address`` if it names a Ray head that accepts a connection, else a one-line :class:`UserError`
    (exit 2), before the caller writes anything.

    ``HOST:PORT`` (the GCS address ``ray start --head`` prints), ``ray://HOST:PORT`` (Ray Client) or
    ``auto`` (left to :func:`ray_session`). A refused or timed-out TCP connection
    (:data:`RAY_CONNECT_TIMEOUT_S`) fails here at once, because ``ray.init`` on a dead address retries for
    about a minute and then fails with a traceback; joining the cluster is :func:`ray_session`'s."""
    if address == "auto":
        return address
    hostport = address.split("://", 1)[1] if "://" in address else address
    host, sep, port = hostport.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise UserError(f"{what} {address!r}: expected HOST:PORT of a Ray head (or ray://HOST:PORT, or auto)")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=RAY_CONNECT_TIMEOUT_S):
            pass
    except OSError as err:
        raise UserError(f"{what} {address}: no Ray cluster answers there ({err.strerror or err}); start one "
                        "with `ray start --head` or check the address") from None
    return address


@contextlib.contextmanager
def ray_session(executor_name: str, workers: int, address: str | None = None, what: str = "--ray"):
    """The block runs connected to Ray when ``executor_name`` is "ray": the cluster at ``address``, else a
    local one of ``workers`` CPUs; one connection for the whole block, so every training, scoring and
    cell job of a run shares the cluster's worker processes (each new connection would start them and
    re-import the package again). Already connected, or another executor: nothing to do. A failure to
    join (something else answers at the address) is a one-line :class:`UserError`, Ray's page of retry
    logging silenced."""
    if executor_name != "ray":
        yield
        return
    ray = _ray()
    if ray.is_initialized():
        yield
        return
    if address:
        check_ray_address(address, what)
        try:
            with _stderr_to_nowhere():        # Ray's C++ client logs each retry to fd 2 (a page of lines)
                ray.init(address=address, **_RAY_KW)
        except (ConnectionError, RuntimeError, ValueError) as err:
            raise UserError(f"{what} {address}: could not join a Ray cluster there "
                            f"({str(err).strip().splitlines()[-1]})") from None
    else:
        ray.init(num_cpus=max(1, workers), **_RAY_KW)
    try:
        yield
    finally:
        ray.shutdown()


def run_ray(jobs: list[dict[str, Any]], workers: int, address: str | None = None, threads: int = 1, *,
            work: Work) -> Iterator[tuple[str, list[dict[str, Any]]]]:
    """``work`` on each job as a Ray task of ``threads`` CPUs, inside :func:`ray_session` (the caller's
    session when it holds one)."""
    ray = _ray()
    with ray_session("ray", workers, address, "--address"):

        @ray.remote(num_cpus=threads)
        def remote(job):
            _init_worker(threads)
            return work(job)

        pending = [remote.remote(j) for j in jobs]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for d in done:
                yield ray.get(d)


def executor(name: str, workers: int, address: str | None = None, threads: int = 1, *, work: Work
             ) -> Callable[[list[dict[str, Any]]], Iterable[tuple[str, list[dict[str, Any]]]]]:
    """The job runner ``name`` (local | ray): ``work`` on each job in ``workers`` processes of ``threads``
    torch threads each."""
    if name == "local":
        return lambda jobs: run_local(jobs, workers, threads, work=work)
    if name == "ray":
        return lambda jobs: run_ray(jobs, workers, address, threads, work=work)
    raise UserError(f"unknown executor '{name}'; expected local or ray")
