"""Localization: 2D–3D correspondences, covisibility clustering, seeded (weighted) PnP-RANSAC."""

from semloc.localization.config import LocalizationConfig
from semloc.localization.localize import QueryResult, localize, localize_query, read_log
from semloc.localization.ransac import estimate_pose, weighted_ransac

__all__ = [
    "LocalizationConfig",
    "QueryResult",
    "estimate_pose",
    "localize",
    "localize_query",
    "read_log",
    "weighted_ransac",
]
