"""Image pairs for matching: from known poses, from a model's covisibility, or exhaustive."""

from semloc.pairs.config import PairsConfig
from semloc.pairs.generate import (
    cross_route_pairs,
    make_pairs,
    pairs_exhaustive,
    pairs_from_covisibility,
    pairs_from_poses,
    query_pairs_from_poses,
)

__all__ = [
    "PairsConfig",
    "cross_route_pairs",
    "make_pairs",
    "pairs_exhaustive",
    "pairs_from_covisibility",
    "pairs_from_poses",
    "query_pairs_from_poses",
]
