"""Reference model from known poses: database → match verification → ``pycolmap.triangulate_points``.

Output folder layout::

    <output>/database.db     COLMAP database (keypoints +0.5, raw and verified matches)
    <output>/model/          the triangulated COLMAP model (binary)
    <output>/stats.json      points, mean track length, mean reprojection error, verification counts

A folder whose ``stats.json`` and ``model/points3D.bin`` exist is finished and is not rebuilt.
"""

from __future__ import annotations

import logging
import shutil
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from semloc.config import to_dict
from semloc.datasets.base import ImageRecord
from semloc.geometry import Pose
from semloc.io.colmap_logging import capture_colmap_log
from semloc.io.identity import IDENTITY_FILE, claim_folder, make_identity
from semloc.io.pairs import read_pairs, write_pairs
from semloc.reconstruction.config import MappingConfig
from semloc.reconstruction.database import DatabaseIndex, write_database
from semloc.reconstruction.stats import model_stats, read_stats, write_stats
from semloc.runtime.threads import pycolmap_threads

logger = logging.getLogger(__name__)

MODEL_DIR = "model"
STATS_FILE = "stats.json"
#: COLMAP's own log of the mapping (verification, triangulation), in the model's folder
COLMAP_LOG = "colmap.log"


def is_finished(output: str | Path) -> bool:
    output = Path(output)
    return (output / STATS_FILE).exists() and (output / MODEL_DIR / "points3D.bin").exists()


def claim_model_folder(
    output: Path,
    method: str,
    records: Sequence[ImageRecord],
    image_dir: str | Path,
    inputs: dict[str, str | Path],
    conf: MappingConfig,
    seed: int,
    overwrite: bool,
) -> bool:
    """Record what the model in ``output`` is made from; True when a finished model of exactly these
    inputs is there (reuse it), else the folder's old results are removed (:mod:`semloc.io.identity`)."""
    identity = make_identity(
        {
            "method": method,
            "mapping": to_dict(conf),
            "seed": int(seed),
            "image_dir": str(image_dir),
            "images": [
                [
                    r.name,
                    None if r.pose is None else [*r.pose.qvec.tolist(), *r.pose.t.tolist()],
                    r.camera.model,
                    r.camera.params.tolist(),
                ]
                for r in sorted(records, key=lambda r: r.name)
            ],
        },
        inputs,
    )
    if overwrite:
        (output / IDENTITY_FILE).unlink(missing_ok=True)
    results = (MODEL_DIR, STATS_FILE, "database.db", "pairs-db.txt", COLMAP_LOG)
    return claim_folder(output, identity, results, f"mapping ({method})") and is_finished(output)


def fresh_dir(path: Path) -> Path:
    """An empty folder at ``path`` (leftovers of an interrupted run are removed)."""
    if path.exists():
        shutil.rmtree(path)
    path.mkdir(parents=True)
    return path


def publish_model(rec, output: Path) -> Path:
    """Write ``rec`` to ``output/.model.tmp`` and move it to ``output/model`` in one rename; an older
    model there is replaced only then, so a crash never leaves a half-written or missing model."""
    tmp_dir = fresh_dir(output / ".model.tmp")
    rec.write(str(tmp_dir))
    model_dir = output / MODEL_DIR
    if model_dir.exists():
        shutil.rmtree(model_dir)
    tmp_dir.rename(model_dir)
    return model_dir


def essential_from_poses(pose0: Pose, pose1: Pose) -> np.ndarray:
    """E with ``x1ᵀ E x0 = 0`` for normalised camera coordinates of cameras 0 and 1."""
    rel = pose1 * pose0.inverse()
    t = rel.t
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return tx @ rel.R


def _normalised(camera, points: np.ndarray) -> np.ndarray:
    """Homogeneous normalised coordinates (N×3) of COLMAP-convention pixels (undistorted)."""
    xy = camera.cam_from_img(np.ascontiguousarray(points, np.float64))
    return np.concatenate([xy, np.ones((len(xy), 1))], 1)


def epipolar_errors(kp0: np.ndarray, kp1: np.ndarray, cam0, cam1, pose0: Pose, pose1: Pose) -> np.ndarray:
    """Symmetric point-to-epipolar-line distance (px, the larger of the two images) of each
    correspondence ``kp0[i] ↔ kp1[i]`` (COLMAP pixel convention, pycolmap cameras)."""
    if len(kp0) == 0:
        return np.zeros(0)
    E = essential_from_poses(pose0, pose1)
    x0, x1 = _normalised(cam0, kp0), _normalised(cam1, kp1)
    l1 = x0 @ E.T  # lines in image 1
    l0 = x1 @ E  # lines in image 0
    d1 = np.abs(np.sum(l1 * x1, 1)) / np.maximum(np.linalg.norm(l1[:, :2], axis=1), 1e-12)
    d0 = np.abs(np.sum(l0 * x0, 1)) / np.maximum(np.linalg.norm(l0[:, :2], axis=1), 1e-12)
    return np.maximum(d0 * cam0.mean_focal_length(), d1 * cam1.mean_focal_length())


def _verify(
    db_path: Path,
    index: DatabaseIndex,
    records: dict[str, ImageRecord],
    pairs: list[tuple[str, str]],
    conf: MappingConfig,
    pairs_path: Path,
) -> dict[str, float]:
    """Write verified two-view geometries; returns counts for the stats file."""
    import pycolmap

    if conf.verification in ("geometric", "both"):
        opts = pycolmap.TwoViewGeometryOptions()
        opts.ransac.max_error = conf.geometric_max_error
        opts.min_num_inliers = conf.min_matches
        with capture_colmap_log(db_path.parent / COLMAP_LOG):
            pycolmap.verify_matches(str(db_path), str(pairs_path), opts)
    db = pycolmap.Database.open(str(db_path))
    cams = {cid: cam.to_pycolmap(camera_id=cid) for cid, cam in index.cameras.items()}
    kept = raw_total = verified_total = 0
    try:
        seen: set[tuple[int, int]] = set()
        for n0, n1 in tqdm(pairs, desc="verify", unit="pair", disable=None):
            id0, id1 = index.image_ids[n0], index.image_ids[n1]
            key = (min(id0, id1), max(id0, id1))
            if id0 == id1 or key in seen:
                continue
            seen.add(key)
            if key[0] != id0:
                n0, n1, id0, id1 = n1, n0, id1, id0
            raw = db.read_matches(id0, id1)
            raw_total += len(raw)
            if conf.verification == "none":
                inliers = raw
            else:
                if conf.verification == "geometric":
                    continue  # verify_matches already wrote the geometry
                if conf.verification == "both":  # epipolar check of the geometric inliers
                    candidates = np.zeros((0, 2), np.uint32)
                    if db.exists_two_view_geometry(id0, id1):
                        candidates = np.asarray(db.read_two_view_geometry(id0, id1).inlier_matches)
                        db.delete_two_view_geometry(id0, id1)
                else:
                    candidates = np.asarray(raw)
                candidates = candidates.reshape(-1, 2)
                k0 = db.read_keypoints(id0)[:, :2]
                k1 = db.read_keypoints(id1)[:, :2]
                err = epipolar_errors(
                    k0[candidates[:, 0]],
                    k1[candidates[:, 1]],
                    cams[index.camera_ids[n0]],
                    cams[index.camera_ids[n1]],
                    _known_pose(records[n0]),
                    _known_pose(records[n1]),
                )
                inliers = candidates[err <= conf.epipolar_max_error]
            if len(inliers) < conf.min_matches:
                continue
            geom = pycolmap.TwoViewGeometry()
            geom.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            geom.inlier_matches = np.ascontiguousarray(inliers, np.uint32)
            db.write_two_view_geometry(id0, id1, geom)
            kept += 1
            verified_total += len(inliers)
        if conf.verification == "geometric":
            kept = db.num_verified_image_pairs()
            verified_total = db.num_inlier_matches()
    finally:
        db.close()
    return {
        "num_pairs": len(seen),
        "num_verified_pairs": int(kept),
        "num_raw_matches": int(raw_total),
        "num_verified_matches": int(verified_total),
    }


def _known_pose(record: ImageRecord) -> Pose:
    """The pose of a reference image (:func:`triangulate` checks up front that every one has one)."""
    if record.pose is None:
        raise ValueError(f"triangulation needs reference poses; {record.name} has none")
    return record.pose


def _empty_reconstruction(records: Sequence[ImageRecord], index: DatabaseIndex):
    import pycolmap

    rec = pycolmap.Reconstruction()
    for cid, cam in index.cameras.items():
        rec.add_camera_with_trivial_rig(cam.to_pycolmap(camera_id=cid))
    for r in sorted(records, key=lambda r: r.name):
        image = pycolmap.Image(name=r.name, camera_id=index.camera_ids[r.name], image_id=index.image_ids[r.name])
        rec.add_image_with_trivial_frame(image, _known_pose(r).to_pycolmap())
    return rec


def _pipeline_options(conf: MappingConfig, seed: int):
    import pycolmap

    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = pycolmap_threads(conf.num_threads)  # -1: the thread policy's count, not every core
    opts.random_seed = int(seed)
    opts.triangulation.min_angle = conf.min_tri_angle
    opts.mapper.filter_min_tri_angle = conf.min_tri_angle
    opts.mapper.filter_max_reproj_error = conf.max_reproj_error
    opts.triangulation.complete_max_reproj_error = conf.max_reproj_error
    opts.triangulation.merge_max_reproj_error = conf.max_reproj_error
    opts.ba_refine_focal_length = conf.refine_intrinsics
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = conf.refine_intrinsics
    return opts


def triangulate(
    references: Sequence[ImageRecord],
    image_dir: str | Path,
    features: str | Path,
    matches: str | Path,
    pairs: str | Path,
    conf: MappingConfig,
    output: str | Path,
    seed: int = 0,
    overwrite: bool = False,
) -> Path:
    """Triangulate a reference model from known poses; returns ``<output>/model``."""
    import pycolmap

    output = Path(output)
    model_dir = output / MODEL_DIR
    missing = [r.name for r in references if r.pose is None]
    if missing:
        raise ValueError(f"triangulation needs reference poses; {len(missing)} have none (first: {missing[0]})")
    inputs = {"features": features, "matches": matches, "pairs": pairs}
    if claim_model_folder(output, "triangulation", references, image_dir, inputs, conf, seed, overwrite):
        logger.info("reference model %s exists (%s), skipping", model_dir, read_stats(output / STATS_FILE))
        return model_dir
    t0 = time.perf_counter()
    output.mkdir(parents=True, exist_ok=True)
    records = {r.name: r for r in references}
    pair_list = [p for p in read_pairs(pairs) if p[0] in records and p[1] in records]
    db_path = output / "database.db"
    index = write_database(db_path, references, features, matches, pair_list)
    verified_pairs = output / "pairs-db.txt"
    write_pairs(verified_pairs, pair_list)
    verification = _verify(db_path, index, records, pair_list, conf, verified_pairs)
    logger.info("verification (%s): %s", conf.verification, verification)
    pycolmap.set_random_seed(int(seed))
    rec = _empty_reconstruction(references, index)
    work = fresh_dir(output / ".triangulation.tmp")
    with capture_colmap_log(output / COLMAP_LOG):
        rec = pycolmap.triangulate_points(
            rec,
            str(db_path),
            str(image_dir),
            str(work),
            clear_points=True,
            options=_pipeline_options(conf, seed),
            refine_intrinsics=conf.refine_intrinsics,
        )
    publish_model(rec, output)
    shutil.rmtree(work)
    stats = {
        **model_stats(rec),
        **verification,
        "method": "triangulation",
        "seed": int(seed),
        "time_s": round(time.perf_counter() - t0, 3),
    }
    write_stats(output / STATS_FILE, stats)
    logger.info(
        "triangulated %d points, mean track length %.2f, mean reprojection error %.2f px",
        stats["num_points3D"],
        stats["mean_track_length"],
        stats["mean_reprojection_error"],
    )
    return model_dir
