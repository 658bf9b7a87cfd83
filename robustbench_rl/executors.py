"""Executors for independent jobs: in-process, a local process pool, or Ray (an existing cluster or a
local instance). Every executor runs the same function on the same jobs and yields ``(job, result)``
as jobs finish; callers put the results in a stable order, so the executor never changes the rows.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed

EXECUTORS = ("local", "ray")


def _alive(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie, killed and not yet reaped, does not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return True  # no /proc: alive as far as kill says


def _die_with(owner: int, interval: float = 1.0) -> None:
    """A daemon thread that ends this worker once process ``owner`` (the command that made the pool)
    is gone: a killed sweep or training leaves no worker behind. (The pool's forkserver outlives a
    killed owner while its workers hold its pipe, so the workers watch the owner itself.)"""
    import threading
    import time

    def watch() -> None:
        while _alive(owner):
            time.sleep(interval)
        os._exit(1)

    threading.Thread(target=watch, name="die-with-owner", daemon=True).start()


def _init_worker(owner: int | None = None) -> None:
    import torch

    from robustbench_rl.runtime import register_process, tune_process

    if owner is not None:
        _die_with(owner)
    torch.set_num_threads(1)  # one job per core: no oversubscription
    tune_process()
    register_process()  # a user of one core, which trainings beside it count


def _call(fn, job):
    _init_worker()
    return fn(job)


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


def execute(
    fn: Callable, jobs: Sequence, executor: str = "local", workers: int | None = None, address: str | None = None
) -> Iterator[tuple[object, object]]:
    """Run ``fn(job)`` for every job; yields ``(job, result)`` in completion order."""
    if executor not in EXECUTORS:
        raise ValueError(f"unknown executor '{executor}'; valid: {', '.join(EXECUTORS)}")
    if not jobs:
        return
    if executor == "ray":
        yield from _execute_ray(fn, jobs, address, workers)
        return
    workers = min(workers or default_workers(), len(jobs))
    if workers <= 1:
        for job in jobs:
            yield job, fn(job)
        return
    import multiprocessing as mp

    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("forkserver"),
                             initializer=_init_worker, initargs=(os.getpid(),)) as pool:
        futures = {pool.submit(fn, job): job for job in jobs}
        for fut in as_completed(futures):
            yield futures[fut], fut.result()


def _execute_ray(fn, jobs, address, workers):
    try:
        import ray
    except ImportError:
        raise ValueError('--executor ray needs Ray: pip install -e ".[ray]"') from None
    started_here = not ray.is_initialized()
    if started_here:
        kwargs = {"address": address} if address else {"num_cpus": workers or default_workers()}
        ray.init(ignore_reinit_error=True, include_dashboard=False, log_to_driver=False, **kwargs)
    try:
        remote = ray.remote(num_cpus=1)(_call)
        refs = {remote.remote(fn, job): job for job in jobs}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                yield refs[ref], ray.get(ref)
    finally:
        if started_here:
            ray.shutdown()
