"""Aachen Day-Night (v1.0 and v1.1) in the layout of the visuallocalization.net download.

::

    ROOT/
      images/images_upright/{db,query,sequences}/...   (or ROOT/images_upright/)
      3D-models/aachen_cvpr2018_db.nvm                  v1.0 reference model (NVM_V3)
      3D-models/database_intrinsics.txt                 v1.0: 'name MODEL w h params...' per db image
      3D-models/aachen_v_1_1/{cameras,images,points3D}.{bin,txt}   v1.1 reference model (COLMAP)
      queries/day_time_queries_with_intrinsics.txt      'name MODEL w h params...' per query
      queries/night_time_queries_with_intrinsics.txt

NVM_V3 (v1.0): a header line, the number of cameras, one line per camera
``name focal qw qx qy qz cx cy cz radial 0`` (quaternion = world → camera rotation, ``c`` = camera
*centre*), the number of points, one line per point ``x y z r g b n (image_index feature_index u v)×n``
with ``(u, v)`` measured from the image centre. Query poses are secret (pose None); the condition of
a query is the prefix of its list file (``day`` / ``night``). Results are submitted by basename.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from semloc.datasets.base import DATASETS, DatasetReader, ImageRecord, LocalizationDataset
from semloc.datasets.common import (
    DatasetFormatError,
    finite_values,
    first_existing,
    read_intrinsics_list,
    unit_quaternion,
)
from semloc.geometry import Camera, Pose, qvec_to_rotmat
from semloc.io.names import check_name

logger = logging.getLogger(__name__)

NVM_V10 = "3D-models/aachen_cvpr2018_db.nvm"
INTRINSICS_V10 = "3D-models/database_intrinsics.txt"
MODEL_V11 = "3D-models/aachen_v_1_1"
QUERY_LISTS = "queries/*_time_queries_with_intrinsics.txt"


@dataclass
class NvmCamera:
    name: str
    focal: float
    pose: Pose  # world → camera
    radial: float


@dataclass
class NvmModel:
    """The first model of an NVM_V3 file. Points are only read when asked for."""

    cameras: list[NvmCamera]
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # P×3
    colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))  # P×3
    #: per point, an M×4 array (image index, feature index, u, v) — u, v relative to the image centre
    observations: list[np.ndarray] = field(default_factory=list)


def _nvm_lines(path: Path):
    for lineno, raw in enumerate(path.open(), 1):
        line = raw.strip()
        if line:
            yield lineno, line.split()


def read_nvm(path: str | Path, read_points: bool = False) -> NvmModel:
    """Read an NVM_V3 file (see the module docstring); errors name the file and line."""
    path = Path(path)
    if not path.exists():
        raise DatasetFormatError(f"NVM file not found: {path}")
    lines = _nvm_lines(path)
    try:
        lineno, fields = next(lines)
        if not fields[0].startswith("NVM_V3"):
            raise DatasetFormatError(f"{path}:{lineno}: expected an 'NVM_V3' header, got {fields[0]!r}")
        lineno, fields = next(lines)
        num_cameras = _int(fields[0], path, lineno, "camera count")
        cameras = []
        for _ in range(num_cameras):
            lineno, fields = next(lines)
            cameras.append(_nvm_camera(fields, path, lineno))
        if not read_points:
            return NvmModel(cameras)
        lineno, fields = next(lines)
        num_points = _int(fields[0], path, lineno, "point count")
    except StopIteration:
        raise DatasetFormatError(f"{path}: file ends early (truncated NVM)") from None
    xyz, rgb, obs = np.zeros((num_points, 3)), np.zeros((num_points, 3), np.uint8), []
    for i in range(num_points):
        try:
            lineno, fields = next(lines)
        except StopIteration:
            raise DatasetFormatError(f"{path}: file ends after {i} of {num_points} points") from None
        try:
            values = [float(v) for v in fields]
        except ValueError as err:
            raise DatasetFormatError(f"{path}:{lineno}: cannot parse point ({err})") from None
        n = int(values[6]) if len(values) >= 7 else -1
        if n < 0 or len(values) != 7 + 4 * n:
            raise DatasetFormatError(f"{path}:{lineno}: point line needs 'x y z r g b n' + 4 values per measurement")
        xyz[i], rgb[i] = finite_values(values[:3], f"{path}:{lineno}", "point xyz"), values[3:6]
        m = np.array(values[7:], np.float64).reshape(n, 4)
        if n and (m[:, 0].max() >= num_cameras or m[:, 0].min() < 0):
            raise DatasetFormatError(f"{path}:{lineno}: measurement refers to a camera index out of range")
        obs.append(m)
    return NvmModel(cameras, xyz, rgb, obs)


def _int(text: str, path: Path, lineno: int, what: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise DatasetFormatError(f"{path}:{lineno}: expected the {what}, got {text!r}") from None


def _nvm_camera(fields: list[str], path: Path, lineno: int) -> NvmCamera:
    if len(fields) < 10:
        raise DatasetFormatError(f"{path}:{lineno}: camera line needs 'name f qw qx qy qz cx cy cz radial 0'")
    try:
        f, *rest = (float(v) for v in fields[1:10])
    except ValueError as err:
        raise DatasetFormatError(f"{path}:{lineno}: cannot parse camera ({err})") from None
    where = f"{path}:{lineno}"
    name = check_name(fields[0], where)
    finite_values([f, *rest[:8]], where, f"camera {name}: f qw qx qy qz cx cy cz radial")
    q, c, radial = unit_quaternion(rest[:4], where, f"camera {name}: quaternion"), np.array(rest[4:7]), rest[7]
    R = qvec_to_rotmat(q)
    return NvmCamera(name, f, Pose.from_center(R, c), radial)


def detect_version(root: Path) -> str:
    if (root / MODEL_V11).is_dir():
        return "1.1"
    if (root / NVM_V10).exists():
        return "1.0"
    raise DatasetFormatError(f"{root}: no Aachen reference model ({MODEL_V11}/ or {NVM_V10})")


def _sequence(name: str) -> str:
    parent = PurePosixPath(name).parent
    return str(parent) if str(parent) != "." else ""


def _references_v10(root: Path) -> list[ImageRecord]:
    nvm = read_nvm(root / NVM_V10)
    intrinsics = read_intrinsics_list(root / INTRINSICS_V10)
    refs = []
    for cam in nvm.cameras:
        if cam.name not in intrinsics:
            raise DatasetFormatError(f"{root / INTRINSICS_V10}: no intrinsics for reference image {cam.name}")
        refs.append(ImageRecord(cam.name, intrinsics[cam.name], cam.pose, _sequence(cam.name), "reference"))
    return refs


def _references_v11(root: Path) -> list[ImageRecord]:
    import pycolmap

    path = root / MODEL_V11
    try:
        rec = pycolmap.Reconstruction(str(path))
    except Exception as err:
        raise DatasetFormatError(f"{path}: cannot read the COLMAP model ({err})") from err
    refs = []
    for img in sorted(rec.images.values(), key=lambda im: im.name):
        cam = rec.cameras[img.camera_id]
        camera = Camera(cam.model.name, cam.width, cam.height, np.asarray(cam.params))
        pose = Pose.from_pycolmap(img.cam_from_world()) if img.has_pose else None
        if pose is not None:
            finite_values([*pose.R.ravel(), *pose.t], f"{path} (image {img.name})", "pose")
        finite_values(camera.params, f"{path} (camera {img.camera_id})", "camera parameters")
        refs.append(ImageRecord(img.name, camera, pose, _sequence(img.name), "reference"))
    return refs


def read_query_lists(root: Path) -> list[ImageRecord]:
    """Queries of every ``queries/<condition>_time_queries_with_intrinsics.txt`` (pose None)."""
    files = sorted(root.glob(QUERY_LISTS))
    if not files:
        raise DatasetFormatError(f"{root}: no query lists {QUERY_LISTS}")
    queries: list[ImageRecord] = []
    seen: dict[str, Path] = {}
    for path in files:
        condition = path.name.split("_time_queries")[0]
        for name, camera in read_intrinsics_list(path).items():
            if name in seen:
                raise DatasetFormatError(f"{path}: query {name} is also listed in {seen[name]}")
            seen[name] = path
            queries.append(ImageRecord(name, camera, None, _sequence(name), condition))
    return queries


def load_aachen(root: str | Path, version: str = "auto") -> LocalizationDataset:
    """Aachen Day-Night v1.0 (NVM) or v1.1 (COLMAP model) → :class:`LocalizationDataset`."""
    root = Path(root)
    version = detect_version(root) if version == "auto" else version
    if version not in ("1.0", "1.1"):
        raise ValueError(f"unknown Aachen version {version!r}; use 1.0 or 1.1")
    refs = _references_v10(root) if version == "1.0" else _references_v11(root)
    queries = read_query_lists(root)
    image_dir = first_existing(root / "images" / "images_upright", root / "images_upright")
    if image_dir is None:
        image_dir = root / "images" / "images_upright"
        logger.warning("%s: image folder not found (expected images/images_upright/); reading poses only", root)
    logger.info("Aachen v%s: %d references, %d queries", version, len(refs), len(queries))
    return LocalizationDataset(
        name=f"aachen_v{version}",
        root=root,
        image_dir=image_dir,
        references=refs,
        queries=queries,
        meta={
            "kind": "aachen",
            "version": version,
            "reference_model": str(root / (NVM_V10 if version == "1.0" else MODEL_V11)),
            "submission_name_style": "basename",
            "evaluation": "aachen",
            "num_loc": 50,
        },
    )


def is_aachen(root: Path) -> bool:
    return (root / MODEL_V11).is_dir() or (root / NVM_V10).exists()


@DATASETS.register("aachen")
class AachenReader(DatasetReader):
    """3D-models/aachen_v_1_1/ or 3D-models/aachen_cvpr2018_db.nvm (Aachen Day-Night)"""

    kind = "aachen"
    default_preset = "aachen"
    detect_order = 20

    @classmethod
    def detect(cls, root: Path) -> bool:
        return is_aachen(root)

    def load(self, root: Path, **options: Any) -> LocalizationDataset:
        return load_aachen(root, **options)
