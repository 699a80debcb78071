"""Absolute pose from 2D–3D correspondences: pycolmap LO-RANSAC, and a weighted-sampling variant.

Both take points in COLMAP pixel convention (+0.5) and a pycolmap camera, and are seeded: the same
inputs and seed give the same pose, bit for bit.

The weighted variant draws minimal sets with probability proportional to a per-correspondence
weight (e.g. low for keypoints on dynamic objects), scores a hypothesis by the summed weight of its
inliers, runs a local optimisation (iterative PnP on the inliers) for every new best hypothesis,
and finishes with pycolmap's non-linear refinement on the inliers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from semloc.geometry import Pose
from semloc.localization.config import LocalizationConfig

#: correspondences in a minimal sample (AP3P uses the 4th to pick one of the P3P solutions)
SAMPLE_SIZE = 4


@dataclass
class PoseEstimate:
    pose: Pose
    inlier_mask: np.ndarray  # (N,) bool
    num_inliers: int
    #: the pycolmap camera the pose was refined with (its focal length / radial term estimated when
    #: the :class:`CameraFit` asked for it); None = the camera given, unchanged
    camera: object | None = None
    #: indices of the camera parameters estimated with the pose
    camera_params: tuple[int, ...] = ()


@dataclass(frozen=True)
class CameraFit:
    """What of the query camera is estimated with the pose.

    ``estimate_focal``: RANSAC samples the focal length too (pycolmap's focal-length solver; the
    camera's focal is only the start); ``refine_focal``: the non-linear refinement refines it;
    ``refine_radial``: one radial term is refined as well, once the pose has at least
    ``radial_min_inliers`` inliers (a second refinement on the inliers)."""

    estimate_focal: bool = False
    refine_focal: bool = False
    refine_radial: bool = False
    radial_min_inliers: int = 100

    @property
    def fixed(self) -> bool:
        return not (self.estimate_focal or self.refine_focal or self.refine_radial)


#: the focal length (index 0) and radial term (index 3) of a SIMPLE_RADIAL camera
_FOCAL, _RADIAL = 0, 3


def copy_camera(camera):
    """A fresh pycolmap camera with the same model, size and parameters (pycolmap refines in place)."""
    import pycolmap

    return pycolmap.Camera(
        model=camera.model,
        width=camera.width,
        height=camera.height,
        params=np.asarray(camera.params, np.float64).tolist(),
        camera_id=1,
    )


def _estimation_options(conf: LocalizationConfig, seed: int, estimate_focal: bool = False):
    import pycolmap

    opts = pycolmap.AbsolutePoseEstimationOptions()
    opts.estimate_focal_length = conf.refine_focal_length or estimate_focal
    opts.ransac.max_error = conf.ransac_max_error
    opts.ransac.min_inlier_ratio = conf.ransac_min_inlier_ratio
    opts.ransac.confidence = conf.ransac_confidence
    opts.ransac.min_num_trials = conf.ransac_min_trials
    opts.ransac.max_num_trials = conf.ransac_max_trials
    opts.ransac.random_seed = int(seed)
    opts.ransac.num_threads = conf.num_threads
    return opts


def _refinement_options(conf: LocalizationConfig, focal: bool = False, radial: bool = False):
    import pycolmap

    opts = pycolmap.AbsolutePoseRefinementOptions()
    opts.refine_focal_length = conf.refine_focal_length or focal
    opts.refine_extra_params = radial
    return opts


def _fit_camera(
    est: PoseEstimate, points2D: np.ndarray, points3D: np.ndarray, camera, conf: LocalizationConfig, fit: CameraFit
) -> PoseEstimate:
    """The radial term (and the focal length again) refined on the inliers, when asked and there are enough."""
    import pycolmap

    params: tuple[int, ...] = (_FOCAL,) if (fit.estimate_focal or fit.refine_focal or conf.refine_focal_length) else ()
    model = getattr(camera.model, "name", str(camera.model))  # pycolmap: a CameraModelId
    radial = fit.refine_radial and model == "SIMPLE_RADIAL" and est.num_inliers >= fit.radial_min_inliers
    if radial:
        ret = pycolmap.refine_absolute_pose(
            est.pose.to_pycolmap(),
            np.ascontiguousarray(points2D, np.float64),
            np.ascontiguousarray(points3D, np.float64),
            est.inlier_mask,
            camera,
            _refinement_options(conf, focal=bool(params), radial=True),
        )
        if ret is not None:
            est = PoseEstimate(Pose.from_pycolmap(ret["cam_from_world"]), est.inlier_mask, est.num_inliers)
            params = (*params, _RADIAL)
    est.camera, est.camera_params = camera, params
    return est


def estimate_pose(
    points2D: np.ndarray,
    points3D: np.ndarray,
    camera,
    conf: LocalizationConfig,
    seed: int,
    fit: CameraFit = CameraFit(),
) -> PoseEstimate | None:
    """pycolmap ``estimate_and_refine_absolute_pose`` (LO-RANSAC + refinement), seeded; the camera
    parameters ``fit`` names are estimated with the pose (on a copy: ``camera`` is not changed)."""
    import pycolmap

    if len(points2D) < SAMPLE_SIZE + int(fit.estimate_focal):
        return None
    cam = copy_camera(camera)
    ret = pycolmap.estimate_and_refine_absolute_pose(
        np.ascontiguousarray(points2D, np.float64),
        np.ascontiguousarray(points3D, np.float64),
        cam,
        _estimation_options(conf, seed, fit.estimate_focal),
        _refinement_options(conf, focal=fit.estimate_focal or fit.refine_focal),
    )
    if ret is None:
        return None
    mask = np.asarray(ret["inlier_mask"], bool).reshape(-1)
    est = PoseEstimate(Pose.from_pycolmap(ret["cam_from_world"]), mask, int(mask.sum()))
    return _fit_camera(est, points2D, points3D, cam, conf, fit)


def _residuals(R: np.ndarray, t: np.ndarray, rays: np.ndarray, points3D: np.ndarray) -> np.ndarray:
    """Reprojection error in normalised image units; points behind the camera get +inf."""
    Xc = points3D @ R.T + t
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(Xc[:, :2] / z[:, None] - rays, axis=1)
    return np.where(z > 1e-9, err, np.inf)


def _pnp(
    rays: np.ndarray, points3D: np.ndarray, flags: int, guess: tuple[np.ndarray, np.ndarray] | None = None
) -> tuple[np.ndarray, np.ndarray] | None:
    """OpenCV PnP with identity intrinsics on normalised coordinates → (R, t) or None."""
    K = np.eye(3)
    obj = np.ascontiguousarray(points3D, np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(rays, np.float64).reshape(-1, 1, 2)
    try:
        if guess is not None:
            rvec0 = cv2.Rodrigues(guess[0])[0]
            ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, rvec0.copy(), guess[1].reshape(3, 1).copy(), True, flags)
        else:
            ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, flags=flags)
    except cv2.error:
        return None
    if not ok or not np.all(np.isfinite(rvec)) or not np.all(np.isfinite(tvec)):
        return None
    return cv2.Rodrigues(rvec)[0], tvec.reshape(3)


def _num_trials(inlier_prob: float, confidence: float, lo: int, hi: int) -> int:
    """Trials for ``confidence`` that one sample is all-inlier, given the per-draw inlier probability."""
    p = inlier_prob**SAMPLE_SIZE
    if p <= 0:
        return hi
    if p >= 1:
        return lo
    # log1p: for p below ~1e-16 (one inlier of little weight among thousands) log(1 - p) is 0.0
    trials = math.log(1 - confidence) / math.log1p(-p)
    if not math.isfinite(trials) or trials >= hi:
        return hi
    return int(max(lo, math.ceil(trials)))


def weighted_ransac(
    points2D: np.ndarray,
    points3D: np.ndarray,
    weights: np.ndarray,
    camera,
    conf: LocalizationConfig,
    seed: int,
    lo_iterations: int = 3,
    fit: CameraFit = CameraFit(),
) -> PoseEstimate | None:
    """RANSAC whose minimal samples are drawn with probability ∝ ``weights`` (seeded); the samples
    use the camera as given, the final refinement refines the focal length when ``fit`` estimates
    or refines it (and the radial term as :func:`estimate_pose` does)."""
    import pycolmap

    n = len(points2D)
    weights = np.clip(np.asarray(weights, np.float64).reshape(-1), 0.0, None)
    if n != len(points3D) or n != len(weights):
        raise ValueError(f"weighted_ransac: {n} 2D points, {len(points3D)} 3D points, {len(weights)} weights")
    if int((weights > 0).sum()) < SAMPLE_SIZE:
        return None
    prob = weights / weights.sum()
    rays = camera.cam_from_img(np.ascontiguousarray(points2D, np.float64))
    thresh = conf.ransac_max_error / camera.mean_focal_length()
    rng = np.random.default_rng(seed)
    best_score = -1.0
    best_mask: np.ndarray | None = None
    best_Rt: tuple[np.ndarray, np.ndarray] | None = None
    trials = conf.ransac_max_trials
    k = 0
    while k < trials:
        k += 1
        sample = rng.choice(n, SAMPLE_SIZE, replace=False, p=prob)
        Rt = _pnp(rays[sample], points3D[sample], cv2.SOLVEPNP_AP3P)
        if Rt is None:
            continue
        mask = _residuals(*Rt, rays, points3D) <= thresh
        score = float(weights[mask].sum())
        if score <= best_score:
            continue
        for _ in range(lo_iterations):  # local optimisation on the inliers
            if mask.sum() < 6:
                break
            refined = _pnp(rays[mask], points3D[mask], cv2.SOLVEPNP_ITERATIVE, guess=Rt)
            if refined is None:
                break
            new_mask = _residuals(*refined, rays, points3D) <= thresh
            new_score = float(weights[new_mask].sum())
            if new_score < score:
                break
            Rt, mask, score = refined, new_mask, new_score
        best_score, best_mask, best_Rt = score, mask, Rt
        trials = _num_trials(
            float(prob[mask].sum()), conf.ransac_confidence, conf.ransac_min_trials, conf.ransac_max_trials
        )
    if best_mask is None or best_Rt is None or best_mask.sum() < SAMPLE_SIZE:
        return None
    pose = Pose(*best_Rt)
    cam = copy_camera(camera)
    ret = pycolmap.refine_absolute_pose(
        pose.to_pycolmap(),
        np.ascontiguousarray(points2D, np.float64),
        np.ascontiguousarray(points3D, np.float64),
        best_mask,
        cam,
        _refinement_options(conf, focal=fit.estimate_focal or fit.refine_focal),
    )
    if ret is not None:  # least squares on the inliers beats the best sample, even if a border inlier drops
        pose = Pose.from_pycolmap(ret["cam_from_world"])
        rays = cam.cam_from_img(np.ascontiguousarray(points2D, np.float64))
        best_mask = _residuals(pose.R, pose.t, rays, points3D) <= conf.ransac_max_error / cam.mean_focal_length()
    est = PoseEstimate(pose, best_mask, int(best_mask.sum()))
    return _fit_camera(est, points2D, points3D, cam, conf, fit)
