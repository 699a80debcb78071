"""A whole matcher plug-in in one file (used by tests/test_core.py): mutual nearest neighbours by
cosine similarity, with options of its own. Registering it is all it takes: its options are
checked, documented in ``semloc match --help`` / ``--list`` and part of its cache key."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from semloc.config import field
from semloc.features.base import Features
from semloc.matching.base import MATCHERS, Matcher


@MATCHERS.register("cosine-nn")
class CosineNN(Matcher):
    """Nearest neighbour by cosine similarity, kept when similar enough (and mutual, if asked)."""

    @dataclass
    class Options:
        min_similarity: float = field(0.8, help="least cosine similarity of a kept match")
        mutual: bool = field(True, help="keep mutual nearest neighbours only")

    def _match(self, f0: Features, f1: Features) -> tuple[np.ndarray, np.ndarray]:
        d0 = f0.descriptors / (np.linalg.norm(f0.descriptors, axis=1, keepdims=True) + 1e-12)
        d1 = f1.descriptors / (np.linalg.norm(f1.descriptors, axis=1, keepdims=True) + 1e-12)
        sim = d0 @ d1.T
        best = sim.argmax(1)
        score = sim[np.arange(len(d0)), best]
        keep = score >= self.options.min_similarity
        if self.options.mutual:
            keep &= sim.argmax(0)[best] == np.arange(len(d0))
        return np.where(keep, best, -1), np.where(keep, score, 0.0)
