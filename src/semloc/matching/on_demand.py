"""On-demand matching for progressive localization (``localization.progressive``): a match function
that runs the configured matcher on demand, so localization matches only the retrieved references it needs.

The query's features are read once and reused for all its retrieved images; reference features
are cached. Every pair that is matched is also written to ``<localization dir>/matches.h5`` (the
usual matches layout), so a report can show the matches that were actually used.

It is a :class:`~semloc.pipeline.localize.DistributableMatchFn`: with ``executor.kind``
``processes`` or ``ray`` each worker builds its own matcher from the config
(:func:`make_worker_matcher`), the driver reads each query's features and those of its retrieved
references, and stores the pairs the workers matched.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from semloc.features.base import Features
from semloc.features.extract import features_info, read_features
from semloc.io.h5 import H5Store, names_to_pair
from semloc.io.matches import matches0_to_pairs as as_pairs
from semloc.matching.base import Matcher, MatcherConfig, build_matcher


class OnDemandMatcher:
    """A :data:`semloc.pipeline.localize.MatchFn`: ``(query, reference) -> (K, 2)`` matches
    (query keypoint, reference keypoint) with ``matcher``; see the module docstring.

    Use as a context manager (the matches store is committed on exit)."""

    def __init__(
        self,
        conf: MatcherConfig,
        features: str | Path,
        features_ref: str | Path,
        output: str | Path | None = None,
        matcher: Matcher | None = None,
        cache_size: int = 256,
    ):
        self.conf = conf
        self.features, self.features_ref = Path(features), Path(features_ref)
        self.matcher = matcher or build_matcher(conf)
        self.matcher.check(features_info(self.features))
        if self.features_ref != self.features:
            self.matcher.check(features_info(self.features_ref))
        self._query: tuple[str, Features] | None = None
        self._refs: OrderedDict[str, Features] = OrderedDict()
        self._cache_size = cache_size
        self.store = H5Store(output, attrs={"semloc_matches": self.matcher.info()}) if output else None
        self.num_pairs = 0

    @property
    def precision(self) -> str:
        return self.matcher.precision

    def info(self) -> dict[str, Any]:
        """The matcher's info (``semloc_matches`` of a matches file it writes)."""
        return self.matcher.info()

    def __enter__(self) -> OnDemandMatcher:
        if self.store is not None:
            self.store.open()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.store is not None:
            self.store.close()

    def _query_features(self, name: str) -> Features:
        if self._query is None or self._query[0] != name:
            self._query = (name, read_features(self.features, name))
        return self._query[1]

    def _ref_features(self, name: str) -> Features:
        if name in self._refs:
            self._refs.move_to_end(name)
            return self._refs[name]
        feats = read_features(self.features_ref, name)
        self._refs[name] = feats
        if len(self._refs) > self._cache_size:
            self._refs.popitem(last=False)
        return feats

    def __call__(self, query: str, reference: str) -> np.ndarray:
        """Match one pair now (a resumed run re-matches pairs it had stored: cheap compared to a
        stale answer)."""
        m0, s0 = self.matcher(self._query_features(query), self._ref_features(reference))
        self.record([(query, reference, m0, s0)])
        return as_pairs(m0)

    # -- the DistributableMatchFn side: matching on an executor's workers ---------------------------

    def load_inputs(self, query: str, references: Sequence[str]) -> tuple[Features, dict[str, Features]]:
        """What a worker needs to match ``query`` with any of ``references``: their features."""
        return read_features(self.features, query), {r: read_features(self.features_ref, r) for r in references}

    def worker_setup(self) -> tuple[object, tuple[MatcherConfig]]:
        return make_worker_matcher, (self.conf,)

    def record(self, records: Sequence[tuple[str, str, np.ndarray, np.ndarray]]) -> None:
        """Matched pairs (here or by a worker): counted, and stored in the matches file."""
        for query, reference, m0, s0 in records:
            self.num_pairs += 1
            if self.store is not None:
                key = names_to_pair(query, reference)
                if key not in self.store:
                    self.store.put(key, {"matches0": m0.astype(np.int32), "matching_scores0": s0.astype(np.float32)})


class WorkerMatcher:
    """The worker side of :class:`OnDemandMatcher`: one matcher per worker, bound to the features
    of one query and its retrieved references (read by the driver); records what it matched."""

    def __init__(self, matcher: Matcher):
        self.matcher = matcher
        self._inputs: tuple[Features, dict[str, Features]] | None = None
        self._query = ""
        self._records: list[tuple[str, str, np.ndarray, np.ndarray]] = []

    def bind(self, inputs: tuple[Features, dict[str, Features]]) -> WorkerMatcher:
        self._inputs = inputs
        return self

    def __call__(self, query: str, reference: str) -> np.ndarray:
        assert self._inputs is not None, "WorkerMatcher called before bind()"
        qfeats, refs = self._inputs
        m0, s0 = self.matcher(qfeats, refs[reference])
        self._records.append((query, reference, m0, s0))
        return as_pairs(m0)

    def take_records(self) -> list[tuple[str, str, np.ndarray, np.ndarray]]:
        out, self._records = self._records, []
        return out


def make_worker_matcher(conf: MatcherConfig) -> WorkerMatcher:
    """Worker setup: the configured matcher, built once in the worker process."""
    return WorkerMatcher(build_matcher(conf))
