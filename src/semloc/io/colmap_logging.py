"""COLMAP's (glog's) process-wide side effects: log files, console output, signal handlers.

Logging: nothing in the system temp folder, nothing on the console unless asked.

pycolmap logs through glog, which by default writes ``.<host>.<user>.log.<LEVEL>.*`` files into the
system temp folder for every process and prints every INFO line of the mapper on stderr. semloc
sets glog's flags through its environment variables when ``semloc`` is imported (before pycolmap is:
glog reads them when its library loads), so no log file is ever written and only COLMAP errors
reach stderr; :func:`set_colmap_verbosity` changes the level (the CLI: ``-v`` shows COLMAP's INFO
lines, ``-q`` none). A user's own ``GLOG_*`` variables are left as they are.

Capture: :func:`capture_colmap_log` routes everything COLMAP writes during a block (the mapping
stage's verification, triangulation and incremental mapping) into a log file of the run, at INFO
level, and afterwards echoes to the console only the lines at or above the chosen level (errors by
default, everything with ``-v``, nothing with ``-q``).

Signals: loading pycolmap installs glog's failure handler for SIGTERM, which prints a C++ stack dump
and kills the process. :func:`keep_sigterm_handler` makes a Python SIGTERM handler survive that
(re-installed right after pycolmap's extension loads), so the CLI can stop cleanly with one line.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import os
import re
import signal
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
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


#: the severity letter that starts a glog line (``I20261216 11:40:00.123456 4711 file.cc:12] ...``)
_GLOG_LINE = re.compile(rb"^([IWEF])\d{8} ")
_SEVERITY = {b"I": 0, b"W": 1, b"E": 2, b"F": 3}


def console_level() -> int:
    """The lowest glog level shown on the console now (set by :func:`set_colmap_verbosity`)."""
    try:
        return int(os.environ.get("GLOG_minloglevel", DEFAULT))
    except ValueError:
        return DEFAULT


def _set_pycolmap_level(level: int) -> None:
    pycolmap = sys.modules.get("pycolmap")
    if pycolmap is not None:
        pycolmap.logging.minloglevel = level


def _lines_at_or_above(text: bytes, level: int) -> bytes:
    """The glog lines of ``text`` at ``level`` or above; a line without a glog prefix (a
    continuation, or a C++ library's own output) goes with the line before it."""
    kept: list[bytes] = []
    keep = False
    for line in text.splitlines(keepends=True):
        m = _GLOG_LINE.match(line)
        if m:
            keep = _SEVERITY[m.group(1)] >= level
        if keep:
            kept.append(line)
    return b"".join(kept)


@contextmanager
def capture_colmap_log(path: str | Path) -> Iterator[Path]:
    """Append all of COLMAP's output during the block to ``path`` (INFO level and up).

    The process's stderr file descriptor points at the log file for the block's duration (glog
    writes to it from C++); on leaving, the lines at or above :func:`console_level` are written to
    the real stderr. Python code that logs while the block runs (same process, any thread) lands
    in the file too, so keep the block around the COLMAP calls only."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    level = console_level()
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(2)
    with open(path, "ab") as log:
        start = log.tell()
        _set_pycolmap_level(VERBOSE)
        os.dup2(log.fileno(), 2)
        try:
            yield path
        finally:
            try:
                sys.stderr.flush()
            except (OSError, ValueError):
                pass
            os.dup2(saved, 2)
            os.close(saved)
            _set_pycolmap_level(level)
    with open(path, "rb") as log:
        log.seek(start)
        shown = _lines_at_or_above(log.read(), level)
    if shown:
        os.write(2, shown)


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
