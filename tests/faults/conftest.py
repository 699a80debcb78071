"""Fixtures of the fault suite (helpers: faultkit.py)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from faultkit import run_args

from semloc.cli import main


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


@pytest.fixture(scope="session")
def mini_run(mini_benchmark, tmp_path_factory) -> dict:
    """The uninterrupted fast run on the mini benchmark (in-process): its folder and ``poses.txt`` text.
    Tests that break files in ``out`` must leave it recomputable; ``poses`` is read once here."""
    out = tmp_path_factory.mktemp("mini-run") / "out"
    assert main(run_args(mini_benchmark, out)) == 0
    return {"bench": mini_benchmark, "out": out, "poses": (out / "poses.txt").read_text()}
