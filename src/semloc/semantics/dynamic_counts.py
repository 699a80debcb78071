"""Where do correspondences and 3D points lie? Counts on dynamic objects, for filtering studies.

* :func:`dynamic_inliers` — per query, the 2D–3D correspondences (through its retrieved references'
  matches) and the inliers of its estimated pose (reprojection error ≤ the RANSAC threshold), split
  into static and dynamic by the query keypoint's label (Eq. 10.1).
* :func:`dynamic_points` — the reference model's 3D points observed on a dynamic object in any
  reference image (what reference-side filtering removes).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from semloc.datasets.base import ImageRecord
from semloc.geometry import Pose, project
from semloc.io.h5 import read_entry
from semloc.semantics.filtering import label_keypoints
from semloc.semantics.masks import MaskReader


@dataclass
class InlierCounts:
    name: str
    correspondences: int = 0
    dynamic_correspondences: int = 0
    inliers: int = 0
    dynamic_inliers: int = 0

    def as_dict(self) -> dict:
        return asdict(self)


def _labels(masks: MaskReader, name: str, groups: list[str], keypoints: np.ndarray, size, margin: int) -> np.ndarray:
    return label_keypoints(keypoints, masks.union(name, groups), margin, tuple(int(v) for v in size))


def dynamic_inliers(
    queries: Sequence[ImageRecord],
    poses: Mapping[str, Pose],
    retrieved: Mapping[str, Sequence[str]],
    model_path: str | Path,
    features: str | Path,
    matches: str | Path,
    masks_path: str | Path,
    groups: Iterable[str] = ("human", "vehicle"),
    max_error: float = 12.0,
    margin: int = 0,
) -> list[InlierCounts]:
    """Correspondence and inlier counts (total / on dynamic objects) of every query with a pose."""
    from semloc.io.h5 import matches_file_reader
    from semloc.localization import gather_correspondences
    from semloc.localization.model import ReferenceModel

    groups = list(groups)
    model = ReferenceModel(model_path)
    match_fn = matches_file_reader(matches)
    out = []
    with MaskReader(masks_path) as masks:
        for q in queries:
            counts = InlierCounts(q.name)
            out.append(counts)
            refs = [r for r in retrieved.get(q.name, []) if r in model]
            if q.name not in poses or not refs:
                continue
            corr = gather_correspondences(q.name, refs, model, match_fn)
            if not len(corr):
                continue
            entry = read_entry(features, q.name)
            kpts = entry["keypoints"].astype(np.float64)
            dyn = _labels(masks, q.name, groups, kpts, entry["image_size"], margin)[corr.keypoint]
            uv, depth = project(q.camera, poses[q.name], model.xyz(corr.point3D))
            err = np.linalg.norm(uv - kpts[corr.keypoint], axis=1)
            inl = (depth > 0) & (err <= max_error)
            counts.correspondences, counts.dynamic_correspondences = len(corr), int(dyn.sum())
            counts.inliers, counts.dynamic_inliers = int(inl.sum()), int((inl & dyn).sum())
    return out


def dynamic_points(
    model_path: str | Path,
    masks_path: str | Path,
    groups: Iterable[str] = ("human", "vehicle"),
    margin: int = 0,
) -> tuple[int, int]:
    """(3D points observed on a dynamic object in some reference image, all 3D points)."""
    import pycolmap

    groups = list(groups)
    rec = pycolmap.Reconstruction(str(model_path))
    dynamic: set[int] = set()
    with MaskReader(masks_path) as masks:
        for image in rec.images.values():
            obs = [(k, p.point3D_id) for k, p in enumerate(image.points2D) if p.has_point3D()]
            if not obs:
                continue
            xy = np.array([image.points2D[k].xy for k, _ in obs], np.float64) - 0.5  # COLMAP +0.5 -> semloc
            cam = rec.cameras[image.camera_id]
            dyn = _labels(masks, image.name, groups, xy, (cam.width, cam.height), margin)
            dynamic.update(int(pid) for (_, pid), d in zip(obs, dyn) if d)
    return len(dynamic), len(rec.points3D)
