"""A folder of photos with poses from a file, intrinsics from a cameras file, EXIF or a default field of view.

Poses (world → camera, quaternion w first) — :func:`read_pose_file`:

* the visuallocalization.net / ``poses.txt`` format semloc writes: ``name qw qx qy qz tx ty tz``;
* CSV ``name,qw,qx,qy,qz,tx,ty,tz`` (an optional header line with these names).

Intrinsics, per image, first that applies — :func:`read_cameras_file` and :mod:`semloc.io.exif`:

1. ``cameras``: a COLMAP ``cameras.txt`` or model folder (one camera: every image; several: the one
   whose size matches the image), or a list ``name MODEL WIDTH HEIGHT PARAMS...`` per image;
2. EXIF: 35 mm-equivalent focal length, else focal length + focal-plane resolution (the rule is in
   :mod:`semloc.io.exif`);
3. a default field of view (focal = 1.2 × the longest side), with a warning naming the image.

Without a poses file every image is returned without a pose (for structure-from-motion).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from semloc.datasets.base import DATASETS, DatasetReader, ImageRecord, LocalizationDataset
from semloc.datasets.common import DatasetFormatError, parse_camera_fields, read_intrinsics_list
from semloc.geometry import Camera, Pose
from semloc.io.exif import default_camera, exif_camera, read_exif
from semloc.io.images import ImageReadError, image_size, list_images
from semloc.io.poses import PoseFileError, line_of, read_csv_poses, read_submission

logger = logging.getLogger(__name__)


def read_pose_file(path: str | Path) -> dict[str, Pose]:
    """Poses from a ``name qw qx qy qz tx ty tz`` file or a CSV ``name,qw,...,tz`` (by its first entry)."""
    path = Path(path)
    if not path.is_file():
        raise PoseFileError(f"pose file not found: {path}")
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if line and not line.startswith("#"):
            return read_csv_poses(path) if "," in line else read_submission(path)
    raise PoseFileError(f"{path}: no pose entries")


def _colmap_cameras(path: Path) -> list[Camera]:
    """Cameras of a COLMAP cameras.txt or of a model folder (text or binary)."""
    if path.is_dir():
        import pycolmap

        from semloc.datasets.colmap import camera_from_pycolmap, model_format

        model_format(path)
        try:
            rec = pycolmap.Reconstruction(str(path))
        except (RuntimeError, ValueError) as err:
            raise DatasetFormatError(f"{path}: pycolmap cannot read the model: {err}") from None
        return [camera_from_pycolmap(c) for _, c in sorted(rec.cameras.items())]
    cams = []
    for lineno, raw in enumerate(path.read_text().splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        cam = parse_camera_fields(fields[1:], f"{path}:{lineno}")
        if not all(map(lambda v: v == v and abs(v) != float("inf"), cam.params)):
            raise DatasetFormatError(f"{path}:{lineno}: non-finite camera parameter")
        cams.append(cam)
    if not cams:
        raise DatasetFormatError(f"{path}: no cameras")
    return cams


def read_cameras_file(path: str | Path) -> dict[str, Camera] | list[Camera]:
    """A per-image list ``name MODEL W H params`` → {name: camera}; a COLMAP cameras file/model → [cameras]."""
    path = Path(path)
    if not path.exists():
        raise DatasetFormatError(f"cameras file not found: {path}")
    if path.suffix == ".bin":
        raise DatasetFormatError(f"{path}: pass the COLMAP model folder holding cameras.bin, not the file")
    if path.is_dir():
        return _colmap_cameras(path)
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if line and not line.startswith("#"):
            return _colmap_cameras(path) if line.split()[0].isdigit() else read_intrinsics_list(path)
    raise DatasetFormatError(f"{path}: no cameras")


def _pick_camera(cams: dict[str, Camera] | list[Camera], name: str, size: tuple[int, int], where: Path) -> Camera:
    if isinstance(cams, dict):
        if name not in cams:
            raise DatasetFormatError(f"{where}: no camera for image {name!r}")
        cam = cams[name]
    elif len(cams) == 1:
        cam = cams[0]
    else:
        fits = [c for c in cams if (c.width, c.height) == size]
        if len(fits) != 1:
            raise DatasetFormatError(
                f"{where}: {len(cams)} cameras and {len(fits)} of them are {size[0]}x{size[1]} like {name!r}; "
                "use a per-image list 'name MODEL WIDTH HEIGHT PARAMS...'"
            )
        cam = fits[0]
    if (cam.width, cam.height) != size:
        raise DatasetFormatError(
            f"{where}: the camera for {name!r} is {cam.width}x{cam.height} but the image is {size[0]}x{size[1]} "
            "(EXIF orientation applied)"
        )
    return cam


def photo_camera(path: Path, size: tuple[int, int] | None = None) -> tuple[Camera, str]:
    """(camera, source) of a photo without given intrinsics: ``exif`` or ``default-fov`` (warned)."""
    w, h = size or image_size(path)
    found = exif_camera(read_exif(path), w, h)
    if found is not None:
        return found[0], "exif"
    logger.warning(
        "%s: no focal length in EXIF; assuming the default field of view (focal = 1.2 x %d px)", path, max(w, h)
    )
    return default_camera(w, h), "default-fov"


def load_images(
    images: str | Path, poses: str | Path | None = None, cameras: str | Path | None = None, name: str = ""
) -> LocalizationDataset:
    """The photos of ``images`` as references: with the poses of ``poses`` (only the images listed
    there), or every photo of the folder without poses when ``poses`` is None."""
    images = Path(images)
    if not images.is_dir():
        raise DatasetFormatError(f"image folder not found: {images}")
    folder = list_images(images)
    if poses is not None:
        pose_map = read_pose_file(poses)
        on_disk = set(folder)
        for img_name in pose_map:
            if img_name not in on_disk:
                raise DatasetFormatError(
                    f"{poses}:{line_of(poses, img_name)}: image {img_name!r} is not in the image folder {images}"
                )
        unposed = sorted(on_disk - set(pose_map))
        if unposed:
            logger.warning(
                "%d photos in %s have no pose in %s and are left out (first: %s)",
                len(unposed),
                images,
                poses,
                unposed[0],
            )
        names = sorted(pose_map)
    else:
        pose_map = {}
        names = folder
    if not names:
        raise DatasetFormatError(f"{images}: no photos" + (f" with a pose in {poses}" if poses else ""))
    cams = read_cameras_file(cameras) if cameras is not None else None
    records, sources = [], {}
    for img_name in names:
        path = images / img_name
        try:
            size = image_size(path)
        except ImageReadError as err:
            raise DatasetFormatError(str(err)) from None
        if cams is not None and cameras is not None:  # ``cams`` is read from ``cameras``
            cam, source = _pick_camera(cams, img_name, size, Path(cameras)), "given"
        else:
            cam, source = photo_camera(path, size)
        records.append(ImageRecord(img_name, cam, pose_map.get(img_name), camera_source=source))
        sources[img_name] = source
    return LocalizationDataset(
        name=name or images.name,
        root=images,
        image_dir=images,
        references=records,
        queries=[],
        meta={
            "kind": "images",
            "poses": str(poses) if poses is not None else None,
            "cameras": str(cameras) if cameras is not None else None,
            "camera_sources": sources,
        },
    )


@DATASETS.register("images")
class ImagesReader(DatasetReader):
    """images/ and poses.txt or poses.csv (optional cameras.txt): a folder of photos with poses"""

    kind = "images"
    default_preset = "default"
    detect_order = 50

    @classmethod
    def detect(cls, root: Path) -> bool:
        return (root / "images").is_dir() and any((root / f).is_file() for f in ("poses.txt", "poses.csv"))

    def load(self, root: Path, **options: Any) -> LocalizationDataset:
        poses = options.pop("poses", None) or next(
            (root / f for f in ("poses.txt", "poses.csv") if (root / f).is_file()), None
        )
        cameras = options.pop("cameras", None) or ((root / "cameras.txt") if (root / "cameras.txt").is_file() else None)
        return load_images(options.pop("images", root / "images"), poses, cameras, **options)
