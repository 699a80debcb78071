"""The shared vocabulary of the executors: their config, work units, tasks and the protocol.

A stage cuts its work into :class:`WorkUnit` s and hands them, with a :class:`Task`, to an
:class:`Executor` (:mod:`semloc.runtime.executor` builds one). This module imports no executor, so
the local, process and Ray executors all build on it without an import circle.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from tqdm import tqdm

from semloc.config import ConfigError, field
from semloc.errors import SemlocError

logger = logging.getLogger(__name__)

EXECUTOR_KINDS = ("local", "processes", "ray")

#: a worker function: the payload of one unit in, its result out
WorkerFn = Callable[[Any], Any]


class ExecutorError(SemlocError, RuntimeError):
    """The executor cannot start, or a work unit failed after every retry (the message names the unit)."""


@dataclass
class ExecutorConfig:
    """Where a stage's work units run. Not part of any cache key: it never changes results."""

    kind: str = field(
        "local",
        help="local (this process) | processes (worker processes on this machine) | ray (a Ray cluster, "
        "see docs/scale.md)",
    )
    address: str | None = field(
        None,
        help="ray: 'local' starts a Ray instance for the run and stops it at the end; 'auto' or "
        "'ray://HOST:PORT' connects to a running cluster; unset: use the Ray this process already "
        "initialised (nothing else starts a cluster)",
    )
    num_workers: int = field(
        0, help="processes / ray: worker processes of the run; 0 = the CPUs available (cluster CPUs) / num_cpus"
    )
    num_cpus: float = field(1.0, help="processes / ray: CPUs per worker (also its torch/OpenCV threads)")
    max_retries: int = field(2, help="ray: retries of a work unit whose task failed or whose worker died")
    chunk_size: int = field(0, help="items (images / pairs / queries) per work unit; 0 = the stage's default")
    temp_dir: str = field("", help="ray address=local: Ray's session folder (default: <output>/ray)")
    object_store_memory: int = field(0, help="ray address=local: object store size in bytes; 0 = Ray's default")

    def __post_init__(self) -> None:
        if self.kind not in EXECUTOR_KINDS:
            raise ConfigError(f"executor.kind: must be one of {'|'.join(EXECUTOR_KINDS)}, got {self.kind!r}")
        if self.address == "":
            self.address = None
        if self.address is not None and not (
            self.address in ("local", "auto") or self.address.startswith("ray://") or ":" in self.address
        ):
            raise ConfigError(
                f"executor.address: 'local', 'auto', 'ray://HOST:PORT' or HOST:PORT, got {self.address!r}"
            )
        if self.num_workers < 0:
            raise ConfigError(f"executor.num_workers: must be >= 0, got {self.num_workers}")
        if self.num_cpus <= 0:
            raise ConfigError(f"executor.num_cpus: must be > 0, got {self.num_cpus}")
        if self.max_retries < 0:
            raise ConfigError(f"executor.max_retries: must be >= 0, got {self.max_retries}")
        if self.chunk_size < 0:
            raise ConfigError(f"executor.chunk_size: must be >= 0, got {self.chunk_size}")
        if self.object_store_memory < 0:
            raise ConfigError(f"executor.object_store_memory: must be >= 0, got {self.object_store_memory}")


@dataclass(frozen=True)
class WorkUnit:
    """One independent piece of a stage: ``names`` identify it in progress and errors (image names,
    ``"name0 name1"`` pairs, query names); ``items`` is what the task's ``load`` reads."""

    index: int
    names: tuple[str, ...]
    items: tuple[Any, ...]

    def describe(self, limit: int = 4) -> str:
        shown = ", ".join(self.names[:limit])
        more = f", … {len(self.names) - limit} more" if len(self.names) > limit else ""
        return f"work unit {self.index} ({shown}{more})"


@dataclass(frozen=True)
class Task:
    """What a stage hands to an executor (see the module docstring)."""

    name: str
    setup: Callable[..., WorkerFn]
    setup_args: tuple[Any, ...] = ()
    load: Callable[[WorkUnit], Any] = lambda unit: unit.items
    #: a worker the driver already built (e.g. an extractor passed by the caller); local executor only
    local_worker: WorkerFn | None = None


def make_units(items: Sequence[Any], size: int, name: Callable[[Any], str] = str) -> list[WorkUnit]:
    """``items`` cut into consecutive chunks of ``size`` (the last one shorter)."""
    size = max(1, int(size))
    return [
        WorkUnit(i // size, tuple(name(x) for x in items[i : i + size]), tuple(items[i : i + size]))
        for i in range(0, len(items), size)
    ]


def chunk_size(conf: ExecutorConfig | None, default: int) -> int:
    """Items per work unit: ``conf.chunk_size`` if set; else, in this process, one item at a time (each
    is stored as soon as it is done: a kill loses at most the item in flight); else the stage's ``default``."""
    if conf is not None and conf.chunk_size > 0:
        return conf.chunk_size
    if conf is None or conf.kind in ("local", "processes"):
        return 1
    return default


class Executor(Protocol):
    """Runs a task's work units; yields ``(unit, result)`` in unit order."""

    kind: str
    conf: ExecutorConfig
    #: whether workers run outside this process (no shared memory)
    remote: bool
    #: whether workers read the driver's files by path (the same filesystem); when False, a task ships
    #: the contents of the files its workers need
    shared_filesystem: bool

    def map_units(
        self, task: Task, units: Sequence[WorkUnit], *, desc: str, unit: str = "item"
    ) -> Iterator[tuple[WorkUnit, Any]]: ...

    def close(self) -> None: ...


def progress(units: Sequence[WorkUnit], desc: str, unit: str) -> tqdm:
    """The one bar of a stage: total = items of all units, advanced as units complete."""
    return tqdm(total=sum(len(u.names) for u in units), desc=desc, unit=unit, disable=None)
