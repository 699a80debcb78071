"""One thread policy for the whole process: torch, OpenMP/MKL/OpenBLAS, OpenCV and pycolmap.

Machines running semloc are often shared (several pipelines, a service, a study), and every
library defaults to "all cores of the machine" with busy-waiting OpenMP pools. Two such processes
on the same cores do not share them: each spins its idle threads while the other one wants to run,
and a matcher can fall to a sixteenth of its speed instead of a half. This module

* counts the cores this process may actually use (:func:`available_cpus`): the scheduler affinity
  mask (``taskset``, ``os.sched_setaffinity``, cpusets) and a cgroup CPU quota (``cpu.max`` in
  cgroup v2, ``cpu.cfs_quota_us`` / ``cpu.cfs_period_us`` in v1, as container runtimes set);
* writes the thread variables of the native libraries into the environment (:func:`thread_env`),
  with passive waiting (``OMP_WAIT_POLICY=PASSIVE``, ``GOMP_SPINCOUNT=0``, ``KMP_BLOCKTIME=0``)
  so an idle pool sleeps instead of spinning — these are read when a library loads, so
  :func:`apply_thread_policy` should run before torch is imported (the CLI does it first thing);
* sets the run-time counts of libraries already loaded: torch intra-op (and inter-op, once)
  threads and ``cv2.setNumThreads``; pycolmap takes its count per call, through
  :func:`pycolmap_threads`;
* applies the allocation policy of :mod:`semloc.runtime.memory` (freed tensors stay in the process).

Importing this module loads nothing heavy; only :func:`apply_thread_policy` touches torch/cv2, and
only if they are importable.
"""

from __future__ import annotations

import logging
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path

logger = logging.getLogger(__name__)

#: environment variables that cap the thread pools of the native libraries
COUNT_VARIABLES = (
    "OMP_NUM_THREADS",
    "MKL_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "BLIS_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
)
#: idle OpenMP threads sleep instead of spinning (GNU libgomp and Intel/LLVM libomp spellings)
PASSIVE_WAIT = {"OMP_WAIT_POLICY": "PASSIVE", "GOMP_SPINCOUNT": "0", "KMP_BLOCKTIME": "0"}
#: the variable that records the policy's thread count for child processes and later calls
POLICY_VARIABLE = "SEMLOC_THREADS"

_CGROUP_ROOT = Path("/sys/fs/cgroup")


def affinity_cpus() -> int:
    """Cores in this process's scheduler affinity mask (all logical cores where that is unknown)."""
    getter = getattr(os, "sched_getaffinity", None)
    if getter is not None:
        try:
            return max(1, len(getter(0)))
        except OSError:
            pass
    return max(1, os.cpu_count() or 1)


def _own_cgroup_dirs(root: Path) -> list[Path]:
    """The cgroup folders of this process (v2 unified path and v1 ``cpu`` controller), deepest first."""
    dirs: list[Path] = []
    try:
        lines = Path("/proc/self/cgroup").read_text().splitlines()
    except OSError:
        lines = []
    for line in lines:
        parts = line.split(":", 2)
        if len(parts) != 3:
            continue
        _, controllers, rel = parts
        rel = rel.lstrip("/")
        if controllers == "":  # cgroup v2
            dirs.append(root / rel)
        elif "cpu" in controllers.split(","):
            for name in ("cpu", "cpu,cpuacct", "cpuacct,cpu"):
                dirs.append(root / name / rel)
    # the quota may be set on an ancestor: walk up to the root
    out: list[Path] = []
    for d in dirs:
        while True:
            out.append(d)
            if d == root or root not in d.parents:
                break
            d = d.parent
    out += [root, root / "cpu"]
    return out


def cgroup_cpu_limit(root: str | Path = _CGROUP_ROOT) -> float | None:
    """The CPU quota of this process's cgroup in cores (e.g. 1.5), or None when unlimited/unknown."""
    root = Path(root)
    limits: list[float] = []
    for d in _own_cgroup_dirs(root):
        try:
            text = (d / "cpu.max").read_text().split()
            if len(text) == 2 and text[0] != "max":
                limits.append(int(text[0]) / int(text[1]))
            continue
        except (OSError, ValueError, ZeroDivisionError):
            pass
        try:
            quota = int((d / "cpu.cfs_quota_us").read_text())
            period = int((d / "cpu.cfs_period_us").read_text())
            if quota > 0 and period > 0:
                limits.append(quota / period)
        except (OSError, ValueError):
            pass
    return min(limits) if limits else None


def available_cpus() -> int:
    """Cores this process may use: the affinity mask, capped by a cgroup quota (rounded up)."""
    n = affinity_cpus()
    quota = cgroup_cpu_limit()
    if quota is not None:
        n = min(n, max(1, math.ceil(quota)))
    return n


def _positive_int(value: str | None) -> int | None:
    try:
        n = int(value) if value is not None else 0
    except ValueError:
        return None
    return n if n > 0 else None


def requested_threads(threads: int | None = None) -> int:
    """The thread count of the policy: ``threads`` if given (> 0), else a count recorded in
    ``SEMLOC_THREADS`` or ``OMP_NUM_THREADS``, else :func:`available_cpus`; never above the
    cores this process may use."""
    cpus = available_cpus()
    n = threads if threads and threads > 0 else None
    n = n or _positive_int(os.environ.get(POLICY_VARIABLE)) or _positive_int(os.environ.get("OMP_NUM_THREADS"))
    return max(1, min(n or cpus, cpus))


def thread_env(threads: int) -> dict[str, str]:
    """Environment for native libraries loaded after this point (and for child processes)."""
    env = {name: str(threads) for name in COUNT_VARIABLES}
    env.update(PASSIVE_WAIT)
    env[POLICY_VARIABLE] = str(threads)
    return env


@dataclass(frozen=True)
class ThreadPolicy:
    """What :func:`apply_thread_policy` decided and applied."""

    threads: int
    available: int
    torch: bool  # torch's counts were set
    opencv: bool  # cv2.setNumThreads was called
    late_libraries: tuple[str, ...]  # libraries loaded before the environment was written

    def as_dict(self) -> dict[str, object]:
        return {
            "threads": self.threads,
            "available": self.available,
            "torch": self.torch,
            "opencv": self.opencv,
            "late_libraries": list(self.late_libraries),
        }


def apply_thread_policy(threads: int | None = None, import_libraries: bool = True) -> ThreadPolicy:
    """Apply the policy (see the module docstring) and return it.

    ``threads``: an explicit count (``--threads N``); None or 0 = from the environment / the
    available cores. An explicit count overwrites thread variables already in the environment;
    otherwise a user's ``OMP_NUM_THREADS`` is honoured. With ``import_libraries`` torch and cv2 are
    imported (when installed) so their counts are set now; else only those already loaded are.
    """
    from semloc.runtime.memory import keep_freed_memory

    keep_freed_memory()  # the process-wide allocation policy (semloc.runtime.memory), set with the threads
    explicit = bool(threads and threads > 0)
    n = requested_threads(threads)
    late = tuple(m for m in ("torch", "numpy") if m in sys.modules)
    for key, value in thread_env(n).items():
        if key in PASSIVE_WAIT and key in os.environ and not explicit:
            continue  # a user's own wait policy wins unless --threads was given
        os.environ[key] = value  # counts: n already honours a user's OMP_NUM_THREADS (capped)
    did_torch = _set_torch_threads(n, import_libraries)
    did_cv2 = _set_opencv_threads(n, import_libraries)
    policy = ThreadPolicy(n, available_cpus(), did_torch, did_cv2, late)
    logger.debug("thread policy: %s", policy)
    return policy


def _set_torch_threads(n: int, import_libraries: bool) -> bool:
    if "torch" not in sys.modules and not import_libraries:
        return False
    try:
        import torch
    except ImportError:
        return False
    torch.set_num_threads(n)
    try:  # only possible before the first inter-op parallel work of the process
        torch.set_num_interop_threads(1 if n <= 2 else 2)
    except RuntimeError:
        pass
    return True


def _set_opencv_threads(n: int, import_libraries: bool) -> bool:
    if "cv2" not in sys.modules and not import_libraries:
        return False
    try:
        import cv2
    except ImportError:
        return False
    cv2.setNumThreads(n)
    return True


def current_threads() -> int:
    """The policy's thread count in this process (as last applied, else as it would be)."""
    return requested_threads(None)


def pycolmap_threads(configured: int) -> int:
    """pycolmap ``num_threads`` for a configured value: ``-1``/``0`` (all cores) → the policy's
    count; an explicit positive count is kept but capped at the cores this process may use."""
    if configured <= 0:
        return current_threads()
    return max(1, min(configured, available_cpus()))
