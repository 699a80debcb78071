"""Case 2: the disk fills during an HDF5 store's writes (a real 6 MiB tmpfs).

One line ``no space left on device while writing PATH``, exit code 2, no crash and no HDF5 error
spam; the entries written before stay intact, and the rerun after space is freed resumes them and
ends with the same file as a run that never ran out of space."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
from faultkit import assert_no_traceback, semloc_subprocess

from semloc.io.h5 import iter_entries

pytestmark = [pytest.mark.faults, pytest.mark.slow]  # two extractions of the tiny benchmark in child processes


@pytest.fixture()
def small_disk(tmp_path):
    disk = tmp_path / "disk"
    disk.mkdir()
    mount = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=6m", "tmpfs", str(disk)], capture_output=True, text=True
    )
    if mount.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here (needs root): {mount.stderr.strip()}")
    try:
        yield disk
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


def _entries(path: Path) -> dict:
    return dict(iter_entries(path))


def test_disk_full_during_extraction_is_one_line_and_the_rerun_resumes(tiny_benchmark, small_disk, tmp_path):
    # full-resolution SIFT, 4096 keypoints, float32 descriptors: ~50 x 0.5 MB, far more than 6 MiB
    args = ["extract", "--images", str(tiny_benchmark / "images"), "--preset", "sift"]
    for s in ("resize_max=0", "max_keypoints=4096", "as_half=false"):
        args += ["--set", s]
    ref = tmp_path / "ref.h5"
    full = semloc_subprocess(["-q", *args, "--output", str(ref), "--commit-every", "8"])
    _, err = full.communicate(timeout=600)
    assert full.returncode == 0, err[-2000:]

    out = small_disk / "f.h5"
    proc = semloc_subprocess(["-q", *args, "--output", str(out), "--commit-every", "8"])
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 2, err[-3000:]  # not 139 (segfault), not 1
    assert_no_traceback(err)
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) <= 3 and "HDF5-DIAG" not in err, err[-3000:]
    errors = [line for line in lines if "ERROR semloc:" in line]
    assert len(errors) == 1 and "no space left on device while writing" in errors[0], err[-3000:]
    assert str(small_disk) in errors[0]

    # what was written before stays intact: every shard opens, every staged entry loads
    shards = sorted((small_disk / "f.h5.shards").glob("*.h5")) if (small_disk / "f.h5.shards").exists() else []
    staged = sorted((small_disk / "f.h5.staging").glob("*.npz")) if (small_disk / "f.h5.staging").exists() else []
    assert shards or staged
    reference = _entries(ref)
    kept = {}
    for shard in shards:
        kept.update(_entries(shard))
    for f in staged:
        with np.load(f, allow_pickle=False) as data:
            kept[str(data["__key__"])] = {n: data[n] for n in data.files if not n.startswith("__")}
    assert 0 < len(kept) < len(reference)
    for key, arrays in kept.items():
        for name, arr in arrays.items():
            assert np.array_equal(arr, reference[key][name]), (key, name)
    assert not list(small_disk.glob("**/.*.tmp"))  # no half-written temporary file left behind

    # free space (grow the tmpfs) and rerun: it resumes and ends with the reference content
    grow = subprocess.run(["mount", "-o", "remount,size=96m", str(small_disk)], capture_output=True, text=True)
    assert grow.returncode == 0, grow.stderr
    rerun = semloc_subprocess([*args, "--output", str(out), "--commit-every", "8"])
    _, err = rerun.communicate(timeout=600)
    assert rerun.returncode == 0, err[-3000:]
    assert "entries from an interrupted run" in err and f"{len(kept)} entries" in err, err[-3000:]
    result = _entries(out)
    assert result.keys() == reference.keys()
    for key in reference:
        for name in reference[key]:
            assert np.array_equal(result[key][name], reference[key][name]), (key, name)
