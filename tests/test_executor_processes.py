"""``executor.kind=processes``: a pool of worker processes on this machine gives the results of the
local executor (same thread count), in unit order, and names a unit that fails."""

from __future__ import annotations

import os

import numpy as np
import pytest

from semloc.features.extract import extract
from semloc.features.presets import extractor_preset
from semloc.io.h5 import iter_entries
from semloc.matching.match import match
from semloc.matching.presets import matcher_preset
from semloc.pairs import pairs_exhaustive
from semloc.runtime.executor import ExecutorConfig, ExecutorError, ProcessExecutor, Task, build_executor, make_units


def _square(x: int) -> int:
    if x < 0:
        raise ValueError(f"negative input {x}")
    return x * x


def _make_square(offset: int):
    import os

    def run(items):
        return [(_square(x) + offset, os.getpid()) for x in items]

    return run


@pytest.mark.slow  # spawns worker processes (~9 s)
def test_units_come_back_in_order_from_several_processes():
    executor = build_executor(ExecutorConfig(kind="processes", num_workers=2))
    assert isinstance(executor, ProcessExecutor) and executor.remote
    units = make_units(list(range(9)), 1)
    out = list(executor.map_units(Task("square", _make_square, (1,)), units, desc="square"))
    assert [u.index for u, _ in out] == list(range(9))
    assert [r[0][0] for _, r in out] == [x * x + 1 for x in range(9)]
    pids = {r[0][1] for _, r in out}
    assert pids and os.getpid() not in pids  # computed in worker processes (as many as it took)


@pytest.mark.slow  # spawns worker processes (~8 s)
def test_a_failing_unit_is_named():
    executor = ProcessExecutor(ExecutorConfig(kind="processes", num_workers=2))
    units = make_units([1, 2, -3, 4], 1)
    with pytest.raises(ExecutorError, match=r"square: work unit 2 \(-3\) failed: ValueError: negative input -3"):
        list(executor.map_units(Task("square", _make_square, (0,)), units, desc="square"))


@pytest.mark.slow  # four pools of spawned workers, each importing torch
def test_process_workers_extract_and_match_like_the_local_run(homography_images, tmp_path):
    root = homography_images["root"]
    names = sorted(p.name for p in root.glob("*.png"))
    conf = extractor_preset("sift")
    procs = ExecutorConfig(kind="processes", num_workers=2, num_cpus=1)
    local = extract(root, conf, tmp_path / "local.h5", names=names)
    pooled = extract(root, conf, tmp_path / "procs.h5", names=names, executor=procs)
    a, b = dict(iter_entries(local)), dict(iter_entries(pooled))
    assert a.keys() == b.keys() == set(names)
    for name in names:
        for key in a[name]:
            assert np.array_equal(a[name][key], b[name][key]), (name, key)
    pairs = pairs_exhaustive(names, tmp_path / "pairs.txt")
    mconf = matcher_preset("nn-ratio")
    m_local = match(pairs, local, mconf, tmp_path / "m-local.h5")
    m_procs = match(pairs, local, mconf, tmp_path / "m-procs.h5", executor=procs)
    a, b = dict(iter_entries(m_local)), dict(iter_entries(m_procs))
    assert a.keys() == b.keys() and len(a) == len(names) * (len(names) - 1) // 2
    for key in a:
        assert np.array_equal(a[key]["matches0"], b[key]["matches0"]), key
    assert max(int((a[k]["matches0"] >= 0).sum()) for k in a) > 100  # real matches, not empty pairs
