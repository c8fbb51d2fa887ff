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
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, as_completed, wait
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
    preload: Sequence[str | Callable[[], object]] = (), finish: bool = False,
) -> Iterator[tuple[int, Any]]:  # fmt: skip
    """``(i, fn(*jobs[i]))`` as each job finishes: here, one after the other (``workers``
    <= 1), on a process pool whose workers die with us, or on a Dask ``client``. An error
    in a job is raised here and cancels the jobs not started. A stop (KeyboardInterrupt)
    cancels them too and ends the jobs running on the pool at once; with ``finish``, those
    jobs take it as a stop of their own instead (a KeyboardInterrupt raised in ``fn``, which
    ``fn`` handles: a replay finishes its outputs), their results are yielded, and then the
    stop is raised. ``preload``: modules this process imports, or functions it calls,
    before a pool forks (what every job loads), which the workers then inherit instead of
    each loading them (one load alone is also faster than two side by side: LFD's compiled
    recursions, docs/datasets.md)."""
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
    import multiprocessing as mp

    stopping = mp.Event() if finish else None
    with ProcessPoolExecutor(min(workers, len(jobs)), initializer=_worker,
                             initargs=(stopping,)) as pool:  # fmt: skip
        call = (_stoppable, fn) if finish else (fn,)
        pending = {pool.submit(*call, *job): i for i, job in enumerate(jobs)}
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    yield pending.pop(fut), fut.result()
        except BaseException as exc:
            for fut in pending:
                fut.cancel()
            if not isinstance(exc, KeyboardInterrupt):
                raise
            if stopping is None:
                _kill_workers(pool)
                raise
            stopping.set()  # the jobs queued but not started return at once
            _signal_workers(pool)
            try:
                for fut in as_completed([f for f in pending if not f.cancelled()]):
                    if fut.exception() is None and not isinstance(fut.result(), _NotStarted):
                        yield pending[fut], fut.result()
            except BaseException:  # a second stop, or a worker lost: end them all
                _kill_workers(pool)
                raise
            raise


class _NotStarted:
    """What a job of a ``finish`` pool returns when the stop came before it started."""


#: in a worker of a ``finish`` pool: the parent's stop (an Event), else None
_STOPPING: Any = None


def _worker(stopping: Any) -> None:
    """A pool worker's start: it dies with its parent; in a ``finish`` pool it passes over
    stops (Ctrl-C, SIGTERM) but while it runs a job (:func:`_stoppable`), so that one that
    lands while it waits for work prints no traceback."""
    global _STOPPING
    die_with_parent()
    _STOPPING = stopping
    if stopping is not None:
        _on_stop(_pass)


def _pass(_signum: int, _frame: object) -> None:
    """A stop passed over: a handler that does nothing, not SIG_IGN, which Python calls a
    race (an OSError printed as a traceback) for a signal it had taken but not yet handled
    when the handler became SIG_IGN."""


def _on_stop(handler: Callable[[int, Any], None]) -> None:
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handler)


def _stoppable(fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)`` in a ``finish`` pool's worker: the first stop while it runs is a
    KeyboardInterrupt in it (later ones are ignored, so that it can finish its outputs);
    not run at all once the parent has stopped."""

    def stop(_signum: int, _frame: object) -> None:
        _on_stop(_pass)
        raise KeyboardInterrupt

    _on_stop(stop)
    try:
        if _STOPPING is not None and _STOPPING.is_set():
            return _NotStarted()
        return fn(*args)
    finally:
        _on_stop(_pass)


def _signal_workers(pool: ProcessPoolExecutor) -> None:
    """SIGTERM to a pool's workers: a stop sent to this process alone (a service manager's
    SIGTERM) reaches the jobs they run."""
    for proc in _processes(pool):
        if proc.pid is not None:
            try:
                os.kill(proc.pid, signal.SIGTERM)
            except ProcessLookupError:  # ended already
                pass


def _kill_workers(pool: ProcessPoolExecutor) -> None:
    """End a pool's workers at once on a stop (Ctrl-C, or SIGTERM sent to this process
    alone, which they would not see): waiting for their running jobs took as long as a job
    (5 s on a grid of 4,000 steps). A job's files are written under ``.tmp`` names and its
    marker last, so a rerun redoes the jobs cut short and removes what they left; killed,
    they print nothing."""
    for proc in _processes(pool):
        proc.kill()


def _processes(pool: ProcessPoolExecutor) -> list[Any]:
    """A pool's worker processes (``concurrent.futures`` keeps them in a private
    attribute; none if a Python version does not)."""
    return list((getattr(pool, "_processes", None) or {}).values())
