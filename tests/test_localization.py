"""Localization on a generated scene: accuracy, fallbacks (no matches, degenerate), seeded reproducibility."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from semloc.datasets.base import ImageRecord
from semloc.features.base import Features
from semloc.features.extract import features_to_arrays
from semloc.geometry import Camera, Pose, pose_error, project
from semloc.io.h5 import H5Store, names_to_pair
from semloc.io.pairs import write_pairs
from semloc.io.poses import read_submission
from semloc.localization import LocalizationConfig, covisibility_clusters
from semloc.pipeline.localize import localize, read_log
from semloc.reconstruction import MappingConfig, triangulate
from test_reconstruction import look_at, synthetic_scene


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    root = tmp_path_factory.mktemp("loc")
    scene = synthetic_scene(root, num_images=6, num_points=500, outlier_ratio=0.1, seed=2)
    model_dir = triangulate(
        scene["records"], root, scene["features"], scene["matches"], scene["pairs"], MappingConfig(), root / "sfm"
    )
    scene["model"] = model_dir
    return scene


def write_query(scene, tmp_path, queries: dict, outlier_ratio: float = 0.3, seed: int = 0):
    """Queries ``{name: (pose, point_ids or None = all visible, weights_fn or None)}``: keypoints are
    projections of the true points, matched to the references through the true ids."""
    rng = np.random.default_rng(seed)
    # which keypoint of each reference image observes which true point id
    ref_kp = {n: {int(pid): k for k, pid in enumerate(ids)} for n, (ids, _) in scene["observations"].items()}
    camera = Camera.pinhole(500.0, 500.0, 320.0, 240.0, 640, 480)
    feats, matches = tmp_path / "q_features.h5", tmp_path / "q_matches.h5"
    pairs, records = [], []
    with H5Store(feats) as fs, H5Store(matches) as ms:
        for name, (pose, point_ids, weight_fn) in queries.items():
            uv, depth = project(camera, pose, scene["points"])
            vis = np.flatnonzero((depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < 639) & (uv[:, 1] >= 0) & (uv[:, 1] < 479))
            ids = vis if point_ids is None else np.asarray(point_ids)
            kp = uv[ids] + rng.normal(0, 0.5, (len(ids), 2))
            f = Features(kp, np.ones(len(kp)), np.zeros((len(kp), 4)), (640, 480))
            arrays = features_to_arrays(f, as_half=False)
            wrong = rng.random(len(ids)) < outlier_ratio
            if weight_fn is not None:
                arrays["weights"] = weight_fn(wrong).astype(np.float32)
            fs.put(name, arrays)
            for ref in sorted(ref_kp)[:4]:
                m0 = np.array([ref_kp[ref].get(int(pid), -1) for pid in ids], np.int32)
                m0[wrong] = rng.integers(0, len(ref_kp[ref]), int(wrong.sum()))
                ms.put(names_to_pair(name, ref), {"matches0": m0, "matching_scores0": np.ones(len(m0), np.float32)})
                pairs.append((name, ref))
            records.append(ImageRecord(name, camera, pose))
    write_pairs(tmp_path / "q_pairs.txt", pairs)
    return records, feats, matches, tmp_path / "q_pairs.txt"


def _query_pose(x: float = 0.5) -> Pose:
    return look_at(np.array([x, 1.0, 1.5]), np.array([0.2, 9.5, 2.0]))


def test_localizes_query_with_outliers(model, tmp_path):
    truth = _query_pose()
    recs, feats, matches, pairs = write_query(model, tmp_path, {"q/good.png": (truth, None, None)})
    poses = localize(recs, model["model"], feats, matches, pairs, LocalizationConfig(), tmp_path / "out", seed=1)
    est = read_submission(poses)["q/good.png"]
    dt, dr = pose_error(est, truth)
    assert dt < 0.05 and dr < 0.5, (dt, dr)
    entry = read_log(tmp_path / "out" / "log.jsonl")["q/good.png"]
    assert not entry.fallback and entry.num_inliers > 100
    assert entry.retrieved and entry.num_correspondences >= entry.num_inliers
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["num_fallbacks"] == 0 and summary["seed"] == 1


def test_no_matches_and_degenerate_queries_fall_back(model, tmp_path):
    truth = _query_pose()
    queries = {
        "q/nomatch.png": (truth, np.zeros(0, int), None),
        "q/twopoints.png": (truth, np.array([3, 3, 3, 7, 7, 7]), None),
    }
    recs, feats, matches, pairs = write_query(model, tmp_path, queries, outlier_ratio=0.0)
    recs.append(ImageRecord("q/unretrieved.png", recs[0].camera, truth))
    with H5Store(feats) as fs:
        fs.put(
            "q/unretrieved.png", features_to_arrays(Features(np.zeros((0, 2)), [], np.zeros((0, 4)), (640, 480)), False)
        )
    poses = localize(recs, model["model"], feats, matches, pairs, LocalizationConfig(), tmp_path / "out", seed=0)
    log = read_log(tmp_path / "out" / "log.jsonl")
    assert set(read_submission(poses)) == {r.name for r in recs}
    for name in queries:
        assert log[name].fallback and log[name].reason, log[name]
    assert log["q/unretrieved.png"].fallback and "no retrieved" in log["q/unretrieved.png"].reason
    # the fallback pose is the top retrieved reference's pose
    top = log["q/nomatch.png"].retrieved[0]
    ref = next(r for r in model["records"] if r.name == top)
    assert np.allclose(log["q/nomatch.png"].pose.matrix(), ref.pose.matrix(), atol=1e-9)


def test_planar_scene_does_not_crash(tmp_path):
    """All 3D points on one facade plane: the pose is either right or a flagged fallback."""
    scene = synthetic_scene(tmp_path, num_images=5, num_points=400, outlier_ratio=0.1, seed=4, planar=True)
    model_dir = triangulate(
        scene["records"], tmp_path, scene["features"], scene["matches"], scene["pairs"], MappingConfig(), tmp_path / "m"
    )
    scene["model"] = model_dir
    truth = _query_pose(-0.5)
    recs, feats, matches, pairs = write_query(scene, tmp_path, {"q/plane.png": (truth, None, None)})
    localize(recs, model_dir, feats, matches, pairs, LocalizationConfig(), tmp_path / "out", seed=0)
    entry = read_log(tmp_path / "out" / "log.jsonl")["q/plane.png"]
    if not entry.fallback:
        dt, dr = pose_error(entry.pose, truth)
        assert dt < 0.2 and dr < 1.0, (dt, dr)


@pytest.mark.parametrize("weighted", [False, True])
def test_seeded_ransac_is_bit_identical(model, tmp_path, weighted):
    weight_fn = (lambda wrong: np.where(wrong, 0.05, 1.0)) if weighted else None
    queries = {f"q/{i}.png": (_query_pose(0.3 * i), None, weight_fn) for i in range(3)}
    recs, feats, matches, pairs = write_query(model, tmp_path, queries, outlier_ratio=0.5)
    conf = LocalizationConfig(weighted=weighted)
    a = localize(recs, model["model"], feats, matches, pairs, conf, tmp_path / "a", seed=7)
    b = localize(recs, model["model"], feats, matches, pairs, conf, tmp_path / "b", seed=7)
    assert a.read_bytes() == b.read_bytes()
    log = read_log(tmp_path / "a" / "log.jsonl")
    for name, (pose, _, _) in queries.items():
        assert not log[name].fallback
        assert log[name].method == ("weighted-ransac" if weighted else "pycolmap-lo-ransac")
        dt, dr = pose_error(log[name].pose, pose)
        assert dt < 0.05 and dr < 0.5, (name, dt, dr)


def test_weighted_trials_survive_a_best_hypothesis_of_almost_no_weight():
    """The crowded city's query-weight runs died here (ZeroDivisionError): a first best hypothesis
    with one inlier of weight 0.1 among ~5000 correspondences gives an all-inlier probability near
    1e-19, and log(1 - p) was 0.0."""
    from semloc.localization.ransac import _num_trials

    assert _num_trials(2e-5, 0.9999, 100, 10000) == 10000
    assert _num_trials(1e-80, 0.9999, 100, 10000) == 10000  # p underflows to 0
    assert _num_trials(0.5, 0.9999, 100, 10000) == 143  # ceil(log(1e-4) / log(1 - 0.5**4))
    assert _num_trials(0.999, 0.9999, 100, 10000) == 100


def test_weighted_ransac_on_nearly_pure_outliers_ends(model):
    """Thousands of random 2D-3D pairs with a few true ones of low weight: no exception, and a pose
    (if any) is only reported with at least the sample size of inliers."""
    from semloc.localization.ransac import SAMPLE_SIZE, weighted_ransac

    rng = np.random.default_rng(0)
    pose = _query_pose(0.0)
    camera = Camera.pinhole(500.0, 500.0, 320.0, 240.0, 640, 480)
    uv, depth = project(camera, pose, model["points"])
    good = np.flatnonzero(depth > 0)[:3]
    n = 5000
    p2d = np.concatenate([uv[good], rng.uniform(0, 640, (n, 2))]) + 0.5
    p3d = np.concatenate([model["points"][good], rng.normal(0, 5, (n, 3))])
    weights = np.concatenate([np.full(len(good), 0.1), np.ones(n)])
    conf = LocalizationConfig(weighted=True, ransac_max_trials=2000)
    est = weighted_ransac(p2d, p3d, weights, camera.to_pycolmap(), conf, seed=3)
    assert est is None or est.num_inliers >= SAMPLE_SIZE


def test_localization_resumes_from_log(model, tmp_path):
    queries = {f"q/{i}.png": (_query_pose(0.2 * i), None, None) for i in range(2)}
    recs, feats, matches, pairs = write_query(model, tmp_path, queries)
    out = tmp_path / "out"
    localize(recs[:1], model["model"], feats, matches, pairs, LocalizationConfig(), out, seed=0)
    (out / "summary.json").unlink()  # as if killed before the end
    with open(out / "log.jsonl", "a") as fh:
        fh.write('{"name": "q/1.png", "qv')  # half-written line of a killed run
    poses = localize(recs, model["model"], feats, matches, pairs, LocalizationConfig(), out, seed=0)
    assert set(read_submission(poses)) == {"q/0.png", "q/1.png"}
    assert len(read_log(out / "log.jsonl")) == 2


class _FakeModel:
    def __init__(self, points: dict[str, list[int]]):
        self.points = points

    def point_ids(self, name):
        return np.array(self.points[name])


def test_covisibility_clusters_split_disconnected_images():
    fake = _FakeModel({"a": [1, 2, -1], "b": [2, 3], "c": [10, 11], "d": [-1], "e": [3]})
    clusters = covisibility_clusters(["c", "a", "b", "d", "e"], fake)
    assert clusters == [["a", "b", "e"], ["c"], ["d"]]


def test_same_folder_other_inputs_recomputes_instead_of_reusing(model, tmp_path, caplog):
    """A finished localization folder is reused only for the same config, seed and input files."""
    queries = {f"q/{i}.png": (_query_pose(0.2 * i), None, None) for i in range(2)}
    recs, feats, matches, pairs = write_query(model, tmp_path, queries, outlier_ratio=0.3)
    out = tmp_path / "out"
    localize(recs, model["model"], feats, matches, pairs, LocalizationConfig(), out, seed=0)
    summary = json.loads((out / "summary.json").read_text())
    stamp = (out / "poses.txt").stat().st_mtime_ns
    localize(recs, model["model"], feats, matches, pairs, LocalizationConfig(), out, seed=0)
    assert (out / "poses.txt").stat().st_mtime_ns == stamp  # same inputs: reused
    with caplog.at_level("WARNING"):
        localize(recs, model["model"], feats, matches, pairs, LocalizationConfig(ransac_max_error=4.0), out, seed=3)
    assert "made from other inputs" in caplog.text and str(out) in caplog.text
    again = json.loads((out / "summary.json").read_text())
    assert again["seed"] == 3 and summary["seed"] == 0
    assert json.loads((out / "inputs.json").read_text())["config"]["localization"]["ransac_max_error"] == 4.0
    # an input file rewritten after the run (same path, other content) also recomputes
    stamp = (out / "poses.txt").stat().st_mtime_ns
    os.utime(matches, ns=(os.stat(matches).st_atime_ns, os.stat(matches).st_mtime_ns + 10**9))
    localize(recs, model["model"], feats, matches, pairs, LocalizationConfig(ransac_max_error=4.0), out, seed=3)
    assert (out / "poses.txt").stat().st_mtime_ns != stamp
