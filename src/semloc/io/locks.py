"""Folder locks: one writer per output folder, the same ``flock`` mechanism :class:`~semloc.io.h5.H5Store` uses.

    with folder_lock(stage_dir, "stage mapping"):
        ...  # write into stage_dir

The lock is an exclusive, non-blocking ``flock`` on ``<folder>/.lock``: a second process is refused
at once with one line (:class:`LockedError`); the kernel drops the lock when its holder exits,
however it exits (exception, SIGTERM, ``kill -9``), so a crashed run never leaves a folder locked.
The lock file itself is left in place (removing it would let two processes lock different files).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path

from semloc.errors import SemlocError

LOCK_NAME = ".lock"


class LockedError(SemlocError, RuntimeError):
    """Another process is writing the folder; the message names it."""


@contextlib.contextmanager
def folder_lock(folder: str | Path, what: str = "") -> Iterator[Path]:
    """Hold the write lock of ``folder`` (created if needed) for the ``with`` block."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    lock_path = folder / LOCK_NAME
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            label = f"{what}: " if what else ""
            raise LockedError(
                f"{label}{folder} is being written by another process; wait for it or use another output"
            ) from None
        try:
            yield folder
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
