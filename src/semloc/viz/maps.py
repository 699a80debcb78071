"""Pictures of a map: its reference cameras and 3D points seen from above.

A map's world frame has no known "up" (a COLMAP or SfM model's gauge is arbitrary), so the ground
plane is estimated from the reference cameras (:func:`ground_basis`): photos are taken roughly
upright, so the mean of the cameras' image-down axes (the camera y axis in world coordinates) points
along gravity. The top-down plot's vertical axis is the mean viewing direction projected on that
plane, so the cameras look "up" the plot. The web page's overview (:mod:`semloc.service.overview`)
projects with the same basis.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.figure import Figure

from semloc.viz.common import CAMERA, QUERY, VizError, new_figure, rgb

if TYPE_CHECKING:
    from matplotlib.axes import Axes

#: the most map points drawn (a fixed-seed random subset beyond that)
MAX_POINTS = 4000
POINTS_SEED = 0


@dataclass
class CameraView:
    """One camera of a picture: name, centre (world), world → camera rotation, and what the frustum
    needs (image width, height and focal length in pixels)."""

    name: str
    center: np.ndarray
    R: np.ndarray
    width: int = 4
    height: int = 3
    focal: float = 3.6

    @property
    def direction(self) -> np.ndarray:
        """The viewing direction (camera z axis) in world coordinates."""
        return np.asarray(self.R[2], np.float64)


@dataclass
class MapGeometry:
    """What the map pictures draw: reference cameras and 3D points (with colours when known)."""

    cameras: list[CameraView]
    points: np.ndarray  # (N, 3)
    colors: np.ndarray | None = None  # (N, 3) uint8
    extra: dict[str, Any] = field(default_factory=dict)


def _from_reconstruction(rec: Any) -> MapGeometry:
    cams = []
    for img in sorted(rec.images.values(), key=lambda i: i.name):
        cam_from_world = img.cam_from_world() if callable(img.cam_from_world) else img.cam_from_world
        R = np.asarray(cam_from_world.rotation.matrix(), np.float64)
        t = np.asarray(cam_from_world.translation, np.float64)
        camera = rec.cameras[img.camera_id]
        focal = float(camera.mean_focal_length())
        cams.append(CameraView(img.name, -R.T @ t, R, int(camera.width), int(camera.height), focal))
    pts = list(rec.points3D.values())
    points = np.array([np.asarray(p.xyz, np.float64) for p in pts]).reshape(-1, 3)
    colors = np.array([np.asarray(p.color, np.uint8) for p in pts], np.uint8).reshape(-1, 3)
    return MapGeometry(cams, points, colors)


def map_geometry(source: Any) -> MapGeometry:
    """The cameras and points of a ``semloc.map.Map``, a ``ReferenceModel``, a pycolmap
    ``Reconstruction``, a map folder or a COLMAP model folder (or any object with the web page's
    ``reference_cameras()`` and ``points_xyz()``)."""
    if isinstance(source, MapGeometry):
        return source
    if isinstance(source, str | Path):
        from semloc.localization.model import ReferenceModel

        path = Path(source)
        model_dir = path / "model" if (path / "model").is_dir() else path
        try:
            return _from_reconstruction(ReferenceModel(model_dir).rec)
        except FileNotFoundError:
            raise VizError(f"{path}: neither a semloc map nor a COLMAP model (no points3D.bin)") from None
    model = getattr(source, "model", source)  # a Map holds its ReferenceModel as .model
    rec = getattr(model, "rec", model)
    if hasattr(rec, "images") and hasattr(rec, "points3D") and hasattr(rec, "cameras"):
        return _from_reconstruction(rec)
    if hasattr(source, "reference_cameras") and hasattr(source, "points_xyz"):
        cams = [
            CameraView(str(n), np.asarray(c, np.float64).reshape(3), np.asarray(R, np.float64).reshape(3, 3))
            for n, c, R in source.reference_cameras()
        ]
        return MapGeometry(cams, np.asarray(source.points_xyz(), np.float64).reshape(-1, 3))
    raise VizError(f"cannot draw a map from a {type(source).__name__}")


def query_cameras(query: Any) -> list[CameraView]:
    """Camera views of localized queries: a ``LocalizationResult``, its JSON record, a ``Pose``, or a
    list of them; failed localizations are left out."""
    if query is None:
        return []
    if isinstance(query, list | tuple) and not (len(query) and isinstance(query[0], int | float)):
        return [c for q in query for c in query_cameras(q)]
    from semloc.geometry import Pose

    if isinstance(query, Pose):
        return [CameraView("query", query.center, query.R)]
    rec = query.to_dict() if hasattr(query, "to_dict") else query
    if not isinstance(rec, dict):
        raise VizError(f"expected a localization result or a Pose as the query, got {type(query).__name__}")
    if not rec.get("success") or rec.get("qvec") is None or rec.get("tvec") is None:
        return []
    pose = Pose.from_qt(rec["qvec"], rec["tvec"])
    cam = rec.get("camera") or {}
    width, height = int(cam.get("width", 4)), int(cam.get("height", 3))
    params = cam.get("params") or [1.2 * max(width, height)]
    return [CameraView(str(rec.get("name", "query")), pose.center, pose.R, width, height, float(params[0]))]


def _unit(v: np.ndarray) -> np.ndarray | None:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-9 else None


def ground_basis(rotations: Sequence[np.ndarray], points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(right, forward, up) unit vectors in world coordinates for a top-down plot.

    ``rotations`` are world→camera rotation matrices. Falls back to the principal axes of the points
    (smallest-variance axis as up) when the cameras do not agree on a down direction.
    """
    rots = [np.asarray(R, dtype=np.float64).reshape(3, 3) for R in rotations]
    up = _unit(-np.mean([R[1] for R in rots], axis=0)) if rots else None
    if up is None and len(points) >= 3:
        centred = points - points.mean(axis=0)
        _, _, vt = np.linalg.svd(centred[: min(len(centred), 20000)], full_matrices=False)
        up = vt[2]
    if up is None:
        up = np.array([0.0, -1.0, 0.0])
    view = np.mean([R[2] for R in rots], axis=0) if rots else np.array([0.0, 0.0, 1.0])
    forward = _unit(view - np.dot(view, up) * up)
    if forward is None:  # cameras looking straight down (or no cameras): any horizontal axis
        helper = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        forward = _unit(helper - np.dot(helper, up) * up)
    assert forward is not None
    right = np.cross(forward, up)
    return right, forward, up


def subsample(n: int, limit: int, seed: int = POINTS_SEED) -> np.ndarray:
    """Sorted indices of at most ``limit`` of ``n`` items (a fixed-seed random subset)."""
    if n <= limit:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, limit, replace=False))


def plot_map_topdown(
    source: Any,
    query: Any = None,
    *,
    max_points: int = MAX_POINTS,
    seed: int = POINTS_SEED,
    title: str | None = None,
    ax: Axes | None = None,
) -> Figure:
    """The map from above: 3D points (their colours when the model has them), reference cameras as
    dots with their viewing directions, and localized queries (see :func:`query_cameras`) in red.

    The ground plane is :func:`ground_basis`'s; at most ``max_points`` points are drawn (a random
    subset with ``seed``); the view frames the cameras and the central 96 % of the points.
    """
    geo = map_geometry(source)
    queries = query_cameras(query)
    right, forward, up = ground_basis([c.R for c in geo.cameras], geo.points)
    centres = np.array([c.center for c in geo.cameras]).reshape(-1, 3)
    origin = centres.mean(axis=0) if len(centres) else (geo.points.mean(axis=0) if len(geo.points) else np.zeros(3))
    basis = np.stack([right, forward])

    def project(xyz: np.ndarray) -> np.ndarray:
        return (np.asarray(xyz, np.float64).reshape(-1, 3) - origin) @ basis.T

    if ax is None:
        fig = new_figure(6.0, 6.0)
        ax = fig.add_subplot(1, 1, 1)
    else:
        fig = ax.figure  # type: ignore[assignment]
    finite = np.isfinite(geo.points).all(axis=1)
    keep = np.flatnonzero(finite)[subsample(int(finite.sum()), max_points, seed)]
    pts = project(geo.points[keep])
    if len(pts):
        colors = geo.colors[keep] / 255.0 if geo.colors is not None and len(geo.colors) else [(0.45, 0.45, 0.45)]
        ax.scatter(pts[:, 0], pts[:, 1], s=2, c=colors, edgecolors="none", alpha=0.8, zorder=1)
    cams = project(centres)
    everything = [cams, project(np.array([q.center for q in queries]).reshape(-1, 3))]
    if len(pts):
        everything.append(np.percentile(pts, [2, 98], axis=0))
    both = np.concatenate([e for e in everything if len(e)]) if any(len(e) for e in everything) else np.zeros((1, 2))
    lo, hi = both.min(axis=0), both.max(axis=0)
    span = float(max(hi - lo)) or 1.0
    arrow = 0.08 * span
    for views, color, size in ((geo.cameras, CAMERA, 18), (queries, QUERY, 160)):
        if not views:
            continue
        xy = project(np.array([v.center for v in views]))
        heads = np.array([v.direction @ basis.T for v in views]).reshape(-1, 2)
        norms = np.linalg.norm(heads, axis=1, keepdims=True)
        heads = np.where(norms > 1e-9, heads / np.maximum(norms, 1e-9), 0.0) * arrow
        ax.quiver(
            xy[:, 0], xy[:, 1], heads[:, 0], heads[:, 1], color=[rgb(color)], angles="xy", scale_units="xy",
            scale=1, width=0.004 if size < 30 else 0.007, zorder=3,
        )  # fmt: skip
        marker = "o" if size < 30 else "*"
        ax.scatter(xy[:, 0], xy[:, 1], s=size, c=[rgb(color)], marker=marker, edgecolors="white", zorder=4)
    pad = 0.1 * span
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("right [map units]", fontsize=8)
    ax.set_ylabel("forward (mean viewing direction) [map units]", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(alpha=0.25)
    n_q = f", {len(queries)} localized" if queries else ""
    ax.set_title(title or f"{len(geo.cameras)} cameras, {len(geo.points)} points{n_q} (top-down)", fontsize=9)
    return fig
