"""Pipeline step: match the pairs of a pairs file into an HDF5 matches file."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from tqdm import tqdm

from semloc.features.base import Features
from semloc.features.extract import features_info, features_producer, read_features
from semloc.io.h5 import H5Store, names_to_pair
from semloc.io.pairs import read_pairs
from semloc.matching.base import Matcher, MatcherConfig, build_matcher, matcher_key

logger = logging.getLogger(__name__)


def match(
    pairs: str | Path | list[tuple[str, str]],
    features: str | Path,
    conf: MatcherConfig,
    output: str | Path,
    features_ref: str | Path | None = None,
    overwrite: bool = False,
    matcher: Matcher | None = None,
    feature_filter: Callable[[str, Features], Features] | None = None,
) -> Path:
    """Match every pair (``name0`` from ``features``, ``name1`` from ``features_ref`` or ``features``).

    Pairs already in ``output`` (in either order) are skipped unless ``overwrite``. A pair listed
    twice, or both ways, is matched once. ``feature_filter(name, feats) -> feats`` may subset the
    features (e.g. drop dynamic keypoints); the stored ``matches0`` then index the *subset*, so a
    filter must be deterministic and re-applied by every consumer. Returns ``output``.
    """
    features = Path(features)
    features_ref = Path(features_ref) if features_ref else features
    output = Path(output)
    pair_list = read_pairs(pairs) if isinstance(pairs, (str, Path)) else list(pairs)
    matcher = matcher or build_matcher(conf)
    matcher.check(features_info(features))
    if features_ref != features:
        matcher.check(features_info(features_ref))

    cache: dict[tuple[Path, str], Features] = {}

    def load(path: Path, name: str) -> Features:
        key = (path, name)
        if key not in cache:
            if len(cache) > 256:
                cache.clear()
            feats = read_features(path, name)
            if feature_filter is not None:
                feats = feature_filter(name, feats)
            cache[key] = feats
        return cache[key]

    timings: list[float] = []
    # the store refuses to mix in pairs matched by another matcher or from other features
    producer = {
        "stage": "matches",
        "matcher": matcher_key(conf),
        "features": features_producer(features_info(features)),
        "features_ref": features_producer(features_info(features_ref)),
        "filter": getattr(feature_filter, "identity", None) if feature_filter is not None else None,
    }
    with H5Store(output, overwrite=overwrite, producer=producer, attrs={"semloc_matches": producer}) as store:
        seen: set[frozenset] = set()
        todo = []
        for n0, n1 in pair_list:
            k = frozenset((n0, n1))
            if k in seen:
                continue
            seen.add(k)
            if names_to_pair(n0, n1) in store or names_to_pair(n1, n0) in store:
                continue
            todo.append((n0, n1))
        if len(todo) < len(seen):
            logger.info("%s: %d of %d pairs already done", output.name, len(seen) - len(todo), len(seen))
        for n0, n1 in tqdm(todo, desc=f"match {conf.model}", unit="pair", disable=None):
            f0, f1 = load(features, n0), load(features_ref, n1)
            t0 = time.perf_counter()
            m0, s0 = matcher(f0, f1)
            timings.append(time.perf_counter() - t0)
            store.put(
                names_to_pair(n0, n1), {"matches0": m0.astype(np.int32), "matching_scores0": s0.astype(np.float32)}
            )
    if timings:
        logger.info("matched %d pairs, %.3f s/pair", len(timings), float(np.mean(timings)))
    return output
