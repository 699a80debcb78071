"""COLMAP's output during a mapping call goes to the run's log file; the console sees only the
lines at or above the chosen level (``-q`` none, default errors, ``-v`` all). Real pycolmap calls."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap

import pytest

#: a glog line: severity letter, date, time, thread, file:line]
COLMAP_LINE = re.compile(r"^[IWEF]\d{8} \d\d:\d\d:\d\d\.\d+ +\d+ [\w./-]+:\d+\]", re.M)

# A real COLMAP call that logs at INFO and at ERROR level: verifying matches of a database that has
# pairs listed for images it does not hold.
SCRIPT = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    import semloc  # sets glog's defaults before pycolmap loads
    import pycolmap
    from semloc.io.colmap_logging import capture_colmap_log, set_colmap_verbosity

    level, out = int(sys.argv[1]), Path(sys.argv[2])
    set_colmap_verbosity(level)
    db = out / "database.db"
    pycolmap.Database.open(str(db)).close()
    (out / "pairs.txt").write_text("a.jpg b.jpg\\n")
    print("before", file=sys.stderr, flush=True)
    with capture_colmap_log(out / "colmap.log"):
        try:
            pycolmap.verify_matches(str(db), str(out / "pairs.txt"), pycolmap.TwoViewGeometryOptions())
        except Exception as err:
            print("raised", type(err).__name__, file=sys.stderr)
    print("after", file=sys.stderr, flush=True)
    """
)


def _run(tmp_path, level: int) -> tuple[str, str]:
    out = tmp_path / str(level)
    out.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("GLOG_")}
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(level), str(out)], capture_output=True, text=True, env=env, timeout=120
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stderr, (out / "colmap.log").read_text()


@pytest.mark.parametrize("level", [0, 2, 3])
def test_colmap_lines_go_to_the_log_file_and_the_console_sees_its_level(tmp_path, level):
    console, log = _run(tmp_path, level)
    logged = COLMAP_LINE.findall(log)
    assert logged, log  # INFO and up land in the file whatever the console level
    assert "before" in console and "after" in console  # stderr is restored after the block
    shown = [line[0] for line in console.splitlines() if COLMAP_LINE.match(line)]
    in_file = [line[0] for line in log.splitlines() if COLMAP_LINE.match(line)]
    assert shown == [s for s in in_file if "IWEF".index(s) >= level]
