"""Read-only access to a reference model for localization: keypoint → 3D point lookups."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Protocol

import numpy as np

from semloc.geometry import Pose

#: marker for a keypoint without a 3D point
NO_POINT = -1


class PointModel(Protocol):
    """What localization reads of a model: which images it has, their poses, each image's keypoint →
    3D point ids and the points' coordinates (:class:`ReferenceModel`, or several stacked by
    :class:`semloc.localization.fusion.StackedModel`)."""

    def __contains__(self, name: str) -> bool: ...

    def pose(self, name: str) -> Pose: ...

    def point_ids(self, name: str) -> np.ndarray: ...

    def xyz(self, point_ids: np.ndarray) -> np.ndarray: ...


class ReferenceModel:
    """A COLMAP model opened for lookups by image name.

    ``point_ids(name)`` gives, for every keypoint of a reference image (same order as its features
    file), the id of its 3D point or :data:`NO_POINT`.
    """

    def __init__(self, path: str | Path):
        import pycolmap

        self.path = Path(path)
        if not (self.path / "points3D.bin").exists() and not (self.path / "points3D.txt").exists():
            raise FileNotFoundError(f"no COLMAP model in {self.path} (points3D.bin missing)")
        self.rec = pycolmap.Reconstruction(str(self.path))
        self.ids = {img.name: img_id for img_id, img in self.rec.images.items()}
        self.point_ids = lru_cache(maxsize=4096)(self._point_ids)

    def __contains__(self, name: str) -> bool:
        return name in self.ids

    def pose(self, name: str) -> Pose:
        return Pose.from_pycolmap(self.rec.images[self.ids[name]].cam_from_world())

    def _point_ids(self, name: str) -> np.ndarray:
        image = self.rec.images[self.ids[name]]
        out = np.full(image.num_points2D(), NO_POINT, np.int64)
        for k, p in enumerate(image.points2D):
            if p.has_point3D():
                out[k] = p.point3D_id
        return out

    def max_point_id(self) -> int:
        """The largest 3D point id (-1 for a model without points)."""
        return max(self.rec.points3D.keys(), default=-1)

    def xyz(self, point_ids: np.ndarray) -> np.ndarray:
        """World coordinates (N×3) of the given 3D point ids."""
        if len(point_ids) == 0:
            return np.zeros((0, 3))
        return np.stack([np.asarray(self.rec.points3D[int(i)].xyz) for i in point_ids])
