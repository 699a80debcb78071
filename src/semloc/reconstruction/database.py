"""Write a COLMAP database (pycolmap 4.x: cameras, rigs, frames, images, keypoints, matches).

Keypoints are stored in COLMAP's pixel convention (pixel centres at +0.5), i.e. semloc keypoints
plus 0.5. Image ids are assigned 1..N in image-name order, camera ids 1..C in order of first use,
and every camera gets a trivial rig (rig_id = camera_id) and every image a trivial frame
(frame_id = image_id), which is what ``Reconstruction.add_*_with_trivial_*`` expect.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from semloc.datasets.base import ImageRecord
from semloc.features.extract import read_features
from semloc.geometry import COLMAP_PIXEL_OFFSET, Camera
from semloc.io.h5 import read_matches

logger = logging.getLogger(__name__)


@dataclass
class DatabaseIndex:
    """What was written: image ids and camera ids by image name, and the camera objects."""

    image_ids: dict[str, int]
    camera_ids: dict[str, int]
    cameras: dict[int, Camera]


def _camera_key(cam: Camera) -> tuple:
    return (cam.model, cam.width, cam.height, tuple(np.round(cam.params, 9)))


def write_database(
    db_path: str | Path,
    records: Sequence[ImageRecord],
    features: str | Path,
    matches: str | Path,
    pairs: Sequence[tuple[str, str]],
) -> DatabaseIndex:
    """Create ``db_path`` (replacing any previous file) with the records' cameras, keypoints and
    the raw matches of ``pairs`` (each unordered pair once). Returns the ids written."""
    import pycolmap

    db_path = Path(db_path)
    db_path.parent.mkdir(parents=True, exist_ok=True)
    db_path.unlink(missing_ok=True)
    records = sorted(records, key=lambda r: r.name)
    index = DatabaseIndex({}, {}, {})
    cam_ids: dict[tuple, int] = {}
    db = pycolmap.Database.open(str(db_path))
    try:
        for rec in records:
            key = _camera_key(rec.camera)
            if key not in cam_ids:
                cam_id = len(cam_ids) + 1
                cam_ids[key] = cam_id
                index.cameras[cam_id] = rec.camera
                camera = rec.camera.to_pycolmap(camera_id=cam_id)
                db.write_camera(camera, use_camera_id=True)
                rig = pycolmap.Rig(rig_id=cam_id)
                rig.add_ref_sensor(camera.sensor_id)
                db.write_rig(rig, use_rig_id=True)
            cam_id = cam_ids[key]
            image_id = len(index.image_ids) + 1
            image = pycolmap.Image(name=rec.name, camera_id=cam_id, image_id=image_id)
            db.write_image(image, use_image_id=True)
            frame = pycolmap.Frame(frame_id=image_id, rig_id=cam_id)
            frame.add_data_id(image.data_id)
            db.write_frame(frame, use_frame_id=True)
            kpts = read_features(features, rec.name).keypoints.astype(np.float32) + COLMAP_PIXEL_OFFSET
            db.write_keypoints(image_id, kpts)
            index.image_ids[rec.name] = image_id
            index.camera_ids[rec.name] = cam_id
        done: set[tuple[int, int]] = set()
        for n0, n1 in tqdm(pairs, desc="database matches", unit="pair", disable=None):
            id0, id1 = index.image_ids.get(n0), index.image_ids.get(n1)
            if id0 is None or id1 is None:
                raise KeyError(f"pair ({n0}, {n1}) names an image that is not among the mapped images")
            key = (min(id0, id1), max(id0, id1))
            if id0 == id1 or key in done:
                continue
            done.add(key)
            m, _ = read_matches(matches, n0, n1)
            db.write_matches(id0, id1, m.astype(np.uint32))
    finally:
        db.close()
    logger.info(
        "database %s: %d images, %d cameras, %d pairs", db_path.name, len(index.image_ids), len(cam_ids), len(done)
    )
    return index
