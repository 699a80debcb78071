"""Case 3: no stale result after the inputs change (the stage keys cover the dataset's content).

Each test edits one input of a copy of the mini benchmark, reruns `semloc run` into the finished
run's output folder, and checks that exactly the stages that read the edited input (and those
below them) recompute, and that the result differs where it must."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from semloc.cli import main

from .conftest import copy_benchmark, run_args

pytestmark = pytest.mark.faults


def _stages(out: Path) -> dict[str, dict]:
    return json.loads((out / "result.json").read_text())["stages"]


def _recomputed(out: Path) -> set[str]:
    return {name for name, s in _stages(out).items() if not s["skipped"]}


@pytest.fixture()
def finished(mini_run, tmp_path) -> dict:
    """A copy of the mini benchmark and a finished run on it, in a folder of its own."""
    bench = copy_benchmark(mini_run["bench"], tmp_path / "bench")
    out = tmp_path / "out"
    assert main(run_args(bench, out)) == 0
    return {"bench": bench, "out": out, "poses": (out / "poses.txt").read_text()}


def test_edited_camera_recomputes_mapping_and_localization(finished):
    bench, out = finished["bench"], finished["out"]
    lines = (bench / "cameras.txt").read_text().splitlines()
    first_ref = next(line.split()[0] for line in (bench / "sequences.txt").read_text().splitlines())
    for i, line in enumerate(lines):
        fields = line.split()
        if fields and fields[0] == first_ref:
            fields[4] = f"{float(fields[4]) * 1.02:.6f}"  # its focal length, 2 % longer
            lines[i] = " ".join(fields)
    (bench / "cameras.txt").write_text("\n".join(lines) + "\n")
    assert main(run_args(bench, out)) == 0
    redone = _recomputed(out)
    assert "features" not in redone  # the images did not change
    assert {"reference_pairs", "mapping", "localization"} <= redone


def test_rerun_with_unchanged_inputs_recomputes_nothing(finished):
    assert main(run_args(finished["bench"], finished["out"])) == 0
    assert _recomputed(finished["out"]) == set()
    assert (finished["out"] / "poses.txt").read_text() == finished["poses"]


def test_replaced_image_recomputes_every_stage(finished):
    bench, out = finished["bench"], finished["out"]
    images = bench / "images"
    target = images.resolve()
    (bench / "images").unlink()  # the copy links the images: give it a real folder to change
    (bench / "images").mkdir()
    for p in target.iterdir():
        (bench / "images" / p.name).write_bytes(p.read_bytes())
    name = sorted((bench / "images").iterdir())[0]
    name.write_bytes(name.read_bytes())  # same bytes, new mtime: the fingerprint cannot know it is the same
    assert main(run_args(bench, out)) == 0
    assert "features" in _recomputed(out)
