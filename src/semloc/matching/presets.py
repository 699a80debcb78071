"""Named matcher presets (``semloc match --list``)."""

from __future__ import annotations

from semloc.config import ConfigError, deep_merge, from_dict, register_presets
from semloc.matching.base import MatcherConfig

MATCHER_PRESETS: dict[str, dict] = {
    "nn-mutual": {"model": "nn", "mutual": True},
    "nn-ratio": {"model": "nn", "mutual": True, "ratio_threshold": 0.8},
    "nn-superpoint": {"model": "nn", "mutual": True, "distance_threshold": 0.7},
    # weight-free optimal transport, any descriptor; dustbin from the pair's second-best similarities
    "sinkhorn": {"model": "sinkhorn", "sinkhorn_iterations": 50, "temperature": 0.01, "match_threshold": 0.3},
    "sinkhorn-fast": {"model": "sinkhorn", "sinkhorn_iterations": 5, "temperature": 0.01, "match_threshold": 0.3},
    # LightGlue: the family comes from the features file ("lightglue") or is fixed
    "lightglue": {"model": "lightglue"},
    "lightglue-aliked": {"model": "lightglue", "features": "aliked"},
    "lightglue-disk": {"model": "lightglue", "features": "disk"},
    # LighterGlue's own defaults: no early stopping, point pruning at 0.95
    "lighterglue": {"model": "lighterglue", "depth_confidence": -1, "width_confidence": 0.95, "filter_threshold": 0.1},
    # SuperGlue needs weights=PATH (no packaged weights); hloc's outdoor settings and a fast variant
    "superglue": {"model": "superglue", "sinkhorn_iterations": 50, "match_threshold": 0.2},
    "superglue-fast": {"model": "superglue", "sinkhorn_iterations": 5, "match_threshold": 0.2},
}

register_presets(MatcherConfig, MATCHER_PRESETS)


def matcher_preset(name: str, overrides: dict | None = None) -> MatcherConfig:
    if name not in MATCHER_PRESETS:
        raise ConfigError(f"unknown matcher preset '{name}'; available: {', '.join(sorted(MATCHER_PRESETS))}")
    return from_dict(MatcherConfig, deep_merge(MATCHER_PRESETS[name], overrides or {}))
