"""A top-down view of a map for the web page: points and reference cameras projected on the ground.

A map's world frame has no known "up" (a COLMAP or SfM model's gauge is arbitrary), so the ground
plane is estimated from the reference cameras: photos are taken roughly upright, so the mean of the
cameras' image-down axes (the camera y axis in world coordinates) points along gravity. The plot's
vertical axis is the mean viewing direction projected on that plane, so the cameras look "up" the
plot. The basis is returned so that the page can project a newly localized camera the same way.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

#: the most map points sent to the page (a fixed-seed random subset beyond that)
MAX_PLOT_POINTS = 4000
PLOT_SEED = 0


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


def map_overview(cameras: Sequence[tuple[str, Any, Any]], points_xyz: np.ndarray) -> dict:
    """The JSON the page draws: projected points, reference cameras (position + heading), basis, bounds."""
    points = np.asarray(points_xyz, dtype=np.float64).reshape(-1, 3)
    points = points[np.isfinite(points).all(axis=1)]
    names = [str(c[0]) for c in cameras]
    centres = np.array([np.asarray(c[1], dtype=np.float64).reshape(3) for c in cameras]).reshape(-1, 3)
    rotations = [np.asarray(c[2], dtype=np.float64).reshape(3, 3) for c in cameras]
    right, forward, up = ground_basis(rotations, points)
    origin = centres.mean(axis=0) if len(centres) else (points.mean(axis=0) if len(points) else np.zeros(3))
    basis = np.stack([right, forward])

    def project(xyz: np.ndarray) -> np.ndarray:
        return (xyz - origin) @ basis.T

    num_points = len(points)
    if num_points > MAX_PLOT_POINTS:
        rng = np.random.default_rng(PLOT_SEED)
        points = points[np.sort(rng.choice(num_points, MAX_PLOT_POINTS, replace=False))]
    pts2d = project(points) if len(points) else np.zeros((0, 2))
    cams2d = project(centres) if len(centres) else np.zeros((0, 2))
    headings = np.array([R[2] @ basis.T for R in rotations]).reshape(-1, 2)
    # view bounds: the cameras plus the central 96 % of the points (a few far outliers would squash the plot)
    extent = [cams2d]
    if len(pts2d):
        lo, hi = np.percentile(pts2d, [2, 98], axis=0)
        extent.append(np.stack([lo, hi]))
    both = np.concatenate(extent) if any(len(e) for e in extent) else np.zeros((1, 2))
    lo, hi = both.min(axis=0), both.max(axis=0)
    return {
        "basis": {
            "origin": origin.round(6).tolist(),
            "right": right.round(6).tolist(),
            "forward": forward.round(6).tolist(),
            "up": up.round(6).tolist(),
        },
        "bounds": {"min": lo.round(4).tolist(), "max": hi.round(4).tolist()},
        "points": pts2d.round(3).tolist(),
        "num_points": num_points,
        "points_seed": PLOT_SEED,
        "cameras": [
            {"name": n, "xy": xy.round(4).tolist(), "heading": _heading(h)} for n, xy, h in zip(names, cams2d, headings)
        ],
    }


def _heading(h: np.ndarray) -> list[float]:
    u = _unit(np.asarray(h, dtype=np.float64))
    return [0.0, 1.0] if u is None else u.round(4).tolist()
