"""The Ray executor: a stage's work units on a pool of Ray actors (``pip install 'semloc[ray]'``).

* One pool of ``num_workers`` actors (worker processes) for the executor's life (a pipeline run);
  for each task (stage) every actor calls ``task.setup(*setup_args)`` once, on its first unit, so
  models are loaded once per worker and stage, from the config. The setup arguments are put in the
  object store once and shared by all actors.
* The driver reads each unit's inputs (``task.load``) and passes them as task arguments: they travel
  through Ray's object store, workers need no shared filesystem. Results come back to the driver,
  which alone writes the stores.
* At most two units are in flight per actor (one running, one transferring) and at most
  ``4 × num_workers`` units are ahead of the next one to yield, so memory stays bounded.
* A unit whose task raised, or whose actor died (killed, out of memory, node lost), is resubmitted,
  up to ``max_retries`` times; a dead actor is replaced by a new one. Then :class:`ExecutorError`
  names the unit's images / pairs / queries and the last error, in one line. Units yielded before
  are untouched (the caller has written them).
* ``address: local`` starts a Ray instance (``num_workers × num_cpus`` CPUs, the configured object
  store, session files under ``temp_dir``) and :meth:`close` stops it; ``auto`` / ``ray://…`` connect
  to a running cluster and :meth:`close` only disconnects; without an address, a Ray this process
  initialised itself is used. Nothing else starts a cluster.
"""

from __future__ import annotations

import hashlib
import logging
import os
import resource
import sys
import tempfile
import time
from collections import deque
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, cast

import ray
from ray.exceptions import GetTimeoutError, RayActorError, RayError, RayTaskError

from semloc.runtime.units import ExecutorConfig, ExecutorError, Task, WorkerFn, WorkUnit, progress

logger = logging.getLogger(__name__)

#: units in flight per actor (one running, one on its way)
IN_FLIGHT_PER_WORKER = 2
#: how many units may finish ahead of the next one to yield, per worker
AHEAD_PER_WORKER = 4
#: longest Ray temp folder used as is: Ray adds ~60 bytes (session_<date>_<pid>/sockets/plasma_store)
#: and Linux limits Unix socket paths to 107 bytes
MAX_TEMP_DIR_CHARS = 40


class _UnitWorker:
    """The actor: a worker process kept for the executor's life. The first unit of a task builds
    the task's worker function (loads its model) from the setup arguments; later units reuse it."""

    def __init__(self, threads: int):
        self.threads = threads
        self.task_key = ""
        self.fn: WorkerFn | None = None

    def pid(self) -> int:
        return os.getpid()

    def peak_rss_mb(self) -> float:
        """Peak resident memory of this worker process so far (MiB)."""
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    def run(self, task_key: str, setup: Any, args_box: list, payload: Any) -> Any:
        if task_key != self.task_key or self.fn is None:
            self.fn = None  # free the previous stage's model first
            self.fn = setup(*ray.get(args_box[0]))
            self.task_key = task_key
            if "torch" in sys.modules:  # a learned model: as many torch threads as reserved CPUs
                sys.modules["torch"].set_num_threads(self.threads)
            if "cv2" in sys.modules:
                sys.modules["cv2"].setNumThreads(self.threads)
        return self.fn(payload)


def temp_link(folder: Path) -> Path:
    """The short link semloc makes to a Ray temp folder whose path is too long (see RayExecutor)."""
    return Path(tempfile.gettempdir()) / f"semloc-ray-{hashlib.sha1(str(folder).encode()).hexdigest()[:10]}"


def _one_line(err: BaseException) -> str:
    """The root cause of a Ray error as ``Type: first line``."""
    cause: BaseException = err
    if isinstance(err, RayTaskError):
        inner = getattr(err, "cause", None)
        if isinstance(inner, BaseException):
            cause = inner
    if isinstance(cause, RayActorError):
        return "the worker process died (killed, out of memory or its node was lost)"
    text = str(cause).strip().splitlines()
    return f"{type(cause).__name__}: {text[0] if text else ''}".rstrip(": ")


class RayExecutor:
    """Work units on Ray actors; see the module docstring."""

    kind = "ray"
    remote = True

    def __init__(self, conf: ExecutorConfig, temp_dir: str | Path | None = None):
        self.conf = conf
        #: a Ray started for the run (address=local) runs on this machine; a cluster's nodes may not see
        #: this machine's files, so tasks ship the file contents their workers need
        self.shared_filesystem = conf.address == "local"
        self._owns_ray = False
        #: PIDs of the actors of the running map_units call (refs until resolved), for logs and tests
        self._pid_refs: list[Any] = []
        #: actors replaced because they died, over the executor's life
        self.restarts = 0
        #: unit attempts that failed (task error or worker death), over the executor's life
        self.failed_attempts = 0
        #: the largest peak resident memory of a worker process seen after a stage (MiB)
        self.worker_peak_rss_mb = 0.0
        self.num_workers = 0
        self._pool: list[Any] = []
        self._task_count = 0
        self._actor_cls = ray.remote(_UnitWorker)
        self._started = False
        self._temp_dir = temp_dir
        self._link: Path | None = None

    def _start(self) -> None:
        """Start or connect to Ray on first use (a run whose stages are all cached starts nothing)."""
        if self._started:
            return
        if self.conf.address == "local":
            tmp = Path(self.conf.temp_dir or self._temp_dir or "")
            if not str(tmp) or str(tmp) == ".":
                raise ExecutorError("executor.address=local: set executor.temp_dir (Ray's session folder)")
            tmp = tmp.resolve()
            tmp.mkdir(parents=True, exist_ok=True)
            tmp = self._short_path(tmp)
            cpus = max(1, round(self.conf.num_workers * self.conf.num_cpus)) if self.conf.num_workers else None
            kwargs: dict[str, Any] = {
                "num_cpus": cpus,
                "_temp_dir": str(tmp),
                "include_dashboard": False,
                "log_to_driver": False,
            }
            if self.conf.object_store_memory:
                kwargs["object_store_memory"] = self.conf.object_store_memory
            if ray.is_initialized():
                raise ExecutorError("executor.address=local: Ray is already initialised in this process")
            t0 = time.perf_counter()
            try:
                ray.init(**kwargs)
            except Exception as err:  # Ray raises bare Exceptions for a node that does not come up
                ray.shutdown()
                raise ExecutorError(f"executor.address=local: Ray did not start in {tmp}: {_one_line(err)}") from err
            self._owns_ray = True
            logger.info(
                "started a local Ray (%s CPUs, session files in %s) in %.1f s", cpus, tmp, time.perf_counter() - t0
            )
        elif self.conf.address:
            if ray.is_initialized():
                raise ExecutorError(f"executor.address={self.conf.address}: Ray is already initialised in this process")
            try:
                ray.init(address=self.conf.address, log_to_driver=False)
            except Exception as err:  # ConnectionError, or Ray's bare Exceptions
                raise ExecutorError(
                    f"executor.address={self.conf.address}: cannot connect to the Ray cluster: {_one_line(err)}"
                ) from err
            self._owns_ray = True
            logger.info("connected to the Ray cluster at %s", self.conf.address)
        elif not ray.is_initialized():
            raise ExecutorError(
                "executor.kind=ray: no Ray in this process; set executor.address=local (start one for the run) "
                "or auto / ray://HOST:PORT (connect to a running cluster)"
            )
        resources = ray.cluster_resources()
        cluster_cpus = float(resources.get("CPU", 1.0))
        self.num_workers = self.conf.num_workers or max(1, int(cluster_cpus // self.conf.num_cpus))
        if self.num_workers * self.conf.num_cpus > cluster_cpus:
            logger.warning(
                "executor: %d workers × %g CPUs exceed the cluster's %g CPUs; some workers will wait",
                self.num_workers,
                self.conf.num_cpus,
                cluster_cpus,
            )
        self._started = True

    def _short_path(self, folder: Path) -> Path:
        """``folder``, or a short link to it in the system temp folder when its path is too long for
        the Unix sockets Ray creates inside it (107 bytes with Ray's session and socket names)."""
        if len(str(folder)) <= MAX_TEMP_DIR_CHARS:
            return folder
        link = temp_link(folder)
        if link.is_symlink() and Path(os.readlink(link)) == folder:
            pass
        elif link.exists() or link.is_symlink():
            raise ExecutorError(f"executor.temp_dir: {link} exists and is not a link to {folder}; remove it")
        else:
            link.symlink_to(folder, target_is_directory=True)
            self._link = link
        logger.info("Ray's session folder %s is reached through %s (Unix socket paths are limited)", folder, link)
        return link

    # -- pool ----------------------------------------------------------------------------------
    def _new_actor(self) -> Any:
        threads = max(1, int(self.conf.num_cpus))
        # Ray sets OMP_NUM_THREADS of an actor's process to its num_cpus; torch / OpenCV threads are
        # set again when a task's worker function is built
        actor = self._actor_cls.options(num_cpus=self.conf.num_cpus, max_restarts=0, max_task_retries=0).remote(threads)
        self._pid_refs.append(cast(Any, actor).pid.remote())
        return actor

    def _ensure_pool(self) -> None:
        while len(self._pool) < self.num_workers:
            self._pool.append(self._new_actor())

    def worker_pids(self, timeout: float = 60.0) -> list[int]:
        """Process ids of the worker actors started so far (dead ones included)."""
        pids = []
        for ref in list(self._pid_refs):
            try:
                pids.append(int(ray.get(ref, timeout=timeout)))
            except (RayError, GetTimeoutError):
                continue
        return pids

    # -- the loop --------------------------------------------------------------------------------
    def map_units(
        self, task: Task, units: Sequence[WorkUnit], *, desc: str, unit: str = "item"
    ) -> Iterator[tuple[WorkUnit, Any]]:
        units = list(units)
        if not units:
            return
        self._start()
        self._ensure_pool()
        self._task_count += 1
        task_key = f"{task.name}-{self._task_count}"
        args_box = [ray.put(tuple(task.setup_args))]  # boxed: resolved by the worker only when it builds
        pool = self._pool
        load = [0] * len(pool)
        attempts = [0] * len(units)
        pending: deque[int] = deque(range(len(units)))
        inflight: dict[Any, tuple[int, int, Any]] = {}  # ref -> (unit index, pool slot, actor)
        finished: dict[int, Any] = {}
        next_out = 0
        ahead = AHEAD_PER_WORKER * len(pool)
        t0 = time.perf_counter()
        logger.info("%s: %d work units on %d Ray workers", task.name, len(units), len(pool))
        try:
            with progress(units, desc, unit) as bar:
                while next_out < len(units):
                    while pending and pending[0] < next_out + ahead:
                        slot = min(range(len(pool)), key=lambda s: load[s])
                        if load[slot] >= IN_FLIGHT_PER_WORKER:
                            break
                        idx = pending.popleft()
                        ref = pool[slot].run.remote(task_key, task.setup, args_box, task.load(units[idx]))
                        inflight[ref] = (idx, slot, pool[slot])
                        load[slot] += 1
                    if not inflight:  # cannot happen while units are outstanding; guard a tight loop
                        raise ExecutorError(f"{task.name}: no work in flight but {len(units) - next_out} units left")
                    ready, _ = ray.wait(list(inflight), num_returns=1)
                    for ref in ready:
                        idx, slot, actor = inflight.pop(ref)
                        if pool[slot] is actor:
                            load[slot] -= 1
                        try:
                            finished[idx] = ray.get(ref)
                            bar.update(len(units[idx].names))
                        except RayError as err:
                            if not self._failed(task, units[idx], err, attempts, idx):
                                yield from self._drain(units, inflight, finished, next_out, idx)
                                raise ExecutorError(
                                    f"{task.name}: {units[idx].describe()} failed {attempts[idx]} times "
                                    f"(executor.max_retries={self.conf.max_retries}); last error: {_one_line(err)}"
                                ) from None
                            if (isinstance(err, RayActorError) or _actor_died(err)) and pool[slot] is actor:
                                # replace it once, whatever else was in flight on it
                                ray.kill(actor, no_restart=True)
                                pool[slot] = self._new_actor()
                                load[slot] = 0
                                self.restarts += 1
                            pending.appendleft(idx)
                    while next_out in finished:
                        yield units[next_out], finished.pop(next_out)
                        next_out += 1
        except BaseException:
            # a failed or abandoned stage: stop what is still running (the pool is rebuilt on demand)
            for actor in pool:
                ray.kill(actor, no_restart=True)
            self._pool = []
            raise
        peak = self._peak_rss_mb(pool)
        self.worker_peak_rss_mb = max(self.worker_peak_rss_mb, peak)
        logger.info(
            "%s: %d units in %.1f s on Ray; workers' peak memory %.0f MiB",
            task.name,
            len(units),
            time.perf_counter() - t0,
            peak,
        )

    @staticmethod
    def _peak_rss_mb(pool: list[Any]) -> float:
        """The largest peak resident memory among the workers (0 if none answers within 30 s)."""
        try:
            return max(ray.get([a.peak_rss_mb.remote() for a in pool], timeout=30), default=0.0)
        except (RayError, GetTimeoutError):
            return 0.0

    def _failed(self, task: Task, u: WorkUnit, err: RayError, attempts: list[int], idx: int) -> bool:
        """Count a failed attempt; whether the unit may be retried."""
        attempts[idx] += 1
        self.failed_attempts += 1
        logger.debug("%s: %s failed:\n%s", task.name, u.describe(), err)
        if attempts[idx] > self.conf.max_retries:
            return False
        logger.warning(
            "%s: %s failed (attempt %d of %d): %s; retrying",
            task.name,
            u.describe(),
            attempts[idx],
            self.conf.max_retries + 1,
            _one_line(err),
        )
        return True

    @staticmethod
    def _drain(
        units: list[WorkUnit],
        inflight: dict[Any, tuple[int, int, Any]],
        finished: dict[int, Any],
        next_out: int,
        stop: int,
    ) -> Iterator[tuple[WorkUnit, Any]]:
        """Before giving up at unit ``stop``: wait for the units before it that are still running and
        yield every finished one in order up to it, so the caller commits all the work that was done."""
        before = [ref for ref, (i, _, _) in inflight.items() if i < stop]
        if before:
            ray.wait(before, num_returns=len(before))
        for ref in before:
            i, _, _ = inflight.pop(ref)
            try:
                finished[i] = ray.get(ref)
            except RayError:
                continue
        while next_out < stop and next_out in finished:
            yield units[next_out], finished.pop(next_out)
            next_out += 1

    # -- lifecycle -------------------------------------------------------------------------------
    def close(self) -> None:
        if self._pool and ray.is_initialized():
            for actor in self._pool:
                ray.kill(actor, no_restart=True)
        self._pool = []
        if self._owns_ray and ray.is_initialized():
            ray.shutdown()
            self._owns_ray = False
        if self._link is not None:
            self._link.unlink(missing_ok=True)
            self._link = None

    def __enter__(self) -> RayExecutor:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _actor_died(err: RayError) -> bool:
    return isinstance(err, RayTaskError) and isinstance(getattr(err, "cause", None), RayActorError)
