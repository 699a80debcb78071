"""A top-down view of a map for the web page: points and reference cameras projected on the ground.

The ground plane is :func:`semloc.viz.maps.ground_basis`'s (the same as the top-down picture of
``semloc viz map`` and ``GET /map/topdown.png``): the mean of the cameras' image-down axes is gravity,
the mean viewing direction projected on the ground points "up" the plot. The basis is returned so
that the page can project a newly localized camera the same way.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from semloc.viz.maps import ground_basis

#: the most map points sent to the page (a fixed-seed random subset beyond that)
MAX_PLOT_POINTS = 4000
PLOT_SEED = 0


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
    h = np.asarray(h, dtype=np.float64)
    n = float(np.linalg.norm(h))
    return [0.0, 1.0] if n <= 1e-9 else (h / n).round(4).tolist()
