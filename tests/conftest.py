"""Shared fixtures: real photos from scikit-image warped by known homographies."""

from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
# one thread per test process (set before torch loads): results that are compared bit for bit (Ray
# workers against the local run, reruns against first runs) then use the same float reductions
os.environ.setdefault("OMP_NUM_THREADS", "1")

# torchvision (through torch's triton import) segfaults when first imported after an EGL context
# exists; load it before any fixture renders the synthetic benchmark
from pathlib import Path

import pytest
import torchvision  # noqa: E402,F401

from semloc.testing import homography_pair, save_png


@pytest.fixture(scope="session")
def homography_images(tmp_path_factory) -> dict:
    """Two real photos, each with a warped + photometrically changed partner and the true H."""
    root = tmp_path_factory.mktemp("homography")
    pairs = []
    for i, name in enumerate(["astronaut", "coffee"]):
        img0, img1, H = homography_pair(name, seed=i)
        save_png(root / f"{name}_0.png", img0)
        save_png(root / f"{name}_1.png", img1)
        pairs.append((f"{name}_0.png", f"{name}_1.png", H))
    return {"root": root, "pairs": pairs}


# -- experiments (tests/test_experiments.py, tests/test_report.py) -----------------------------

#: a small sweep on the tiny benchmark with cheap features (SIFT at 320 px, mutual NN + ratio test):
#: only the matcher and RANSAC vary, so the features must be extracted once; 4 configurations x 2 runs
TINY_EXPERIMENT = """
name: tiny-sweep
dataset: {dataset}
preset: synth-tiny
base:
  features: {{model: sift, variant: "", max_keypoints: 512, resize_max: 320, grayscale: true, remove_borders: 0}}
  matching: {{model: nn, features: "", ratio_threshold: 0.8}}
  mapping: {{num_threads: 1}}
grid:
  matching.ratio_threshold: [0.7, 0.9]
  localization.ransac_max_error: [4.0, 12.0]
runs: 2
conditions: [day, night]
bootstrap: {{n_resamples: 300}}
"""


@pytest.fixture(scope="session")
def killed_experiment(tmp_path_factory, tiny_benchmark) -> dict:
    """The tiny sweep run by ``semloc experiment run`` in a subprocess, SIGKILLed as soon as its
    first configuration finished, then resumed in-process. Returns what each phase left."""
    import json
    import signal
    import subprocess
    import sys
    import time

    from semloc.experiments.analysis import analyze, write_analysis, write_combined_submission
    from semloc.experiments.sweep import load_experiment, run_experiment

    root = tmp_path_factory.mktemp("experiment")
    exp_file = root / "tiny.yaml"
    exp_file.write_text(TINY_EXPERIMENT.format(dataset=tiny_benchmark))
    folder = root / "exp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "semloc.cli", "-q", "experiment", "run", str(exp_file), "--output", str(folder)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    deadline = time.time() + 300
    finished: list[Path] = []
    while time.time() < deadline and proc.poll() is None:
        finished = sorted(folder.glob("configs/*/run-*/result.json"))
        if finished:
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    _, err = proc.communicate(timeout=60)
    assert finished, f"no configuration finished before the kill: {err.decode()[-2000:]}"
    before = {p: p.stat().st_mtime_ns for p in sorted(folder.glob("configs/*/run-*/result.json"))}
    exp = load_experiment(exp_file)
    resumed = run_experiment(exp, folder, progress=False)
    analysis = analyze(resumed.records, conditions=exp.conditions, n_resamples=exp.bootstrap.n_resamples)
    write_analysis(folder, analysis, exp.name)
    write_combined_submission(folder, analysis, resumed.records)
    return {
        "folder": folder,
        "exp": exp,
        "dataset": tiny_benchmark,
        "killed_returncode": proc.returncode,
        "before": before,
        "resumed": resumed,
        "analysis": json.loads((folder / "analysis.json").read_text()),
    }


def _session_root(tmp_path_factory) -> Path:
    """A folder every process of this test session sees: with ``pytest -n N`` (pytest-xdist) the
    parent of the workers' own temp folders, else the session's temp folder."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


@pytest.fixture(scope="session")
def tiny_benchmark(tmp_path_factory) -> Path:
    """The rendered ``tiny`` benchmark (semloc.synth), generated once per test session (once for all
    xdist workers: the first renders it while the others wait); returns its root."""
    import fcntl

    from semloc.synth import generate_benchmark

    # SEMLOC_TEST_TINY=DIR keeps the rendered benchmark between sessions (generation resumes and
    # re-renders whatever does not match the config); the tests only read it
    keep = os.environ.get("SEMLOC_TEST_TINY")
    root = Path(keep) if keep else _session_root(tmp_path_factory) / "synth-tiny"
    root.mkdir(parents=True, exist_ok=True)
    with open(root.parent / f".{root.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # blocking: a second worker waits for the first's rendering
        done = root / ".rendered-by-this-session"
        session = str(_session_root(tmp_path_factory))
        if not done.exists() or done.read_text() != session:
            generate_benchmark("tiny", root, seed=0)
            done.write_text(session)
    return root


#: overrides of the synth-tiny pipeline preset used by the shared tiny run (NN matching keeps it cheap)
TINY_RUN_OVERRIDES = ["matching.model=nn", "matching.features=", "matching.mutual=true"]


@pytest.fixture(scope="session")
def tiny_pipeline_run(tiny_benchmark, tmp_path_factory) -> dict:
    """The full pipeline (synth-tiny preset: ALIKED, VLAD retrieval, triangulation, LO-RANSAC; NN
    matching) run once on the tiny benchmark. Keys: ``result`` (PipelineResult), ``dataset``,
    ``conf``, ``root`` (benchmark folder), ``overrides`` (the --set values applied to the preset)."""
    from semloc.config import replace
    from semloc.datasets.synth import load_synth_dataset
    from semloc.pipeline import run_pipeline
    from semloc.pipeline.presets import pipeline_preset

    dataset = load_synth_dataset(tiny_benchmark)
    conf = replace(pipeline_preset("synth-tiny"), TINY_RUN_OVERRIDES)
    result = run_pipeline(dataset, conf, tmp_path_factory.mktemp("tiny-run"))
    return {"result": result, "dataset": dataset, "conf": conf, "root": tiny_benchmark, "overrides": TINY_RUN_OVERRIDES}


#: session fixtures that render the benchmark or run whole pipelines: a test using one is slow
HEAVY_FIXTURES = {"tiny_benchmark", "tiny_pipeline_run", "killed_experiment"}


#: ``pytest -n N``: the modules that share a costly session fixture run on one worker, so it is
#: computed once (each xdist worker has its own session fixtures); every other module is its own unit
XDIST_GROUPS = {
    "tiny_pipeline_run": (
        "tests/test_pipeline.py",
        "tests/test_ownplace.py",
        "tests/test_speed.py",
        "tests/test_benchmark_scripts.py",
        "tests/test_retrieval_index.py",
        "tests/test_diagnose.py",
        "tests/test_cascade.py",
    ),
    "killed_experiment": ("tests/test_experiments.py", "tests/test_report.py"),
}
_GROUP_OF = {module: group for group, modules in XDIST_GROUPS.items() for module in modules}


def pytest_collection_modifyitems(config, items) -> None:
    """The fast lane (``-m "not slow"``) leaves out every test that needs the rendered benchmark;
    a module that uses a grouped session fixture must be in its group (else it would be recomputed)."""
    for item in items:
        used = set(getattr(item, "fixturenames", ()))
        if HEAVY_FIXTURES & used:
            item.add_marker(pytest.mark.slow)
        module = item.nodeid.split("::", 1)[0]
        for fixture, modules in XDIST_GROUPS.items():
            if fixture in used and module not in modules:
                raise pytest.UsageError(
                    f"{module} uses {fixture}: add it to XDIST_GROUPS[{fixture!r}] in tests/conftest.py"
                )


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_make_scheduler(config, log):
    """Whole modules go to one worker (as ``--dist loadscope``), the modules of a group together."""
    from xdist.scheduler import LoadScopeScheduling

    class GroupedModules(LoadScopeScheduling):
        def _split_scope(self, nodeid: str) -> str:
            module = nodeid.split("::", 1)[0]
            return _GROUP_OF.get(module, module)

    return GroupedModules(config, log)
