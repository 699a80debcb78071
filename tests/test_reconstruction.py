"""Triangulation from known poses on a generated scene with known 3D structure."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from semloc.datasets.base import ImageRecord
from semloc.features.base import Features
from semloc.features.extract import features_to_arrays
from semloc.geometry import Camera, Pose, project
from semloc.io.h5 import H5Store, names_to_pair
from semloc.pairs import pairs_from_poses
from semloc.reconstruction import MappingConfig, triangulate
from semloc.reconstruction.triangulation import epipolar_errors, is_finished


def look_at(center: np.ndarray, target: np.ndarray) -> Pose:
    """World→camera pose of a camera at ``center`` looking at ``target`` (y down ≈ world -z)."""
    z = target - center
    z = z / np.linalg.norm(z)
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return Pose.from_center(np.stack([x, y, z]), center)


def synthetic_scene(
    tmp_path,
    num_images: int = 8,
    num_points: int = 600,
    noise_px: float = 0.3,
    outlier_ratio: float = 0.2,
    seed: int = 0,
    planar: bool = False,
):
    """Cameras on a line facing a block of 3D points (or a single facade plane when ``planar``);
    features and matches written straight from the projections (with pixel noise and wrong
    matches), no images."""
    rng = np.random.default_rng(seed)
    depth = np.full(num_points, 10.0) if planar else rng.uniform(8, 11, num_points)
    points = np.stack([rng.uniform(-4, 4, num_points), depth, rng.uniform(0, 4, num_points)], 1)
    camera = Camera.pinhole(500.0, 500.0, 320.0, 240.0, 640, 480)
    records, observations = [], {}
    for i in range(num_images):
        center = np.array([-3.0 + 6.0 * i / (num_images - 1), 0.0, 1.6])
        pose = look_at(center, np.array([0.0, 9.5, 2.0]))
        name = f"db/{i:03d}.png"
        records.append(ImageRecord(name, camera, pose))
        uv, depth = project(camera, pose, points)
        visible = (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < 639) & (uv[:, 1] >= 0) & (uv[:, 1] < 479)
        ids = np.flatnonzero(visible)
        ids = ids[rng.permutation(len(ids))]  # keypoint order unrelated to point order
        kp = uv[ids] + rng.normal(0, noise_px, (len(ids), 2))
        observations[name] = (ids, kp)
    feats = tmp_path / "features.h5"
    with H5Store(feats) as store:
        for name, (_ids, kp) in observations.items():
            f = Features(kp, np.ones(len(kp)), rng.normal(size=(len(kp), 8)), (640, 480))
            store.put(name, features_to_arrays(f, as_half=False))
    pairs = pairs_from_poses(records, tmp_path / "pairs.txt", num_pairs=5, max_angle=60)
    matches = tmp_path / "matches.h5"
    with H5Store(matches) as store:
        for n0, n1 in sorted({tuple(sorted(p)) for p in (l.split() for l in pairs.read_text().splitlines())}):
            ids0, _ = observations[n0]
            ids1, _ = observations[n1]
            where1 = {pid: k for k, pid in enumerate(ids1)}
            m0 = np.array([where1.get(pid, -1) for pid in ids0], np.int32)
            wrong = rng.random(len(m0)) < outlier_ratio
            m0[wrong] = rng.integers(0, len(ids1), wrong.sum())
            store.put(names_to_pair(n0, n1), {"matches0": m0, "matching_scores0": np.ones(len(m0), np.float32)})
    return {
        "records": records,
        "points": points,
        "observations": observations,
        "features": feats,
        "matches": matches,
        "pairs": pairs,
        "root": tmp_path,
    }


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return synthetic_scene(tmp_path_factory.mktemp("scene"))


def _errors_to_truth(model_dir, scene) -> np.ndarray:
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    errors = []
    for p in rec.points3D.values():
        # the true point of a track: majority vote over its observations' true ids
        votes = []
        for el in p.track.elements:
            name = rec.images[el.image_id].name
            ids, _ = scene["observations"][name]
            votes.append(ids[el.point2D_idx])
        true_id = np.bincount(votes).argmax()
        errors.append(np.linalg.norm(np.asarray(p.xyz) - scene["points"][true_id]))
    return np.array(errors)


@pytest.mark.parametrize("verification", ["epipolar", "both"])
def test_triangulation_recovers_structure(scene, tmp_path, verification):
    conf = MappingConfig(verification=verification)
    out = tmp_path / verification
    model = triangulate(scene["records"], scene["root"], scene["features"], scene["matches"], scene["pairs"], conf, out)
    stats = json.loads((out / "stats.json").read_text())
    assert stats["num_points3D"] > 300, stats
    assert stats["mean_track_length"] > 3.0
    assert 0 < stats["mean_reprojection_error"] < 1.5
    errors = _errors_to_truth(model, scene)
    assert np.median(errors) < 0.05, np.median(errors)
    # poses are known and must be unchanged
    import pycolmap

    rec = pycolmap.Reconstruction(str(model))
    for r in scene["records"]:
        img = rec.find_image_with_name(r.name)
        est = Pose.from_pycolmap(img.cam_from_world())
        assert np.allclose(est.matrix(), r.pose.matrix(), atol=1e-6)


def test_triangulation_is_resumable(scene, tmp_path):
    conf = MappingConfig()
    out = tmp_path / "model"
    model = triangulate(scene["records"], scene["root"], scene["features"], scene["matches"], scene["pairs"], conf, out)
    assert is_finished(out)
    stamp = (model / "points3D.bin").stat().st_mtime_ns
    triangulate(scene["records"], scene["root"], scene["features"], scene["matches"], scene["pairs"], conf, out)
    assert (model / "points3D.bin").stat().st_mtime_ns == stamp


def test_epipolar_errors_zero_for_true_correspondences(scene):
    r0, r1 = scene["records"][0], scene["records"][2]
    X = scene["points"][:50]
    uv0, _ = project(r0.camera, r0.pose, X)
    uv1, _ = project(r1.camera, r1.pose, X)
    cam = r0.camera.to_pycolmap()
    err = epipolar_errors(uv0 + 0.5, uv1 + 0.5, cam, cam, r0.pose, r1.pose)
    assert np.max(err) < 1e-6
    shifted = epipolar_errors(uv0 + 0.5, uv1 + 0.5 + np.array([0.0, 10.0]), cam, cam, r0.pose, r1.pose)
    assert np.median(shifted) > 1.0


def test_triangulation_without_poses_is_a_clear_error(scene, tmp_path):
    recs = [ImageRecord(r.name, r.camera, None) for r in scene["records"]]
    with pytest.raises(ValueError, match="poses"):
        triangulate(
            recs, scene["root"], scene["features"], scene["matches"], scene["pairs"], MappingConfig(), tmp_path / "m"
        )


def test_sfm_from_scratch_recovers_cameras_up_to_similarity(tmp_path):
    import pycolmap

    scene = synthetic_scene(tmp_path, num_images=6, num_points=400, outlier_ratio=0.1, seed=1)
    records = [ImageRecord(r.name, r.camera, None) for r in scene["records"]]
    conf = MappingConfig(method="sfm")
    from semloc.reconstruction import build_model

    model = build_model(
        records, scene["root"], scene["features"], scene["matches"], scene["pairs"], conf, tmp_path / "sfm", seed=3
    )
    rec = pycolmap.Reconstruction(str(model))
    assert rec.num_reg_images() == 6
    names = [r.name for r in scene["records"]]
    centres = np.stack([r.pose.center for r in scene["records"]])
    est = np.stack([np.asarray(rec.find_image_with_name(n).projection_center()) for n in names])
    # similarity alignment (Umeyama) of estimated centres onto true centres
    mu_e, mu_t = est.mean(0), centres.mean(0)
    U, S, Vt = np.linalg.svd((centres - mu_t).T @ (est - mu_e))
    D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / np.sum((est - mu_e) ** 2)
    aligned = s * (est - mu_e) @ R.T + mu_t
    assert np.max(np.linalg.norm(aligned - centres, axis=1)) < 0.05


def test_triangulation_into_a_folder_of_other_inputs_recomputes(scene, tmp_path, caplog):
    out = tmp_path / "model"
    args = (scene["records"], scene["root"], scene["features"], scene["matches"], scene["pairs"])
    model = triangulate(*args, MappingConfig(), out)
    stamp = (model / "points3D.bin").stat().st_mtime_ns
    with caplog.at_level("WARNING"):
        triangulate(*args, MappingConfig(min_tri_angle=2.0), out)
    assert "made from other inputs" in caplog.text
    assert (model / "points3D.bin").stat().st_mtime_ns != stamp
    # an edited reference pose is another input too
    stamp = (model / "points3D.bin").stat().st_mtime_ns
    moved = [
        dataclasses.replace(r, pose=Pose(r.pose.R, r.pose.t + 0.01)) if i == 0 else r for i, r in enumerate(args[0])
    ]
    triangulate(moved, *args[1:], MappingConfig(min_tri_angle=2.0), out)
    assert (model / "points3D.bin").stat().st_mtime_ns != stamp
