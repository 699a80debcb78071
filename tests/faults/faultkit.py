"""Helpers of the fault suite, imported by its tests as ``from faultkit import ...`` (fixtures: conftest.py)."""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from semloc.cli import main
from semloc.testing import SIFT_NN_FEATURES

#: SIFT + mutual NN at 320 px on the tiny benchmark, oracle query pairs: the cheapest full `semloc run`
FAST_RUN = [*SIFT_NN_FEATURES, "matching.mutual=true", "query_pairs.method=poses"]


def run_args(dataset: Path, output: Path, *extra: str) -> list[str]:
    args = ["run", "--dataset", str(dataset), "--output", str(output), "--config", "synth-tiny"]
    for s in (*FAST_RUN, *extra):
        args += ["--set", s]
    return args


def cli_errors(caplog, argv: list[str]) -> tuple[int, list[str]]:
    """Run ``semloc ARGV`` in this process; (exit code, ERROR messages)."""
    caplog.clear()
    with caplog.at_level(logging.INFO):
        rc = main(argv)
    return rc, [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]


def semloc_subprocess(argv: list[str], env: dict[str, str] | None = None, **kwargs) -> subprocess.Popen:
    """``python -m semloc.cli ARGV`` as a child process (stdout/stderr piped, text)."""
    full_env = {**os.environ, "OMP_NUM_THREADS": "1", **(env or {})}
    src = str(Path(__file__).resolve().parents[2] / "src")
    full_env["PYTHONPATH"] = src + os.pathsep + full_env.get("PYTHONPATH", "")
    return subprocess.Popen(
        [sys.executable, "-m", "semloc.cli", *argv],
        env=full_env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=_default_sigint,
        **kwargs,
    )


def _default_sigint() -> None:
    """In the child before exec: SIGINT back to its default action. A parent that ignores SIGINT (a
    pytest-xdist worker, a background job) passes the ignored disposition on, and Python then installs
    no KeyboardInterrupt handler, so the tests' Ctrl-C would be ignored."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def error_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if "ERROR" in line]


def assert_no_traceback(text: str) -> None:
    assert "Traceback" not in text and "*** Aborted" not in text and "stack trace" not in text, text[-3000:]


def copy_benchmark(src: Path, dst: Path) -> Path:
    """A copy of a benchmark's text files (images linked) that a test may break."""
    dst.mkdir(parents=True)
    for p in src.iterdir():
        if p.is_file():
            shutil.copy(p, dst / p.name)
        else:
            (dst / p.name).symlink_to(p.resolve() if p.is_symlink() else p)
    return dst


@contextlib.contextmanager
def read_only(folder: Path) -> Iterator[Path]:
    """``folder`` made read-only for real: a read-only bind mount as root (permission bits do not
    stop root), ``chmod 500`` otherwise. Skips the test when neither is possible."""
    if os.geteuid() != 0:
        folder.chmod(0o500)
        try:
            yield folder
        finally:
            folder.chmod(0o700)
        return
    bind = subprocess.run(["mount", "--bind", str(folder), str(folder)], capture_output=True, text=True)
    if bind.returncode != 0:
        pytest.skip(f"cannot bind-mount as root here: {bind.stderr.strip()}")
    try:
        ro = subprocess.run(["mount", "-o", "remount,ro,bind", str(folder)], capture_output=True, text=True)
        if ro.returncode != 0:
            pytest.skip(f"cannot remount read-only here: {ro.stderr.strip()}")
        yield folder
    finally:
        subprocess.run(["umount", str(folder)], check=False)
