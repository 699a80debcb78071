"""Localization in memory: 2D–3D correspondences, covisibility clustering, seeded (weighted)
PnP-RANSAC and the progressive early-stop rule (:mod:`semloc.localization.core`). Running it over a
dataset — logs, resume, workers — is the pipeline's (:mod:`semloc.pipeline.localize`)."""

from semloc.io.matches import matches0_to_pairs as matches_as_pairs
from semloc.localization.config import LocalizationConfig
from semloc.localization.core import (
    Correspondences,
    LocalizedQuery,
    MatchFn,
    QueryResult,
    covisibility_clusters,
    gather_correspondences,
    localize_query,
    passes_early_stop,
    query_seed,
)
from semloc.localization.model import ReferenceModel
from semloc.localization.ransac import estimate_pose, weighted_ransac

__all__ = [
    "Correspondences",
    "LocalizationConfig",
    "LocalizedQuery",
    "MatchFn",
    "QueryResult",
    "ReferenceModel",
    "covisibility_clusters",
    "estimate_pose",
    "gather_correspondences",
    "localize_query",
    "matches_as_pairs",
    "passes_early_stop",
    "query_seed",
    "weighted_ransac",
]
