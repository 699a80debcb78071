"""Cases 11 and 12: signals end in one line and the rerun resumes; nothing is written outside the
output folder and COLMAP's log stays off the console unless ``-v``.

Each test runs ``semloc`` as a real child process (SIGTERM/SIGINT are sent to it mid-stage)."""

from __future__ import annotations

import re
import signal
import subprocess
import time
from pathlib import Path

import pytest
from faultkit import assert_no_traceback, run_args, semloc_subprocess

from semloc.io.h5 import iter_entries

pytestmark = [pytest.mark.faults, pytest.mark.slow]  # full pipeline runs in child processes

#: a glog line: severity letter, date, time, thread, file:line]
COLMAP_LINE = re.compile(r"^[IWEF]\d{8} \d\d:\d\d:\d\d\.\d+ +\d+ [\w./-]+:\d+\]", re.M)


def _interrupt_at(proc: subprocess.Popen, stage: str, state: str, sig: int) -> str:
    """Read the child's stderr until the line ``stage <stage> ... <state>``, then send ``sig``; all stderr."""
    assert proc.stderr is not None
    lines = []
    sent = False
    for line in proc.stderr:
        lines.append(line)
        if not sent and f"stage {stage}" in line and state in line:
            proc.send_signal(sig)
            sent = True
    proc.wait(timeout=120)
    assert sent, "".join(lines)[-3000:]
    return "".join(lines)


@pytest.mark.parametrize(
    ("sig", "code", "stage", "state"),
    [
        # SIGTERM once the reference model is built: pycolmap is loaded (its handler dumps a C++ stack)
        (signal.SIGTERM, 143, "mapping", "done"),
        (signal.SIGINT, 130, "reference_matches", "running"),
    ],
)
def test_a_signal_mid_run_is_one_line_and_the_rerun_resumes(mini_run, tmp_path, sig, code, stage, state):
    empty_tmp = tmp_path / "tmp"
    empty_tmp.mkdir()
    out = tmp_path / "out"
    env = {"TMPDIR": str(empty_tmp)}
    proc = semloc_subprocess(run_args(mini_run["bench"], out), env=env)
    err = _interrupt_at(proc, stage, state, sig)
    assert proc.returncode == code, err[-3000:]
    assert_no_traceback(err)
    interrupted = [line for line in err.splitlines() if "interrupted; rerun to resume" in line]
    assert len(interrupted) == 1 and "ERROR semloc:" in interrupted[0], err[-3000:]
    assert not (out / "poses.txt").exists()
    for h5 in out.glob("*/*/*.h5"):  # nothing half-written: every store opens and reads
        list(iter_entries(h5))
    rerun = semloc_subprocess(["-q", *run_args(mini_run["bench"], out)], env=env)
    _, stderr = rerun.communicate(timeout=600)
    assert rerun.returncode == 0, stderr[-3000:]
    assert not COLMAP_LINE.search(stderr), stderr[-3000:]
    assert (out / "poses.txt").read_text() == mini_run["poses"]
    assert sorted(p.name for p in empty_tmp.iterdir()) == []


def test_sigint_during_extract_keeps_finished_images(tiny_benchmark, tmp_path):
    images = tiny_benchmark / "images"
    args = [
        "extract",
        "--images",
        str(images),
        "--preset",
        "sift",
        "--set",
        "resize_max=320",
        "--set",
        "max_keypoints=256",
    ]
    ref = tmp_path / "ref.h5"
    full = semloc_subprocess(["-q", *args, "--output", str(ref)])
    assert full.wait(timeout=600) == 0, full.stderr.read()[-2000:] if full.stderr else ""
    out = tmp_path / "f.h5"
    proc = semloc_subprocess([*args, "--output", str(out), "--commit-every", "5"])
    staging = out.with_name(out.name + ".staging")
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if staging.is_dir() and len(list(staging.glob("*.npz"))) >= 3 or out.exists():
            break
        time.sleep(0.01)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-3000:]
    assert_no_traceback(err)
    assert len([line for line in err.splitlines() if "interrupted; rerun to resume" in line]) == 1
    done = dict(iter_entries(out)) if out.exists() else {}
    total = len(dict(iter_entries(ref)))
    assert 0 < len(done) < total, (len(done), total)
    rerun = semloc_subprocess(["-q", *args, "--output", str(out)])
    assert rerun.wait(timeout=600) == 0
    a, b = dict(iter_entries(ref)), dict(iter_entries(out))
    assert a.keys() == b.keys()
    for key in a:
        for name in a[key]:
            assert (a[key][name] == b[key][name]).all(), (key, name)


def test_colmap_output_only_with_verbose_and_nothing_in_the_temp_folder(mini_benchmark, tmp_path):
    empty_tmp = tmp_path / "tmp"
    empty_tmp.mkdir()
    env = {"TMPDIR": str(empty_tmp), "TEMP": str(empty_tmp), "TMP": str(empty_tmp)}
    quiet = semloc_subprocess(["-q", *run_args(mini_benchmark, tmp_path / "q")], env=env)
    _, q_err = quiet.communicate(timeout=600)
    assert quiet.returncode == 0, q_err[-3000:]
    assert not COLMAP_LINE.search(q_err), q_err[-3000:]
    verbose = semloc_subprocess(["-v", *run_args(mini_benchmark, tmp_path / "v")], env=env)
    _, v_err = verbose.communicate(timeout=600)
    assert verbose.returncode == 0, v_err[-3000:]
    assert COLMAP_LINE.search(v_err), v_err[-3000:]
    assert sorted(p.name for p in empty_tmp.iterdir()) == []
    assert not list(Path(tmp_path / "q").rglob(".*.log.*"))
    # the quiet run kept COLMAP's log, at INFO level, in the mapping stage's folder
    logs = list(Path(tmp_path / "q").rglob("colmap.log"))
    assert len(logs) == 1 and logs[0].parent.parent.name == "mapping", logs
    assert len(COLMAP_LINE.findall(logs[0].read_text())) >= 3
