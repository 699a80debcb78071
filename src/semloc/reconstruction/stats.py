"""Summary statistics of a reconstruction (written as ``stats.json`` next to every model)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from semloc.io.atomic import atomic_write_text


def model_stats(rec: Any) -> dict[str, float | int]:
    """Points, registered images, observations, mean track length and reprojection error (px)."""
    n_points = int(rec.num_points3D())
    return {
        "num_images": int(rec.num_images()),
        "num_registered_images": int(rec.num_reg_images()),
        "num_points3D": n_points,
        "num_observations": int(rec.compute_num_observations()),
        "mean_track_length": float(rec.compute_mean_track_length()) if n_points else 0.0,
        "mean_reprojection_error": float(rec.compute_mean_reprojection_error()) if n_points else 0.0,
        "mean_observations_per_image": float(rec.compute_mean_observations_per_reg_image()) if n_points else 0.0,
    }


def write_stats(path: str | Path, stats: dict[str, Any]) -> Path:
    return atomic_write_text(path, json.dumps(stats, indent=2, sort_keys=True) + "\n")


def read_stats(path: str | Path) -> dict[str, Any]:
    return json.loads(Path(path).read_text())
