"""Helpers shared by the dataset readers: camera lines, error type."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from semloc.errors import SemlocError
from semloc.geometry import Camera
from semloc.io.names import check_name

#: number of parameters of each COLMAP camera model
CAMERA_MODEL_PARAMS = {
    "SIMPLE_PINHOLE": 3,
    "PINHOLE": 4,
    "SIMPLE_RADIAL": 4,
    "RADIAL": 5,
    "OPENCV": 8,
    "OPENCV_FISHEYE": 8,
    "FULL_OPENCV": 12,
    "FOV": 5,
    "SIMPLE_RADIAL_FISHEYE": 4,
    "RADIAL_FISHEYE": 5,
    "THIN_PRISM_FISHEYE": 12,
}


class DatasetFormatError(SemlocError, ValueError):
    """A dataset file is missing or malformed; the message names the file (and line)."""


def finite_values(values: Iterable[float], where: str, what: str) -> np.ndarray:
    """``values`` as float64 if all finite, else :class:`DatasetFormatError` naming ``where`` (file:line) and ``what``."""
    arr = np.asarray(list(values), np.float64)
    if not np.all(np.isfinite(arr)):
        raise DatasetFormatError(f"{where}: {what}: non-finite value in {arr.tolist()}")
    return arr


def unit_quaternion(q: Iterable[float], where: str, what: str = "quaternion") -> np.ndarray:
    """A finite quaternion of (about) unit length, normalised; zero or far-from-unit ones are errors."""
    arr = finite_values(q, where, what)
    norm = float(np.linalg.norm(arr))
    if norm < 1e-8:
        raise DatasetFormatError(f"{where}: {what}: zero quaternion")
    if abs(norm - 1.0) > 1e-2:
        raise DatasetFormatError(f"{where}: {what}: {arr.tolist()} is not unit length (norm {norm:.6f})")
    return arr / norm


def parse_camera_fields(fields: list[str], where: str) -> Camera:
    """``MODEL width height params...`` (COLMAP order) → :class:`Camera`; ``where`` is ``file:line`` for errors."""
    if len(fields) < 4:
        raise DatasetFormatError(f"{where}: expected 'MODEL width height params...', got {' '.join(fields)!r}")
    model = fields[0].upper()
    if model not in CAMERA_MODEL_PARAMS:
        raise DatasetFormatError(
            f"{where}: unknown camera model {fields[0]!r}; known: {', '.join(CAMERA_MODEL_PARAMS)}"
        )
    try:
        width, height = int(fields[1]), int(fields[2])
        params = [float(p) for p in fields[3:]]
    except ValueError as err:
        raise DatasetFormatError(f"{where}: cannot parse camera numbers ({err})") from None
    if len(params) != CAMERA_MODEL_PARAMS[model]:
        raise DatasetFormatError(f"{where}: {model} takes {CAMERA_MODEL_PARAMS[model]} parameters, got {len(params)}")
    if width <= 0 or height <= 0:
        raise DatasetFormatError(f"{where}: camera size {width}x{height} must be positive")
    return Camera(model, width, height, finite_values(params, where, "camera parameters"))


def read_intrinsics_list(path: Path) -> dict[str, Camera]:
    """A list of ``name MODEL width height params...`` lines (Aachen query and database intrinsics)."""
    if not path.exists():
        raise DatasetFormatError(f"intrinsics file not found: {path}")
    cameras: dict[str, Camera] = {}
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        name = check_name(fields[0], f"{path}:{lineno}")
        cameras[name] = parse_camera_fields(fields[1:], f"{path}:{lineno}")
    return cameras


def first_existing(*paths: Path) -> Path | None:
    for p in paths:
        if p.exists():
            return p
    return None
