"""Case 6: a corrupt file in the stage cache (truncated features.h5, random bytes in matches.h5).

One line names the file; it is moved to ``<file>.corrupt-<UTC time>`` and its stage recomputes, and
the result equals the uninterrupted run (``--on-corrupt stop``: exit 2, the file left as it was)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from conftest import run_args
from semloc.cli import main
from semloc.io.h5 import iter_entries

pytestmark = [pytest.mark.faults, pytest.mark.slow]  # each reruns part of a pipeline (> 10 s)


def _run(caplog, bench: Path, out: Path, *extra: str) -> tuple[int, list[logging.LogRecord]]:
    caplog.clear()
    with caplog.at_level(logging.INFO):
        rc = main([*run_args(bench, out), *extra])
    return rc, [r for r in caplog.records if r.levelno >= logging.WARNING]


def _stage_file(out: Path, stage: str, name: str) -> Path:
    (path,) = sorted(out.glob(f"{stage}/*/{name}"))
    return path


def _entries(path: Path) -> dict[str, dict[str, np.ndarray]]:
    return dict(iter_entries(path))


def _same_entries(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(
        a[k].keys() == b[k].keys() and all(np.array_equal(a[k][n], b[k][n]) for n in a[k]) for k in a
    )


@pytest.fixture(scope="module")
def finished(mini_benchmark, tmp_path_factory):
    out = tmp_path_factory.mktemp("cache") / "out"
    assert main(run_args(mini_benchmark, out)) == 0
    return {
        "bench": mini_benchmark,
        "out": out,
        "poses": (out / "poses.txt").read_text(),
        "features": _entries(_stage_file(out, "features", "features.h5")),
        "matches": _entries(_stage_file(out, "reference_matches", "matches.h5")),
    }


def _skipped(out: Path) -> dict[str, bool]:
    stages = json.loads((out / "result.json").read_text())["stages"]
    return {name: s["skipped"] for name, s in stages.items()}


def test_truncated_features_file_is_moved_aside_and_recomputed(finished, caplog):
    out = finished["out"]
    feats = _stage_file(out, "features", "features.h5")
    data = feats.read_bytes()
    feats.write_bytes(data[: len(data) // 2])
    rc, warnings = _run(caplog, finished["bench"], out)
    assert rc == 0
    lines = [r.getMessage() for r in warnings if "features.h5" in r.getMessage()]
    assert len(lines) == 1 and "\n" not in lines[0] and "corrupt" in lines[0] and str(feats) in lines[0], lines
    aside = sorted(feats.parent.glob("features.h5.corrupt-*"))
    assert len(aside) == 1 and aside[0].stat().st_size == len(data) // 2
    assert _same_entries(_entries(feats), finished["features"])
    assert (out / "poses.txt").read_text() == finished["poses"]
    assert _skipped(out)["features"] is False and _skipped(out)["mapping"] is True


def test_random_bytes_in_matches_file_are_found_and_recomputed(finished, caplog):
    out = finished["out"]
    matches = _stage_file(out, "reference_matches", "matches.h5")
    blob = bytearray(matches.read_bytes())
    rng = np.random.default_rng(0)
    start = len(blob) // 3
    blob[start : start + 4096] = rng.integers(0, 256, 4096, dtype=np.uint8).tobytes()
    matches.write_bytes(bytes(blob))
    rc, warnings = _run(caplog, finished["bench"], out)
    assert rc == 0
    lines = [r.getMessage() for r in warnings if "matches.h5" in r.getMessage()]
    assert len(lines) == 1 and str(matches) in lines[0] and "recomputing stage reference_matches" in lines[0], lines
    assert sorted(matches.parent.glob("matches.h5.corrupt-*"))
    assert _same_entries(_entries(matches), finished["matches"])
    assert (out / "poses.txt").read_text() == finished["poses"]


def test_on_corrupt_stop_names_the_file_and_leaves_it(finished, caplog):
    out = finished["out"]
    feats = _stage_file(out, "features", "features.h5")
    feats.write_bytes(feats.read_bytes()[:1000])
    before = feats.read_bytes()
    rc, warnings = _run(caplog, finished["bench"], out, "--on-corrupt", "stop")
    errors = [r.getMessage() for r in warnings if r.levelno >= logging.ERROR]
    assert rc == 2 and len(errors) == 1 and str(feats) in errors[0] and "corrupt" in errors[0], errors
    assert feats.read_bytes() == before
    assert (out / "poses.txt").read_text() == finished["poses"]
