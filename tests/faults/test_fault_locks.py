"""Every stage that writes holds its folder's lock (mapping and localization had none); locks are
released on exceptions and when the holder dies."""

from __future__ import annotations

import json
import logging
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from faultkit import run_args

from semloc.cli import main
from semloc.io.locks import LockedError, folder_lock

pytestmark = pytest.mark.faults

HOLD = """
import sys, time
from semloc.io.locks import folder_lock
with folder_lock(sys.argv[1]):
    print("held", flush=True)
    time.sleep(600)
"""


def _hold_in_child(folder: Path) -> subprocess.Popen:
    src = str(Path(__file__).resolve().parents[2] / "src")
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(folder)],
        stdout=subprocess.PIPE,
        text=True,
        env={"PYTHONPATH": src, "PATH": "/usr/bin:/bin"},
    )
    assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
    return proc


def test_a_lock_is_released_on_exceptions_and_when_its_holder_is_killed(tmp_path):
    with pytest.raises(RuntimeError, match="boom"):
        with folder_lock(tmp_path / "a"):
            raise RuntimeError("boom")
    with folder_lock(tmp_path / "a"):  # free again
        pass
    child = _hold_in_child(tmp_path / "b")
    try:
        with pytest.raises(LockedError, match=str(tmp_path / "b")):
            with folder_lock(tmp_path / "b"):
                pass
    finally:
        child.kill()
        child.wait()
    with folder_lock(tmp_path / "b"):  # the kernel dropped the dead holder's lock
        pass


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["mapping", "localization"])
def test_mapping_and_localization_refuse_a_second_writer(mini_run, tmp_path, caplog, stage):
    out = tmp_path / "out"
    shutil.copytree(mini_run["out"], out, symlinks=True)
    (stage_dir,) = list(out.glob(f"{stage}/*"))
    (stage_dir / "stage.json").unlink()  # the stage must run again
    child = _hold_in_child(stage_dir)
    try:
        caplog.clear()
        with caplog.at_level(logging.ERROR):
            rc = main(run_args(mini_run["bench"], out))
        errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
        assert rc == 2 and len(errors) == 1, errors
        assert f"stage {stage}" in errors[0] and str(stage_dir) in errors[0] and "another process" in errors[0]
    finally:
        child.kill()
        child.wait()
    assert main(run_args(mini_run["bench"], out)) == 0
    assert (out / "poses.txt").read_text() == mini_run["poses"]
    assert json.loads((stage_dir / "stage.json").read_text())["stage"] == stage
