"""Pipeline step: match the pairs of a pairs file into an HDF5 matches file."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from semloc.features.base import Features
from semloc.features.extract import features_info, features_producer
from semloc.io.features import FeaturesFile
from semloc.io.h5 import H5Store, names_to_pair, read_attrs
from semloc.io.pairs import read_pairs
from semloc.matching.base import Matcher, MatcherConfig, build_matcher, matcher_key
from semloc.runtime.executor import Executor, ExecutorConfig, Task, WorkUnit, as_executor, chunk_size, make_units

logger = logging.getLogger(__name__)

#: pairs per work unit when the executor config does not say
MATCH_CHUNK = 32


def match_arrays(
    matcher: Matcher, f0: Features, f1: Features, fundamental: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """The stored arrays of one pair: a pure function of the matcher's config, the two feature sets
    and (for matchers that use it) the pair's fundamental matrix."""
    if fundamental is not None and matcher.uses_geometry:
        m0, s0 = matcher.match_guided(f0, f1, fundamental)
    else:
        m0, s0 = matcher(f0, f1)
    return {"matches0": m0.astype(np.int32), "matching_scores0": s0.astype(np.float32)}


#: what a worker gets for one chunk of pairs: features by key, and (key0, key1, fundamental | None) per pair
MatchPayload = tuple[dict[str, Features], list[tuple[str, str, np.ndarray | None]]]


class MatchWorker:
    """Runs on a worker: a :data:`MatchPayload` in, ``[(arrays, seconds)]`` per pair out."""

    def __init__(self, matcher: Matcher):
        self.matcher = matcher

    def __call__(self, payload: MatchPayload) -> list[tuple[dict, float]]:
        feats, pairs = payload
        out = []
        for k0, k1, fundamental in pairs:
            t0 = time.perf_counter()
            arrays = match_arrays(self.matcher, feats[k0], feats[k1], fundamental)
            out.append((arrays, time.perf_counter() - t0))
        return out


def make_match_worker(conf: MatcherConfig) -> MatchWorker:
    """Worker setup: the matcher is built (its weights loaded) once per worker, from the config."""
    return MatchWorker(build_matcher(conf))


def matches_info(path: str | Path) -> dict:
    """The matcher description stored in a matches file (``matcher``, ``precision``); {} if none."""
    info = read_attrs(path).get("semloc_matches") if Path(path).exists() else None
    return info if isinstance(info, dict) else {}


class _FeatureCache:
    """Features read once per (file, image) through open-handle readers, a filter applied on read."""

    def __init__(self, filter_fn: Callable[[str, Features], Features] | None, size: int = 256):
        self.filter_fn, self.size = filter_fn, size
        self._files: dict[Path, FeaturesFile] = {}
        self._cache: dict[tuple[Path, str], Features] = {}

    def __call__(self, path: Path, name: str) -> Features:
        key = (path, name)
        if key not in self._cache:
            if len(self._cache) > self.size:
                self._cache.clear()
            if path not in self._files:
                self._files[path] = FeaturesFile(path)
            feats = self._files[path].read(name)
            self._cache[key] = feats if self.filter_fn is None else self.filter_fn(name, feats)
        return self._cache[key]

    def close(self) -> None:
        for f in self._files.values():
            f.close()


def _matches_producer(
    conf: MatcherConfig, matcher: Matcher, features: Path, features_ref: Path, feature_filter
) -> dict:
    """What a matches file is made from: the store refuses to mix in pairs matched by another matcher
    (or in another precision) or from other features."""
    return {
        "stage": "matches",
        "matcher": matcher_key(conf),
        "precision": matcher.precision,
        "features": features_producer(features_info(features)),
        "features_ref": features_producer(features_info(features_ref)),
        "filter": getattr(feature_filter, "identity", None) if feature_filter is not None else None,
    }


def _pairs_to_do(pair_list: list[tuple[str, str]], store: H5Store, output: Path) -> list[tuple[str, str]]:
    """The pairs not yet in ``store`` (in either order), each once."""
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
    return todo


def match(
    pairs: str | Path | list[tuple[str, str]],
    features: str | Path,
    conf: MatcherConfig,
    output: str | Path,
    features_ref: str | Path | None = None,
    overwrite: bool = False,
    matcher: Matcher | None = None,
    feature_filter: Callable[[str, Features], Features] | None = None,
    geometry: Callable[[str, str], np.ndarray | None] | None = None,
    executor: Executor | ExecutorConfig | None = None,
) -> Path:
    """Match every pair (``name0`` from ``features``, ``name1`` from ``features_ref`` or ``features``).

    Pairs already in ``output`` (in either order) are skipped unless ``overwrite``. A pair listed
    twice, or both ways, is matched once. ``feature_filter(name, feats) -> feats`` may subset the
    features (e.g. drop dynamic keypoints); the stored ``matches0`` then index the *subset*, so a
    filter must be deterministic and re-applied by every consumer. ``geometry(name0, name1)`` gives a
    pair's fundamental matrix when the poses are known (reference pairs); matchers that use it
    (``guided``) restrict candidates to the epipolar band. ``executor`` (default: this process) runs
    chunks of pairs; the driver reads their features, ships them and alone writes ``output``.
    Returns ``output``.
    """
    features = Path(features)
    features_ref = Path(features_ref) if features_ref else features
    output = Path(output)
    pair_list = read_pairs(pairs) if isinstance(pairs, (str, Path)) else list(pairs)
    matcher = matcher or build_matcher(conf)
    matcher.check(features_info(features))
    if features_ref != features:
        matcher.check(features_info(features_ref))
    load = _FeatureCache(feature_filter)
    guided = geometry is not None and matcher.uses_geometry

    def load_unit(unit: WorkUnit) -> MatchPayload:
        feats: dict[str, Features] = {}
        keys: list[tuple[str, str, np.ndarray | None]] = []
        for n0, n1 in unit.items:
            k0, k1 = f"0/{n0}", f"1/{n1}"
            if k0 not in feats:
                feats[k0] = load(features, n0)
            if k1 not in feats:
                feats[k1] = load(features_ref, n1)
            keys.append((k0, k1, geometry(n0, n1) if guided and geometry is not None else None))
        return feats, keys

    timings: list[float] = []
    producer = _matches_producer(conf, matcher, features, features_ref, feature_filter)
    attrs = {"semloc_matches": {**producer, **matcher.info()}}
    executor_, owned = as_executor(executor, output.parent / "ray")
    try:
        with H5Store(output, overwrite=overwrite, producer=producer, attrs=attrs) as store:
            todo = _pairs_to_do(pair_list, store, output)
            task = Task(
                "match", setup=make_match_worker, setup_args=(conf,), load=load_unit, local_worker=MatchWorker(matcher)
            )
            units = make_units(todo, chunk_size(executor_.conf, MATCH_CHUNK), name=lambda p: f"{p[0]} {p[1]}")
            for unit, results in executor_.map_units(task, units, desc=f"match {conf.model}", unit="pair"):
                for (n0, n1), (arrays, seconds) in zip(unit.items, results):
                    timings.append(seconds)
                    store.put(names_to_pair(n0, n1), arrays)
    finally:
        load.close()
        if owned:
            executor_.close()
    if timings:
        logger.info("matched %d pairs, %.3f s/pair", len(timings), float(np.mean(timings)))
    return output
