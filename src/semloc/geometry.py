"""Poses, quaternions and cameras: one set of conventions for all of semloc.

* A pose ``Pose(R, t)`` maps world to camera: ``X_cam = R @ X_world + t`` (COLMAP's cam_from_world).
  The camera centre is ``C = -R.T @ t``.
* Quaternions in files are ``(qw, qx, qy, qz)`` (COLMAP / visuallocalization.net order);
  pycolmap's ``Rotation3d`` uses ``(qx, qy, qz, qw)`` — convert with :func:`wxyz_to_xyzw`.
* Camera frame: x right, y down, z forward. Pixel centres at integer coordinates in semloc;
  COLMAP/pycolmap put them at +0.5.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: offset from semloc pixel coordinates (centre of the top-left pixel at 0) to COLMAP's (0.5)
COLMAP_PIXEL_OFFSET = 0.5


def qvec_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) → 3×3 rotation matrix."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """3×3 rotation matrix → unit quaternion (w, x, y, z) with w >= 0."""
    R = np.asarray(R, np.float64)
    K = (
        np.array(
            [
                [R[0, 0] - R[1, 1] - R[2, 2], 0, 0, 0],
                [R[1, 0] + R[0, 1], R[1, 1] - R[0, 0] - R[2, 2], 0, 0],
                [R[2, 0] + R[0, 2], R[2, 1] + R[1, 2], R[2, 2] - R[0, 0] - R[1, 1], 0],
                [R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], R[0, 0] + R[1, 1] + R[2, 2]],
            ]
        )
        / 3.0
    )
    vals, vecs = np.linalg.eigh(K)
    x, y, z, w = vecs[:, np.argmax(vals)]
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, np.float64)
    return np.array([q[1], q[2], q[3], q[0]])


def xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, np.float64)
    return np.array([q[3], q[0], q[1], q[2]])


@dataclass
class Pose:
    """World → camera rigid transform."""

    R: np.ndarray
    t: np.ndarray

    def __post_init__(self) -> None:
        self.R = np.asarray(self.R, np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, np.float64).reshape(3)

    @classmethod
    def from_qt(cls, qvec_wxyz, tvec) -> Pose:
        return cls(qvec_to_rotmat(qvec_wxyz), tvec)

    @classmethod
    def from_matrix(cls, T: np.ndarray) -> Pose:
        T = np.asarray(T, np.float64)
        return cls(T[:3, :3], T[:3, 3])

    @classmethod
    def from_center(cls, R: np.ndarray, center: np.ndarray) -> Pose:
        """From world→camera rotation and camera centre in world coordinates."""
        R = np.asarray(R, np.float64)
        return cls(R, -R @ np.asarray(center, np.float64))

    @classmethod
    def identity(cls) -> Pose:
        return cls(np.eye(3), np.zeros(3))

    @property
    def qvec(self) -> np.ndarray:
        return rotmat_to_qvec(self.R)

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t

    def matrix(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T

    def inverse(self) -> Pose:
        return Pose(self.R.T, -self.R.T @ self.t)

    def __mul__(self, other: Pose) -> Pose:
        return Pose(self.R @ other.R, self.R @ other.t + self.t)

    def transform(self, X: np.ndarray) -> np.ndarray:
        return np.asarray(X, np.float64) @ self.R.T + self.t

    def to_pycolmap(self):
        import pycolmap

        return pycolmap.Rigid3d(pycolmap.Rotation3d(wxyz_to_xyzw(self.qvec)), self.t)

    @classmethod
    def from_pycolmap(cls, rigid) -> Pose:
        return cls(np.asarray(rigid.rotation.matrix()), np.asarray(rigid.translation))


def pose_error(estimate: Pose, truth: Pose) -> tuple[float, float]:
    """(camera-centre distance in metres, rotation angle in degrees) between two poses."""
    dt = float(np.linalg.norm(estimate.center - truth.center))
    cos = (np.trace(estimate.R @ truth.R.T) - 1) / 2
    dr = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return dt, dr


@dataclass
class Camera:
    """A camera in COLMAP terms: model name, image size and parameters (COLMAP param order)."""

    model: str
    width: int
    height: int
    params: np.ndarray

    def __post_init__(self) -> None:
        self.params = np.asarray(self.params, np.float64).reshape(-1)
        self.width, self.height = int(self.width), int(self.height)

    @classmethod
    def pinhole(cls, fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> Camera:
        return cls("PINHOLE", width, height, np.array([fx, fy, cx, cy]))

    def K(self) -> np.ndarray:
        """Intrinsic matrix for pinhole-like models (distortion ignored), semloc pixel convention."""
        m, p = self.model, self.params
        if m in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE"):
            f, cx, cy = p[0], p[1], p[2]
            fx = fy = f
        elif m in ("PINHOLE", "OPENCV", "FULL_OPENCV", "OPENCV_FISHEYE", "FOV", "THIN_PRISM_FISHEYE"):
            fx, fy, cx, cy = p[:4]
        else:
            raise ValueError(f"unsupported camera model {m}")
        # COLMAP principal points use pixel centres at +0.5; semloc at 0
        return np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1]])

    def to_pycolmap(self, camera_id: int = 1):
        import pycolmap

        return pycolmap.Camera(
            model=self.model, width=self.width, height=self.height, params=self.params.tolist(), camera_id=camera_id
        )


def project(camera: Camera, pose: Pose, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points (pinhole, no distortion) → (pixels N×2 semloc convention, depth N)."""
    Xc = pose.transform(X)
    uv = Xc @ camera.K().T
    depth = Xc[:, 2]
    return uv[:, :2] / np.where(np.abs(uv[:, 2:3]) < 1e-12, 1e-12, uv[:, 2:3]), depth
