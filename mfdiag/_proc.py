"""Child processes die with their parent, and the one way jobs run on workers.

A worker (the replay's background writer, a pool worker of ``datasets generate`` or of
``tune``) asks the kernel to kill it when its parent dies, even by ``kill -9`` (Linux
``prctl(PR_SET_PDEATHSIG)``); elsewhere this does nothing and the documented behaviour is
what the platform's pools do.
"""

from __future__ import annotations

import importlib
import os
import signal
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any

__all__ = ["die_with_parent", "run_jobs"]

_PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    """Make this process be killed when its parent dies (Linux); a no-op elsewhere."""
    import ctypes

    parent = os.getppid()
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL))
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # the parent died before the request: follow it now
        os._exit(1)


def run_jobs(
    fn: Callable[..., Any], jobs: Sequence[tuple[Any, ...]], workers: int = 1, client: Any = None,
    preload: Sequence[str | Callable[[], object]] = (),
) -> Iterator[tuple[int, Any]]:  # fmt: skip
    """``(i, fn(*jobs[i]))`` as each job finishes: here, one after the other (``workers``
    <= 1), on a process pool whose workers die with us, or on a Dask ``client``. An error
    in a job is raised here and cancels the jobs not started; a stop (KeyboardInterrupt)
    also ends the jobs running on the pool. ``preload``: modules this
    process imports, or functions it calls, before a pool forks (what every job loads),
    which the workers then inherit instead of each loading them (one load alone is also
    faster than two side by side: LFD's compiled recursions, docs/datasets.md)."""
    if client is not None:
        from distributed import as_completed as dask_completed

        futures = [client.submit(fn, *job, pure=False) for job in jobs]
        index = {f.key: i for i, f in enumerate(futures)}
        for fut in dask_completed(futures):
            yield index[fut.key], fut.result()
        return
    if workers <= 1 or len(jobs) < 2:
        for i, job in enumerate(jobs):
            yield i, fn(*job)
        return
    for load in preload:
        if isinstance(load, str):
            importlib.import_module(load)
        else:
            load()
    with ProcessPoolExecutor(min(workers, len(jobs)), initializer=die_with_parent) as pool:
        pending = {pool.submit(fn, *job): i for i, job in enumerate(jobs)}
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    yield pending.pop(fut), fut.result()
        except BaseException as exc:
            for fut in pending:
                fut.cancel()
            if isinstance(exc, KeyboardInterrupt):
                _kill_workers(pool)
            raise


def _kill_workers(pool: ProcessPoolExecutor) -> None:
    """End a pool's workers at once on a stop (Ctrl-C, or SIGTERM sent to this process
    alone, which they would not see): waiting for their running jobs took as long as a job
    (5 s on a grid of 4,000 steps). A job's files are written under ``.tmp`` names and its
    marker last, so a rerun redoes the jobs cut short and removes what they left; killed,
    they print nothing."""
    for proc in list((getattr(pool, "_processes", None) or {}).values()):
        proc.kill()
