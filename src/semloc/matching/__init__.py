"""Pairwise matching: the matcher interface, models (one module each) and presets.

from semloc.matching import match, matcher_preset, read_matches
path = match("pairs.txt", "features.h5", matcher_preset("lightglue-aliked"), "matches.h5")
m, scores = read_matches(path, "img1.jpg", "img2.jpg")   # M×2 keypoint indices, M scores
"""

from semloc.io.h5 import read_matches
from semloc.matching.base import MATCHERS, Matcher, MatcherConfig, build_matcher, matcher_key
from semloc.matching.match import match
from semloc.matching.presets import MATCHER_PRESETS, matcher_preset

__all__ = [
    "MATCHERS",
    "MATCHER_PRESETS",
    "Matcher",
    "MatcherConfig",
    "build_matcher",
    "match",
    "matcher_key",
    "matcher_preset",
    "read_matches",
]
