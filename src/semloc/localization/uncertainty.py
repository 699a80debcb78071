"""How well a pose is determined: its covariance from the reprojection residuals of its inliers.

The covariance is this module's own first-order estimate, ``σ² (JᵀJ)⁻¹``: ``J`` is the Jacobian
of the inliers' reprojection residuals (pixels) at the solution, by central differences, with
respect to the rotation (a small rotation of the camera frame, radians), the camera centre (world
coordinates, map units) and — when they were estimated with the pose — the camera's focal length
and radial term, which are marginalised out (their uncertainty widens the pose's). ``σ²`` is the
residual variance, ``|r|² / (2N − P)``. pycolmap can return a covariance too, but of its own
parametrisation (world → camera translation) and for unit pixel noise; this one is of the camera
centre and scaled by the residuals actually observed.

Reported (every record): ``position_uncertainty`` — the standard deviation of the camera centre
along its worst-determined axis (sqrt of the largest eigenvalue of the 3×3 centre covariance, map
units); ``rotation_uncertainty_deg`` — the same for the rotation, in degrees; and
``position_uncertainty_ratio`` — ``position_uncertainty`` over the median depth of the inliers, the
scale-free number the success rule uses (map units differ from map to map).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from semloc.geometry import Pose

#: central-difference steps: rotation (rad), centre (fraction of the median depth), camera params
_ROT_STEP = 1e-6
_CENTRE_STEP = 1e-6
_PARAM_STEP = 1e-6


@dataclass(frozen=True)
class PoseUncertainty:
    position: float  # map units, 1 σ along the worst axis
    rotation_deg: float  # degrees, 1 σ along the worst axis
    position_ratio: float  # position / median inlier depth
    sigma_px: float  # residual standard deviation (pixels)
    covariance: np.ndarray  # (6, 6): rotation (rad, camera frame), centre (map units)

    @classmethod
    def unknown(cls) -> PoseUncertainty:
        inf = math.inf
        return cls(inf, inf, inf, inf, np.full((6, 6), np.inf))


def _rodrigues(w: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(w))
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if theta < 1e-12:
        return np.eye(3) + K
    K = K / theta
    return np.eye(3) + math.sin(theta) * K + (1 - math.cos(theta)) * (K @ K)


def pose_uncertainty(
    pose: Pose,
    camera,
    points2D: np.ndarray,
    points3D: np.ndarray,
    camera_params: tuple[int, ...] = (),
) -> PoseUncertainty:
    """Covariance of ``pose`` (world → camera) from its inlier correspondences (``points2D`` in
    COLMAP pixels, ``points3D`` world); ``camera`` a pycolmap camera; ``camera_params`` indexes the
    camera parameters estimated with the pose (marginalised). Unknown (inf) when under-determined."""
    import pycolmap

    x = np.asarray(points2D, np.float64).reshape(-1, 2)
    X = np.asarray(points3D, np.float64).reshape(-1, 3)
    n, p = len(x), 6 + len(camera_params)
    if 2 * n <= p:
        return PoseUncertainty.unknown()
    R0, c0 = pose.R, pose.center
    depth = (X - c0) @ R0[2]
    scale = float(np.median(np.abs(depth))) or 1.0
    params0 = np.asarray(camera.params, np.float64).copy()
    cam = pycolmap.Camera(
        model=camera.model, width=camera.width, height=camera.height, params=params0.tolist(), camera_id=1
    )

    def residuals(theta: np.ndarray) -> np.ndarray:
        R = _rodrigues(theta[:3]) @ R0
        c = c0 + theta[3:6] * scale
        params = params0.copy()
        for j, idx in enumerate(camera_params):
            params[idx] += theta[6 + j] * max(abs(params0[idx]), 1.0)
        cam.params = params.tolist()
        Xc = (X - c) @ R.T
        proj = np.asarray(cam.img_from_cam(Xc), np.float64)
        return (proj - x).reshape(-1)

    theta0 = np.zeros(p)
    r0 = residuals(theta0)
    if not np.all(np.isfinite(r0)):
        return PoseUncertainty.unknown()
    steps = np.array([_ROT_STEP] * 3 + [_CENTRE_STEP] * 3 + [_PARAM_STEP] * len(camera_params))
    J = np.empty((2 * n, p))
    for j in range(p):
        d = np.zeros(p)
        d[j] = steps[j]
        J[:, j] = (residuals(theta0 + d) - residuals(theta0 - d)) / (2 * steps[j])
    cam.params = params0.tolist()
    sigma2 = float(r0 @ r0) / (2 * n - p)
    JtJ = J.T @ J
    if not np.all(np.isfinite(JtJ)) or np.linalg.cond(JtJ) > 1e14:
        return PoseUncertainty.unknown()
    cov = np.linalg.inv(JtJ) * sigma2
    # back to the units reported: the centre step was in units of the median depth
    S = np.diag([1.0] * 3 + [scale] * 3 + [max(abs(params0[i]), 1.0) for i in camera_params])
    cov = S @ cov @ S
    cov6 = cov[:6, :6]
    rot = math.degrees(math.sqrt(max(float(np.linalg.eigvalsh(cov6[:3, :3]).max()), 0.0)))
    pos = math.sqrt(max(float(np.linalg.eigvalsh(cov6[3:, 3:]).max()), 0.0))
    return PoseUncertainty(pos, rot, pos / scale, math.sqrt(sigma2), cov6)
