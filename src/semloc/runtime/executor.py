"""Executors: who runs the independent work units of a stage (this process, or a Ray cluster).

A stage cuts its work into :class:`WorkUnit` s (chunks of images, pairs or queries) and hands them,
with a :class:`Task`, to an :class:`Executor`::

    task = Task("match", setup=make_match_worker, setup_args=(matcher_conf,), load=read_pair_features)
    for unit, result in executor.map_units(task, units, desc="match nn", unit="pair"):
        store.put(...)                                    # the driver alone writes the stores

* ``Task.setup(*setup_args)`` builds the per-worker function (it loads the model): it runs once per
  worker, from the *config*, never from a pickled model. ``setup`` must be a module-level function.
* ``Task.load(unit)`` runs on the driver just before the unit is submitted: it reads the unit's inputs
  (image bytes, feature arrays) so that workers need no shared filesystem.
* Results come back in unit order (a unit that finished early waits in a bounded buffer), so the
  driver writes the stores in the same order whatever the number of workers; determinism of the
  results themselves comes from the stages' per-image / per-pair / per-query seeds.
* One tqdm bar per call, fed by completed units (its total counts items, e.g. images).

:class:`LocalExecutor` runs everything in this process through the same ``setup``/``load`` path.
:class:`ProcessExecutor` (``executor.kind=processes``) runs the units on a pool of worker processes
on this machine, each with ``num_cpus`` threads: on a CPU whose cores one process cannot keep busy
(one torch process with 2 threads used ~1.3 of 2 cores in benchmarks/speed.py) two one-thread
workers get more done. The Ray executor lives in :mod:`semloc.runtime.ray_executor` (``pip install 'semloc[ray]'``). The executor
never changes results, so its config is not part of any stage's cache key.
"""

from __future__ import annotations

import logging
import multiprocessing
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from pathlib import Path
from typing import Any, Self

from semloc.runtime.threads import apply_thread_policy, available_cpus
from semloc.runtime.units import (
    EXECUTOR_KINDS,
    Executor,
    ExecutorConfig,
    ExecutorError,
    Task,
    WorkerFn,
    WorkUnit,
    chunk_size,
    make_units,
    progress,
)

__all__ = [
    "EXECUTOR_KINDS",
    "Executor",
    "ExecutorConfig",
    "ExecutorError",
    "LocalExecutor",
    "ProcessExecutor",
    "Task",
    "WorkUnit",
    "WorkerFn",
    "as_executor",
    "build_executor",
    "chunk_size",
    "iter_results",
    "make_units",
    "progress",
]

logger = logging.getLogger(__name__)


class LocalExecutor:
    """Everything in this process, one unit after the other (the default)."""

    kind = "local"
    remote = False
    shared_filesystem = True

    def __init__(self, conf: ExecutorConfig | None = None):
        self.conf = conf or ExecutorConfig()

    def map_units(
        self, task: Task, units: Sequence[WorkUnit], *, desc: str, unit: str = "item"
    ) -> Iterator[tuple[WorkUnit, Any]]:
        units = list(units)
        if not units:
            return
        worker = task.local_worker or task.setup(*task.setup_args)
        with progress(units, desc, unit) as bar:
            for u in units:
                result = worker(task.load(u))
                bar.update(len(u.names))
                yield u, result

    def close(self) -> None:
        pass

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# -- worker processes on this machine -----------------------------------------------------------------

#: the worker function of this worker process (built once by :func:`_start_worker`)
_PROCESS_WORKER: WorkerFn | None = None


def _start_worker(setup: Callable[..., WorkerFn], setup_args: tuple[Any, ...], threads: int) -> None:
    """Pool initializer: the thread policy first (before the task's module imports torch), then the
    worker function from the config."""
    global _PROCESS_WORKER
    apply_thread_policy(threads)
    _PROCESS_WORKER = setup(*setup_args)


def _run_in_worker(payload: Any) -> Any:
    assert _PROCESS_WORKER is not None, "worker process started without its task"
    return _PROCESS_WORKER(payload)


class ProcessExecutor(LocalExecutor):
    """The units of a call on ``num_workers`` processes of this machine (started per call with the
    ``spawn`` method, so no torch or OpenMP state is forked); results in unit order, at most two
    units per worker in flight. Workers share the filesystem (``shared_filesystem``), not memory
    (``remote``). As on
    Ray, each worker builds its function from the task's config (``setup``); ``local_worker`` is
    used only where no pool is started (one worker, or one unit)."""

    kind = "processes"
    remote = True
    shared_filesystem = True

    def __init__(self, conf: ExecutorConfig | None = None):
        self.conf = conf or ExecutorConfig(kind="processes")
        self.threads = max(1, int(self.conf.num_cpus))
        self.num_workers = self.conf.num_workers or max(1, int(available_cpus() // self.threads))

    def map_units(
        self, task: Task, units: Sequence[WorkUnit], *, desc: str, unit: str = "item"
    ) -> Iterator[tuple[WorkUnit, Any]]:
        units = list(units)
        if not units:
            return
        if self.num_workers == 1 or len(units) == 1:  # no pool for one worker's worth of work
            yield from LocalExecutor(self.conf).map_units(task, units, desc=desc, unit=unit)
            return
        workers = min(self.num_workers, len(units))
        pool = ProcessPoolExecutor(
            workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_start_worker,
            initargs=(task.setup, task.setup_args, self.threads),
        )
        pending: deque[tuple[WorkUnit, Future[Any]]] = deque()
        todo = iter(units)
        try:
            with progress(units, desc, unit) as bar:
                for u in todo:
                    pending.append((u, pool.submit(_run_in_worker, task.load(u))))
                    if len(pending) >= 2 * workers:
                        break
                while pending:
                    u, future = pending.popleft()
                    try:
                        result = future.result()
                    except Exception as err:
                        raise ExecutorError(f"{task.name}: {u.describe()} failed: {type(err).__name__}: {err}") from err
                    nxt = next(todo, None)
                    if nxt is not None:
                        pending.append((nxt, pool.submit(_run_in_worker, task.load(nxt))))
                    bar.update(len(u.names))
                    yield u, result
        finally:
            for _, future in pending:
                future.cancel()
            pool.shutdown(wait=True, cancel_futures=True)


def build_executor(conf: ExecutorConfig | None, temp_dir: str | Path | None = None) -> Executor:
    """The executor ``conf`` asks for. ``temp_dir`` is the default Ray session folder (the run's
    output folder, e.g. ``<output>/ray``) used when ``conf.temp_dir`` is empty."""
    conf = conf or ExecutorConfig()
    if conf.kind == "local":
        return LocalExecutor(conf)
    if conf.kind == "processes":
        return ProcessExecutor(conf)
    try:
        from semloc.runtime import ray_executor  # optional dependency: imported only when asked for
    except ImportError as err:
        raise ExecutorError(
            f"executor.kind=ray needs Ray: pip install 'semloc[ray]' ({type(err).__name__}: {err})"
        ) from None
    return ray_executor.RayExecutor(conf, temp_dir=temp_dir)


def as_executor(
    executor: Executor | ExecutorConfig | None, temp_dir: str | Path | None = None
) -> tuple[Executor, bool]:
    """``(executor, owned)``: an executor given as itself, as a config or as None (local); ``owned``
    says the caller built it here and must close it."""
    if executor is None:
        return LocalExecutor(), True
    if isinstance(executor, ExecutorConfig):
        return build_executor(executor, temp_dir), True
    return executor, False


def iter_results(pairs: Iterable[tuple[WorkUnit, Any]]) -> Iterator[tuple[str, Any]]:
    """Flatten ``(unit, [result per item])`` into ``(name, result)`` in item order."""
    for u, results in pairs:
        yield from zip(u.names, results)
