"""Helpers of the fault suite: run the real CLI (in-process or as a subprocess) and read its one line."""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from semloc.cli import main

#: SIFT + mutual NN at 320 px on the tiny benchmark, oracle query pairs: the cheapest full `semloc run`
FAST_RUN = [
    "features.model=sift",
    "features.variant=",
    "features.max_keypoints=512",
    "features.resize_max=320",
    "features.grayscale=true",
    "features.remove_borders=0",
    "matching.model=nn",
    "matching.features=",
    "matching.mutual=true",
    "query_pairs.method=poses",
    "mapping.num_threads=1",
]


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
        **kwargs,
    )


def error_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if "ERROR" in line]


def assert_no_traceback(text: str) -> None:
    assert "Traceback" not in text and "*** Aborted" not in text and "stack trace" not in text, text[-3000:]


@pytest.fixture(scope="session")
def mini_benchmark(tiny_benchmark, tmp_path_factory) -> Path:
    """The tiny benchmark cut to 8 references and 4 queries (a copy: tests may edit its files)."""
    root = tmp_path_factory.mktemp("mini-bench")
    for name in ("dataset.json", "cameras.txt", "poses.txt", "config.yaml"):
        shutil.copy(tiny_benchmark / name, root / name)
    rows = [line.split() for line in (tiny_benchmark / "sequences.txt").read_text().splitlines() if line.strip()]
    refs = [r for r in rows if r[3] == "reference"][:8]
    queries = [r for r in rows if r[3] == "query" and r[2] == "day"][:4]
    keep = refs + queries
    (root / "sequences.txt").write_text("".join(" ".join(r) + "\n" for r in keep))
    (root / "images").symlink_to(tiny_benchmark / "images")
    for sub in ("labels", "depth", "instances"):
        if (tiny_benchmark / sub).exists():
            (root / sub).symlink_to(tiny_benchmark / sub)
    return root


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


@pytest.fixture(scope="session")
def mini_run(mini_benchmark, tmp_path_factory) -> dict:
    """The uninterrupted fast run on the mini benchmark (in-process): its folder and ``poses.txt`` text.
    Tests that break files in ``out`` must leave it recomputable; ``poses`` is read once here."""
    out = tmp_path_factory.mktemp("mini-run") / "out"
    assert main(run_args(mini_benchmark, out)) == 0
    return {"bench": mini_benchmark, "out": out, "poses": (out / "poses.txt").read_text()}
