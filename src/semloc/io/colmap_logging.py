"""COLMAP's (glog's) process-wide side effects: log files, console output, signal handlers.

Logging: nothing in the system temp folder, nothing on the console unless asked.

pycolmap logs through glog, which by default writes ``.<host>.<user>.log.<LEVEL>.*`` files into the
system temp folder for every process and prints every INFO line of the mapper on stderr. semloc
sets glog's flags through its environment variables when ``semloc`` is imported (before pycolmap is:
glog reads them when its library loads), so no log file is ever written and only COLMAP errors
reach stderr; :func:`set_colmap_verbosity` changes the level (the CLI: ``-v`` shows COLMAP's INFO
lines, ``-q`` none). A user's own ``GLOG_*`` variables are left as they are.

Signals: loading pycolmap installs glog's failure handler for SIGTERM, which prints a C++ stack dump
and kills the process. :func:`keep_sigterm_handler` makes a Python SIGTERM handler survive that
(re-installed right after pycolmap's extension loads), so the CLI can stop cleanly with one line.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import os
import signal
import sys
from collections.abc import Callable, Sequence
from types import FrameType, ModuleType
from typing import Any

#: glog levels: 0 INFO, 1 WARNING, 2 ERROR, 3 FATAL
QUIET, DEFAULT, VERBOSE = 3, 2, 0


def configure_environment() -> None:
    """Set glog's defaults (stderr only: no files; errors only) unless the user set them."""
    os.environ.setdefault("GLOG_logtostderr", "1")
    os.environ.setdefault("GLOG_minloglevel", str(DEFAULT))


def set_colmap_verbosity(level: int) -> None:
    """Lowest glog level shown (0 INFO … 3 FATAL), for this process and the processes it starts.

    Also changes a pycolmap that is already loaded."""
    os.environ["GLOG_logtostderr"] = "1"
    os.environ["GLOG_minloglevel"] = str(level)
    pycolmap = sys.modules.get("pycolmap")
    if pycolmap is not None:
        pycolmap.logging.logtostderr = True
        pycolmap.logging.minloglevel = level


SignalHandler = Callable[[int, FrameType | None], Any]

#: the extension module whose loading installs glog's signal handlers
_COLMAP_EXTENSION = "pycolmap._core"


class _ReinstallAfterLoad(importlib.abc.Loader):
    """Wraps the extension's loader; re-installs ``handler`` once the module is created and run."""

    def __init__(self, inner: importlib.abc.Loader, handler: SignalHandler):
        self.inner = inner
        self.handler = handler

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType | None:
        module = self.inner.create_module(spec)
        signal.signal(signal.SIGTERM, self.handler)
        return module

    def exec_module(self, module: ModuleType) -> None:
        self.inner.exec_module(module)
        signal.signal(signal.SIGTERM, self.handler)


class _ColmapImportHook(importlib.abc.MetaPathFinder):
    def __init__(self, handler: SignalHandler):
        self.handler = handler

    def find_spec(
        self, fullname: str, path: Sequence[str] | None, target: ModuleType | None = None
    ) -> importlib.machinery.ModuleSpec | None:
        if fullname != _COLMAP_EXTENSION:
            return None
        spec = importlib.machinery.PathFinder.find_spec(fullname, path, target)
        if spec is None or spec.loader is None:
            return None
        spec.loader = _ReinstallAfterLoad(spec.loader, self.handler)
        return spec


def keep_sigterm_handler(handler: SignalHandler) -> Callable[[], None]:
    """Install ``handler`` for SIGTERM and keep it installed when pycolmap loads later.

    Returns a function that restores the previous state (handler and import hook)."""
    previous = signal.signal(signal.SIGTERM, handler)
    hook = _ColmapImportHook(handler)
    sys.meta_path.insert(0, hook)

    def restore() -> None:
        if hook in sys.meta_path:
            sys.meta_path.remove(hook)
        signal.signal(signal.SIGTERM, previous)

    return restore
