"""A user's COLMAP model (binary or text, as written by COLMAP, pycolmap or hloc) plus its image folder.

The model gives every registered image's pose (world → camera) and camera; its 3D points are *not*
used (semloc re-triangulates with its own features). Every image of the model becomes a reference;
there are no queries. Text models are checked line by line (non-finite numbers, zero quaternions),
binary ones image by image; a model image missing from the folder, or whose size differs from its
camera, is an error naming the file.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from semloc.datasets.base import DATASETS, DatasetReader, ImageRecord, LocalizationDataset
from semloc.datasets.common import DatasetFormatError
from semloc.geometry import Camera, Pose, xyzw_to_wxyz
from semloc.io.images import ImageReadError, image_size

logger = logging.getLogger(__name__)

MODEL_FILES = ("cameras", "images")


def model_format(model: Path) -> str:
    """``bin`` or ``txt``: which COLMAP model files ``model`` holds (binary preferred, as COLMAP does)."""
    if not model.is_dir():
        raise DatasetFormatError(f"COLMAP model folder not found: {model}")
    for ext in ("bin", "txt"):
        if all((model / f"{name}.{ext}").exists() for name in MODEL_FILES):
            return ext
    raise DatasetFormatError(
        f"{model}: no COLMAP model here (needs cameras.bin + images.bin or cameras.txt + images.txt)"
    )


def check_text_model(model: Path) -> None:
    """Line-level checks of a text model's cameras.txt and images.txt (pycolmap accepts NaN silently)."""
    for lineno, raw in enumerate((model / "cameras.txt").read_text().splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        where = f"{model / 'cameras.txt'}:{lineno}"
        if len(fields) < 5:
            raise DatasetFormatError(f"{where}: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...', got {line!r}")
        try:
            nums = [float(v) for v in fields[2:]]
        except ValueError:
            raise DatasetFormatError(f"{where}: cannot parse the camera numbers in {line!r}") from None
        if not all(math.isfinite(v) for v in nums) or nums[0] <= 0 or nums[1] <= 0:
            raise DatasetFormatError(f"{where}: non-finite or non-positive camera values in {line!r}")
    data_lines = [
        (n, raw.strip())
        for n, raw in enumerate((model / "images.txt").read_text().splitlines(), 1)
        if not raw.strip().startswith("#")
    ]
    # two lines per image: the pose line, then the (possibly empty) 2D points line
    expect_pose = True
    for lineno, line in data_lines:
        if not expect_pose:
            expect_pose = True
            continue
        if not line:
            continue
        expect_pose = False
        where = f"{model / 'images.txt'}:{lineno}"
        fields = line.split()
        if len(fields) < 10:
            raise DatasetFormatError(
                f"{where}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME', got {len(fields)} fields"
            )
        try:
            values = np.array([float(v) for v in fields[1:8]])
        except ValueError:
            raise DatasetFormatError(f"{where}: cannot parse the pose numbers {fields[1:8]}") from None
        if not np.all(np.isfinite(values)):
            raise DatasetFormatError(f"{where}: non-finite value in pose {fields[1:8]}")
        if np.linalg.norm(values[:4]) < 1e-8:
            raise DatasetFormatError(f"{where}: zero quaternion")


def camera_from_pycolmap(cam) -> Camera:
    return Camera(cam.model.name, cam.width, cam.height, np.asarray(cam.params, np.float64))


def read_colmap_model(model: str | Path) -> tuple[dict[str, Camera], dict[str, Pose]]:
    """({image name: camera}, {image name: world → camera pose}) of every registered image of a model."""
    import pycolmap

    model = Path(model)
    fmt = model_format(model)
    if fmt == "txt":
        check_text_model(model)
    try:
        rec = pycolmap.Reconstruction(str(model))
    except (RuntimeError, ValueError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise DatasetFormatError(f"{model}: pycolmap cannot read the model: {first}") from None
    cameras: dict[str, Camera] = {}
    poses: dict[str, Pose] = {}
    for image in sorted(rec.images.values(), key=lambda im: im.name):
        if not image.has_pose:
            continue
        rigid = image.cam_from_world()
        q = xyzw_to_wxyz(np.asarray(rigid.rotation.quat, np.float64))
        t = np.asarray(rigid.translation, np.float64)
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))) or np.linalg.norm(q) < 1e-8:
            raise DatasetFormatError(f"{model / ('images.' + fmt)}: image {image.name!r} has a non-finite pose")
        # text models print quaternions to ~6 digits: normalise (pycolmap keeps |q| != 1, a non-orthonormal R)
        pose = Pose.from_qt(q / np.linalg.norm(q), t)
        cameras[image.name] = camera_from_pycolmap(rec.cameras[image.camera_id])
        poses[image.name] = pose
    if not poses:
        raise DatasetFormatError(f"{model}: the model has no registered images")
    return cameras, poses


def load_colmap(images: str | Path, model: str | Path, name: str = "") -> LocalizationDataset:
    """Every registered image of the COLMAP ``model`` as a reference (pose and camera from the model)."""
    images, model = Path(images), Path(model)
    if not images.is_dir():
        raise DatasetFormatError(f"image folder not found: {images}")
    cameras, poses = read_colmap_model(model)
    images_file = model / f"images.{model_format(model)}"
    records = []
    for img_name in sorted(poses):
        path = images / img_name
        if not path.is_file():
            raise DatasetFormatError(f"{images_file}: image {img_name!r} is not in the image folder {images}")
        cam = cameras[img_name]
        try:
            size = image_size(path)
        except ImageReadError as err:
            raise DatasetFormatError(str(err)) from None
        if size != (cam.width, cam.height):
            raise DatasetFormatError(
                f"{images_file}: image {img_name!r} is {size[0]}x{size[1]} (EXIF orientation applied) but its "
                f"camera in the model is {cam.width}x{cam.height}"
            )
        records.append(ImageRecord(img_name, cam, poses[img_name]))
    logger.info("COLMAP model %s: %d images with poses", model, len(records))
    return LocalizationDataset(
        name=name or images.name,
        root=model,
        image_dir=images,
        references=records,
        queries=[],
        meta={
            "kind": "colmap",
            "model": str(model),
            "camera_sources": {r.name: "colmap" for r in records},
        },
    )


#: where a dataset folder keeps its COLMAP model, in the order they are looked for
MODEL_FOLDERS = ("sparse/0", "sparse", "model")


def _model_in(root: Path) -> Path | None:
    for sub in MODEL_FOLDERS:
        if any((root / sub / f"cameras.{ext}").is_file() for ext in ("bin", "txt")):
            return root / sub
    return None


@DATASETS.register("colmap")
class ColmapReader(DatasetReader):
    """images/ and a COLMAP model in sparse/0/, sparse/ or model/ (every registered image a reference)"""

    kind = "colmap"
    default_preset = "default"
    detect_order = 40

    @classmethod
    def detect(cls, root: Path) -> bool:
        return (root / "images").is_dir() and _model_in(root) is not None

    def load(self, root: Path, **options: Any) -> LocalizationDataset:
        model = options.pop("model", None) or _model_in(root)
        if model is None:
            raise DatasetFormatError(f"{root}: no COLMAP model in {', '.join(MODEL_FOLDERS)}")
        return load_colmap(options.pop("images", root / "images"), model, **options)
