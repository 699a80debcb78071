"""The Ray executor on a real local Ray instance (2 CPUs, 200 MB object store, session files under
the test's tmp folder): same features, matches and poses as the local executor on the tiny
benchmark, a worker killed during matching, a failing work unit retried then reported by name."""

from __future__ import annotations

import json
import logging
import os
import signal
import threading
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from semloc.config import ConfigError, replace
from semloc.io.h5 import H5Store, list_entries, names_to_pair
from semloc.pipeline.config import PipelineConfig
from semloc.runtime.executor import ExecutorConfig, ExecutorError, LocalExecutor, Task, make_units
from semloc.testing import SIFT_NN_RATIO

ray = pytest.importorskip("ray")

#: cheap features for the tiny benchmark: SIFT at 320 px, NN + ratio
SIFT_NN = SIFT_NN_RATIO


@pytest.fixture(scope="module")
def ray_cluster(tmp_path_factory):
    """A real local Ray instance for this module; stopped at teardown (only the processes it started)."""
    tmp = Path(tmp_path_factory.mktemp("ray"))
    ray.init(
        num_cpus=2,
        object_store_memory=200 * 1024 * 1024,
        _temp_dir=str(tmp),
        include_dashboard=False,
        log_to_driver=False,
    )
    try:
        yield tmp
    finally:
        ray.shutdown()


def h5_contents(path: Path) -> dict:
    """Every entry's arrays and the root attributes of a store (what a consumer reads)."""
    out: dict = {"__attrs__": {}}
    with h5py.File(path, "r") as fh:
        out["__attrs__"] = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in fh.attrs.items()}
        for key in list_entries(path):
            out[key] = {name: fh[key][name][()] for name in fh[key].keys()}
    return out


def assert_same_store(a: Path, b: Path) -> None:
    ca, cb = h5_contents(a), h5_contents(b)
    assert sorted(ca) == sorted(cb), f"{a.name}: different entries"
    for key in ca:
        if key == "__attrs__":
            assert ca[key] == cb[key]
            continue
        assert sorted(ca[key]) == sorted(cb[key]), key
        for name, arr in ca[key].items():
            assert arr.dtype == cb[key][name].dtype and np.array_equal(arr, cb[key][name]), f"{key}/{name} differs"


# -- config (no Ray needed) ---------------------------------------------------------------------------


def test_executor_config_is_checked_and_never_in_stage_keys(tiny_benchmark):
    from semloc.datasets.synth import load_synth_dataset
    from semloc.pipeline.presets import pipeline_preset
    from semloc.pipeline.stages import plan_stages

    with pytest.raises(ConfigError, match="executor.kind"):
        ExecutorConfig(kind="dask")
    with pytest.raises(ConfigError, match="executor.address"):
        ExecutorConfig(kind="ray", address="somewhere")
    assert ExecutorConfig(address="").address is None
    dataset = load_synth_dataset(tiny_benchmark)
    local = pipeline_preset("synth-tiny")
    on_ray = replace(local, ["executor.kind=ray", "executor.address=auto", "executor.num_workers=8"])
    assert isinstance(on_ray, PipelineConfig) and on_ray.executor.kind == "ray"
    a, b = plan_stages(local, dataset, "/out"), plan_stages(on_ray, dataset, "/out")
    assert {k: s.hash for k, s in a.items()} == {k: s.hash for k, s in b.items()}


def test_cli_executor_flags_become_config():
    from semloc.cli import build_parser
    from semloc.cli.common import executor_config, executor_overrides

    args = build_parser().parse_args(
        ["match", "--pairs", "p", "--features", "f", "--output", "o", "--executor-kind", "ray"]
        + ["--executor-address", "auto", "--num-workers", "3", "--max-retries", "1"]
    )
    conf = executor_config(args)
    assert (conf.kind, conf.address, conf.num_workers, conf.max_retries) == ("ray", "auto", 3, 1)
    run_args = build_parser().parse_args(["run", "--dataset", "d", "--output", "o", "--executor-kind", "ray"])
    assert executor_overrides(run_args) == ["executor.kind=ray"]


def test_ray_without_address_or_running_ray_is_a_clear_error(tmp_path):
    from semloc.runtime.executor import build_executor

    if ray.is_initialized():
        pytest.skip("a Ray instance is running in this process")
    ex = build_executor(ExecutorConfig(kind="ray"))
    units = make_units(["a"], 1)
    with pytest.raises(ExecutorError, match="executor.address=local"):
        list(ex.map_units(Task("t", setup=_identity_worker), units, desc="t"))


def _identity_worker():
    return lambda payload: payload


# -- Ray: identical results -----------------------------------------------------------------------------


@pytest.mark.slow
def test_ray_pipeline_matches_local_run(ray_cluster, tiny_benchmark, tmp_path):
    """The whole tiny pipeline (SIFT + NN) on 2 Ray workers, in chunks of 3 (so units finish out
    of order): the same features, matches, poses and localization log as in this process."""
    from semloc.datasets.synth import load_synth_dataset
    from semloc.pipeline import run_pipeline
    from semloc.pipeline.localize import read_log
    from semloc.pipeline.presets import pipeline_preset

    dataset = load_synth_dataset(tiny_benchmark)
    base = replace(pipeline_preset("synth-tiny"), SIFT_NN)
    local = run_pipeline(dataset, base, tmp_path / "local")
    on_ray = replace(base, ["executor.kind=ray", "executor.num_workers=2", "executor.chunk_size=3"])
    remote = run_pipeline(dataset, on_ray, tmp_path / "ray")

    assert remote.run_dir.name == local.run_dir.name  # the executor is in no cache key
    for name, stage in local.stages.items():
        assert remote.stages[name].hash == stage.hash
    for stage, output in (("features", "features"), ("reference_matches", "matches"), ("query_matches", "matches")):
        assert_same_store(local.stages[stage].outputs[output], remote.stages[stage].outputs[output])
    assert remote.poses.read_text() == local.poses.read_text()
    a, b = read_log(local.log), read_log(remote.log)
    assert sorted(a) == sorted(b) == sorted(q.name for q in dataset.queries)
    for name in a:
        ea, eb = a[name].__dict__.copy(), b[name].__dict__.copy()
        ea.pop("time_s"), eb.pop("time_s")
        assert ea == eb, name
    assert sum(not r.fallback for r in a.values()) > 0  # some queries really localized
    # the log is written in query order by both executors
    assert [json.loads(x)["name"] for x in remote.log.read_text().splitlines()] == sorted(a)


@pytest.mark.slow
def test_ray_learned_features_match_local(ray_cluster, tiny_benchmark, tmp_path):
    """ALIKED + LightGlue (one thread per worker, as OMP_NUM_THREADS=1 here): bit-identical stores."""
    from semloc.features.base import ExtractorConfig
    from semloc.features.extract import extract
    from semloc.matching.base import MatcherConfig
    from semloc.matching.match import match

    assert int(os.environ.get("OMP_NUM_THREADS", "0")) == 1, "run the tests with OMP_NUM_THREADS=1"
    images = tiny_benchmark / "images"
    names = sorted(p.relative_to(images).as_posix() for p in images.rglob("*.png"))[:6]
    conf = ExtractorConfig(model="aliked", variant="aliked-n16", max_keypoints=256, resize_max=320)
    ray_conf = ExecutorConfig(kind="ray", num_workers=2, chunk_size=2)
    extract(images, conf, tmp_path / "local.h5", names=names)
    extract(images, conf, tmp_path / "ray.h5", names=names, executor=ray_conf)
    assert_same_store(tmp_path / "local.h5", tmp_path / "ray.h5")
    pairs = [(names[i], names[j]) for i in range(len(names)) for j in range(i + 1, len(names))][:6]
    mconf = MatcherConfig(model="lightglue", features="aliked")
    match(pairs, tmp_path / "local.h5", mconf, tmp_path / "m-local.h5")
    match(pairs, tmp_path / "local.h5", mconf, tmp_path / "m-ray.h5", executor=ray_conf)
    assert_same_store(tmp_path / "m-local.h5", tmp_path / "m-ray.h5")


# -- Ray: faults ----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sift_features(tiny_benchmark, tmp_path_factory) -> dict:
    """SIFT features of the tiny benchmark's references and every pair of them (435)."""
    from semloc.datasets.synth import load_synth_dataset
    from semloc.features.base import ExtractorConfig
    from semloc.features.extract import extract

    dataset = load_synth_dataset(tiny_benchmark)
    root = tmp_path_factory.mktemp("sift")
    refs = sorted(r.name for r in dataset.references)
    conf = ExtractorConfig(model="sift", max_keypoints=512, resize_max=320, grayscale=True, remove_borders=0)
    path = extract(dataset.image_dir, conf, root / "features.h5", names=refs)
    pairs = [(refs[i], refs[j]) for i in range(len(refs)) for j in range(i + 1, len(refs))]
    return {"path": path, "pairs": pairs, "refs": refs, "root": root}


NN = {"model": "nn", "features": "", "ratio_threshold": 0.8}


@pytest.mark.slow
def test_worker_killed_during_matching_run_finishes_identical(ray_cluster, sift_features, tmp_path):
    from semloc.matching.base import MatcherConfig
    from semloc.matching.match import match
    from semloc.runtime.ray_executor import RayExecutor

    conf = MatcherConfig(**NN)
    pairs = sift_features["pairs"]
    match(pairs, sift_features["path"], conf, tmp_path / "local.h5")

    ex = RayExecutor(ExecutorConfig(kind="ray", num_workers=2, chunk_size=1, max_retries=2))
    out = tmp_path / "ray.h5"
    errors: list[BaseException] = []

    def run() -> None:
        try:
            match(pairs, sift_features["path"], conf, out, executor=ex)
        except BaseException as err:  # re-raised in the test thread
            errors.append(err)

    thread = threading.Thread(target=run)
    thread.start()
    staging = out.with_name(out.name + ".staging")
    deadline = time.time() + 120
    while time.time() < deadline and thread.is_alive():
        if staging.exists() and len(list(staging.glob("*.npz"))) >= 20:  # matching is under way
            break
        time.sleep(0.005)
    assert thread.is_alive(), "matching finished before a worker could be killed"
    victim = ex.worker_pids()[0]
    os.kill(victim, signal.SIGKILL)
    thread.join(timeout=300)
    try:
        assert not errors, errors
        assert ex.restarts >= 1 and ex.failed_attempts >= 1
        assert victim not in ex.worker_pids()[-ex.num_workers :]  # a new process took its place
        assert_same_store(tmp_path / "local.h5", out)
    finally:
        ex.close()


@pytest.mark.slow
def test_failing_unit_is_retried_then_named(ray_cluster, sift_features, tmp_path, caplog):
    """A features file where one image has 64-dim descriptors (the others 128): the matcher raises on
    its pairs; the unit is retried max_retries times, then a one-line error names its pair; the
    pairs written before it are committed and equal to a local run's."""
    from semloc.features.extract import features_info
    from semloc.matching.base import MatcherConfig
    from semloc.matching.match import match

    src = sift_features["path"]
    refs = sift_features["refs"]
    bad = refs[10]
    broken = tmp_path / "broken.h5"
    with H5Store(broken, attrs={"semloc_features": features_info(src)}) as store, h5py.File(src, "r") as fh:
        for name in refs:
            arrays = {k: fh[name][k][()] for k in fh[name]}
            if name == bad:
                arrays["descriptors"] = arrays["descriptors"][:64]
            store.put(name, arrays)
    chain = [(refs[i], refs[i + 1]) for i in range(len(refs) - 1) if bad not in (refs[i], refs[i + 1])]
    pairs = chain[:9] + [(refs[9], bad)] + chain[9:]  # the 10th pair is the only one with `bad`
    conf = MatcherConfig(**NN)
    match(pairs[:9], src, conf, tmp_path / "local.h5")
    out = tmp_path / "ray.h5"
    ray_conf = ExecutorConfig(kind="ray", num_workers=2, chunk_size=1, max_retries=2)
    with caplog.at_level(logging.WARNING, logger="semloc.runtime.ray_executor"):
        with pytest.raises(ExecutorError) as info:
            match(pairs, broken, conf, out, executor=ray_conf)
    message = str(info.value)
    assert "\n" not in message
    assert f"({refs[9]} {bad})" in message and "failed 3 times" in message and "max_retries=2" in message
    retries = [r for r in caplog.records if "retrying" in r.getMessage() and f"{refs[9]} {bad}" in r.getMessage()]
    assert len(retries) == 2
    # committed work is intact: the pairs before the failing one, readable and as a local run made them
    written = set(list_entries(out))
    assert {names_to_pair(a, b) for a, b in pairs[:9]} <= written
    assert names_to_pair(refs[9], bad) not in written
    local = h5_contents(tmp_path / "local.h5")
    remote = h5_contents(out)
    for key in local:
        if key != "__attrs__":
            for name, arr in local[key].items():
                assert np.array_equal(arr, remote[key][name])


def test_local_executor_runs_units_in_order_with_one_setup():
    calls = []

    units = make_units(list(range(10)), 3)
    assert [u.names for u in units] == [("0", "1", "2"), ("3", "4", "5"), ("6", "7", "8"), ("9",)]
    out = list(LocalExecutor().map_units(Task("t", setup=_counting_setup, setup_args=(calls,)), units, desc="t"))
    assert [u.index for u, _ in out] == [0, 1, 2, 3] and [r for _, r in out][1] == (3, 4, 5)
    assert calls == ["setup"]


def _counting_setup(calls: list):
    calls.append("setup")
    return lambda payload: payload


@pytest.mark.slow
def test_cli_address_local_starts_and_stops_its_own_ray(tiny_benchmark, tmp_path):
    """``semloc extract --executor-kind ray --executor-address local`` in a fresh process: Ray's session
    files go to --ray-temp-dir, the features equal a local extraction, and no Ray process of that
    session is left when the command returns."""
    import subprocess
    import sys

    images = tiny_benchmark / "images"
    names = sorted(p.relative_to(images).as_posix() for p in images.rglob("*.png"))[:12]
    (tmp_path / "names.txt").write_text("\n".join(names) + "\n")
    session = tmp_path / "rt"
    common = ["--images", str(images), "--names", str(tmp_path / "names.txt"), "--preset", "sift"]
    common += ["--set", "max_keypoints=256", "--set", "resize_max=320"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "RAY_USAGE_STATS_ENABLED": "0"}
    cli = [sys.executable, "-m", "semloc.cli", "-q", "extract"]
    subprocess.run(cli + common + ["--output", str(tmp_path / "local.h5")], env=env, check=True, timeout=300)
    ray_flags = ["--executor-kind", "ray", "--executor-address", "local", "--num-workers", "2"]
    proc = subprocess.run(
        cli + common + ["--output", str(tmp_path / "ray.h5")] + ray_flags + ["--ray-temp-dir", str(session)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert_same_store(tmp_path / "local.h5", tmp_path / "ray.h5")
    assert any(session.glob("session_*")), "Ray's session files are not under --ray-temp-dir"
    from semloc.runtime.ray_executor import temp_link

    link = temp_link(session.resolve())
    assert not link.exists() and not link.is_symlink(), "the short link to the session folder was not removed"
    left: list[str] = ["?"]
    deadline = time.time() + 20  # Ray's processes exit within moments of ray.shutdown()
    while left and time.time() < deadline:
        left = []
        for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
            try:
                text = cmdline.read_bytes().decode(errors="replace")
                if str(session) in text or str(link) in text:
                    left.append(cmdline.parent.name)
            except OSError:
                continue
        time.sleep(0.5)
    assert not left, f"Ray processes of the session still running: {left}"
