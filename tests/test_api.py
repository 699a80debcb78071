"""docs/api.md's end-to-end example runs as written and localizes the tiny benchmark."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

DOC = Path(__file__).resolve().parents[1] / "docs" / "api.md"


def _example() -> str:
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    example = next(b for b in blocks if "semloc.extract(" in b)
    assert len([line for line in example.splitlines() if line.strip()]) <= 26  # "in 20 lines" (+ imports)
    return example


@pytest.mark.slow
def test_api_example_localizes_the_tiny_benchmark(tiny_benchmark, tmp_path):
    script = tmp_path / "example.py"
    script.write_text(_example())
    proc = subprocess.run(
        [sys.executable, str(script), str(tiny_benchmark), str(tmp_path / "out")],
        capture_output=True,
        text=True,
        timeout=900,
        env={**__import__("os").environ, "OMP_NUM_THREADS": "1"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    table = proc.stdout
    assert "day" in table and "night" in table
    assert (tmp_path / "out" / "localization" / "poses.txt").exists()
    # the day row at (5 m, 10°) (columns: condition, queries, three thresholds, medians): SIFT at
    # 320 px localizes most day queries coarsely
    day = [line for line in table.splitlines() if line.startswith("| day")][0]
    coarse = float(day.strip("|").split("|")[4])
    assert coarse >= 50.0, table
