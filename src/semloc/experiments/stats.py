"""Ranking and significance tests for localization results.

Ranking (thesis §6.2.4)
-----------------------
The long-term localization benchmark ranks submissions with the Schulze method applied to their
threshold percentages: every (condition, threshold) percentage is one *ballot* that orders the
methods by that percentage, and the Schulze beatpath method merges the ballots into one order.

* ``d[X, Y]`` = (weighted) number of ballots on which X has a strictly higher percentage than Y.
* ``p[X, Y]`` = strength of the strongest path from X to Y in the graph of pairwise wins
  (an edge X→Y exists when ``d[X, Y] > d[Y, X]``; its strength is ``d[X, Y]``; a path is as strong as
  its weakest edge; ``p = 0`` when there is no path).
* X is ranked above Y when ``p[X, Y] > p[Y, X]``.

Tie handling (documented behaviour):

* equal percentages on a ballot: the ballot prefers neither method (counts for neither ``d``);
* a method without a result on a ballot (missing / NaN) is ranked below every method that has one
  (as the benchmark does, §6.2.4); two missing methods are tied on that ballot;
* the *rank* of a method is 1 + the number of methods that beat it, so methods that beat each other
  equally (``p[X, Y] == p[Y, X]``) share a rank; the printed order breaks such ties by the mean
  percentage (higher first) and then by name, and :attr:`SchulzeResult.ranks` keeps the shared rank.

The benchmark's own ranking uses Schulze's *proportional ranking* variant, which fills each next
place with the proportional-completion / vote-management machinery of Schulze STV; it lives in
:mod:`semloc.experiments.schulze_pr` and is what experiment analyses use by default
(:func:`rank_methods` ``method="schulze-pr"``; experiment key ``ranking``). This module's
:func:`schulze` is the beatpath order, tested against Schulze's published 45-voter example; the two
agree on place 1 for ballots without ties and can differ after it (and, with ties on ballots, at
place 1 too, because proportional completion measures a pairwise defeat by its ratio).

Significance
------------
* :func:`wilcoxon_greater` — one-sided Wilcoxon signed-rank over paired threshold percentages
  (thesis §10.7; exact for small samples, zero differences dropped).
* :func:`friedman` — Friedman test over repeated runs (blocks = run × threshold, treatments = methods),
  with the tie correction; also valid for two methods (scipy requires three).
* :func:`mcnemar_exact` — the per-query paired test the thesis lacked: an exact binomial test on the
  discordant queries (localized by one method but not the other) at one threshold.
* :func:`bootstrap_ci` — seeded percentile bootstrap over queries for every recall figure.
* :func:`holm` — Holm–Bonferroni adjustment for a family of p-values.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import stats as sps

# ----------------------------------------------------------------------------------------------
# Schulze ranking
# ----------------------------------------------------------------------------------------------


@dataclass
class SchulzeResult:
    """Outcome of a Schulze ranking; matrices are indexed like :attr:`candidates`."""

    candidates: list[str]
    d: np.ndarray  # d[i, j]: weight of ballots preferring candidate i over j
    p: np.ndarray  # p[i, j]: strength of the strongest path from i to j
    order: list[str]  # best first; ties broken by tiebreak score then name
    ranks: dict[str, int]  # 1 + number of candidates that beat it (ties share a rank)

    def beats(self, a: str, b: str) -> bool:
        i, j = self.candidates.index(a), self.candidates.index(b)
        return bool(self.p[i, j] > self.p[j, i])

    def as_dict(self) -> dict:
        return {
            "order": list(self.order),
            "ranks": dict(self.ranks),
            "candidates": list(self.candidates),
            "d": self.d.tolist(),
            "p": self.p.tolist(),
        }


def pairwise_preferences(scores: np.ndarray, weights: Sequence[float] | None = None) -> np.ndarray:
    """``d[i, j]`` from a (ballots × candidates) score array (higher is better, NaN = no result).

    A candidate with NaN on a ballot is worse than every candidate with a score on that ballot.
    """
    scores = np.asarray(scores, dtype=float)
    if scores.ndim != 2:
        raise ValueError(f"scores must be (ballots, candidates), got shape {scores.shape}")
    w = np.ones(len(scores)) if weights is None else np.asarray(weights, dtype=float)
    if w.shape != (len(scores),):
        raise ValueError(f"{len(w)} weights for {len(scores)} ballots")
    filled = np.where(np.isnan(scores), -np.inf, scores)
    # prefer[b, i, j]: ballot b strictly prefers i over j (−inf vs −inf is not a preference)
    prefer = filled[:, :, None] > filled[:, None, :]
    return np.einsum("b,bij->ij", w, prefer.astype(float))


def strongest_paths(d: np.ndarray) -> np.ndarray:
    """Widest-path (Floyd–Warshall) strengths over the edges ``i→j`` with ``d[i, j] > d[j, i]``."""
    d = np.asarray(d, dtype=float)
    n = len(d)
    p = np.where(d > d.T, d, 0.0)
    np.fill_diagonal(p, 0.0)
    for k in range(n):
        via_k = np.minimum(p[:, k][:, None], p[k, :][None, :])
        p = np.maximum(p, via_k)
        np.fill_diagonal(p, 0.0)
    return p


def schulze(
    candidates: Sequence[str],
    scores: np.ndarray,
    weights: Sequence[float] | None = None,
    tiebreak: Sequence[float] | None = None,
) -> SchulzeResult:
    """Schulze ranking of ``candidates`` from (ballots × candidates) ``scores`` (higher = better)."""
    candidates = list(candidates)
    scores = np.asarray(scores, dtype=float)
    if scores.ndim != 2 or scores.shape[1] != len(candidates):
        raise ValueError(f"scores shape {scores.shape} does not match {len(candidates)} candidates")
    if len(set(candidates)) != len(candidates):
        raise ValueError("candidate names must be unique")
    d = pairwise_preferences(scores, weights)
    p = strongest_paths(d)
    beaten_by = (p.T > p).sum(axis=1)  # for i: number of j with p[j, i] > p[i, j]
    ranks = {c: int(beaten_by[i]) + 1 for i, c in enumerate(candidates)}
    if tiebreak is None:
        with np.errstate(all="ignore"):
            tiebreak = np.nan_to_num(np.nanmean(np.where(np.isnan(scores), np.nan, scores), axis=0), nan=-np.inf)
    tb = np.asarray(tiebreak, dtype=float)
    order_idx = sorted(range(len(candidates)), key=lambda i: (beaten_by[i], -tb[i], candidates[i]))
    return SchulzeResult(candidates, d, p, [candidates[i] for i in order_idx], ranks)


def schulze_from_orders(
    candidates: Sequence[str], orders: Sequence[Sequence[str]], counts: Sequence[float]
) -> SchulzeResult:
    """Schulze ranking from strict preference orders (best first) with a voter count each.

    Candidates missing from an order are ranked below all listed ones (tied among themselves).
    """
    candidates = list(candidates)
    scores = np.full((len(orders), len(candidates)), np.nan)
    for b, order in enumerate(orders):
        unknown = set(order) - set(candidates)
        if unknown:
            raise ValueError(f"ballot {b} names unknown candidates {sorted(unknown)}")
        for pos, c in enumerate(order):
            scores[b, candidates.index(c)] = len(order) - pos
    return schulze(candidates, scores, counts)


#: ranking methods of :func:`rank_methods`
RANKING_METHODS = ("schulze-pr", "schulze")


def rank_methods(results: Mapping[str, Mapping[str, float | None]], method: str = "schulze"):
    """Rank methods from ``{method: {ballot key: percentage}}``.

    A ballot key is one (condition, threshold) figure, e.g. ``"night/0.25m,2deg"``; a method lacking
    a key (or with ``None``/NaN) is ranked below the methods that have it on that ballot.
    ``method``: ``"schulze"`` (beatpath order, a :class:`SchulzeResult`) or ``"schulze-pr"``
    (Schulze proportional ranking, as the long-term localization benchmark ranks submissions; a
    :class:`semloc.experiments.schulze_pr.SPRResult`). Both have ``order``, ``ranks`` and ``as_dict()``.
    """
    if method not in RANKING_METHODS:
        raise ValueError(f"ranking method {method!r}: use one of {', '.join(RANKING_METHODS)}")
    methods = list(results)
    if not methods:
        raise ValueError("no methods to rank")
    keys = sorted({k for r in results.values() for k in r})
    if not keys:
        raise ValueError("no threshold percentages to rank by")
    scores = np.full((len(keys), len(methods)), np.nan)
    for j, m in enumerate(methods):
        for i, k in enumerate(keys):
            v = results[m].get(k)
            if v is not None:
                scores[i, j] = float(v)
    if method == "schulze-pr":
        from semloc.experiments.schulze_pr import MAX_CANDIDATES, schulze_proportional

        if len(methods) <= MAX_CANDIDATES:
            return schulze_proportional(methods, scores)
        logging.getLogger(__name__).warning(
            "%d methods: more than Schulze proportional ranking handles (%d); ranking by the beatpath order",
            len(methods),
            MAX_CANDIDATES,
        )
    return schulze(methods, scores)


# ----------------------------------------------------------------------------------------------
# Significance tests
# ----------------------------------------------------------------------------------------------


@dataclass
class TestResult:
    test: str
    statistic: float
    pvalue: float
    n: int
    alternative: str
    extra: dict = field(default_factory=dict)

    def significant(self, alpha: float = 0.05) -> bool:
        return bool(self.pvalue < alpha)

    def as_dict(self) -> dict:
        return {
            "test": self.test,
            "statistic": float(self.statistic),
            "pvalue": float(self.pvalue),
            "n": int(self.n),
            "alternative": self.alternative,
            **self.extra,
        }


def wilcoxon_greater(a: Sequence[float], b: Sequence[float]) -> TestResult:
    """One-sided Wilcoxon signed-rank test, H0: ``a`` is not better than ``b`` (paired values).

    Zero differences are dropped (Wilcoxon's convention); if every pair is equal the test has no
    evidence and returns p = 1.
    """
    xa = np.asarray(a, dtype=float)
    xb = np.asarray(b, dtype=float)
    if xa.shape != xb.shape or xa.ndim != 1:
        raise ValueError(f"paired samples must be 1-D and equally long, got {xa.shape} and {xb.shape}")
    diff = xa - xb
    # percentages carry rounding noise (e.g. 93.8 - 91.8); differences below 1e-9 are ties
    diff = np.where(np.abs(diff) < 1e-9, 0.0, diff)
    n = int(np.count_nonzero(diff))
    if n == 0:
        return TestResult("wilcoxon", 0.0, 1.0, 0, "greater")
    res = sps.wilcoxon(diff, zero_method="wilcox", alternative="greater")
    return TestResult("wilcoxon", float(res.statistic), float(res.pvalue), n, "greater")


def friedman(samples: np.ndarray) -> TestResult:
    """Friedman test on a (blocks × treatments) array, e.g. rows = run × threshold, columns = methods.

    Ranks within each block (average ranks for ties), Friedman's chi-square with the tie
    correction, p from the chi-square distribution with k − 1 degrees of freedom. Agrees with
    :func:`scipy.stats.friedmanchisquare` for three or more treatments and also works for two.
    """
    x = np.asarray(samples, dtype=float)
    if x.ndim != 2 or x.shape[1] < 2 or x.shape[0] < 1:
        raise ValueError(f"friedman needs a (blocks, treatments>=2) array, got shape {x.shape}")
    if np.isnan(x).any():
        raise ValueError("friedman: samples contain NaN (a run or method has no result)")
    n, k = x.shape
    ranks = np.apply_along_axis(sps.rankdata, 1, x)
    tie_sum = 0.0
    for row in x:
        _, counts = np.unique(row, return_counts=True)
        tie_sum += float(np.sum(counts**3 - counts))
    correction = 1.0 - tie_sum / (n * k * (k * k - 1))
    rank_sums = ranks.sum(axis=0)
    chi2 = 12.0 / (n * k * (k + 1)) * float(np.sum(rank_sums**2)) - 3.0 * n * (k + 1)
    if correction <= 0:  # every block entirely tied: no evidence of any difference
        return TestResult("friedman", 0.0, 1.0, n, "two-sided", {"k": k})
    chi2 /= correction
    p = float(sps.chi2.sf(chi2, k - 1))
    return TestResult("friedman", chi2, p, n, "two-sided", {"k": k, "mean_ranks": (rank_sums / n).tolist()})


def _binom_cdf_half(k: int, n: int) -> float:
    """P(X <= k) for X ~ Binomial(n, 1/2), exact with integers."""
    if k < 0:
        return 0.0
    return min(1.0, sum(math.comb(n, i) for i in range(0, min(k, n) + 1)) / 2**n)


def mcnemar_exact(success_a: Sequence[bool] | np.ndarray, success_b: Sequence[bool] | np.ndarray) -> TestResult:
    """Exact McNemar test (binomial on the discordant queries) for paired per-query successes.

    ``b`` = queries localized by A but not B, ``c`` = by B but not A. Under H0 each discordant query
    is A's with probability 1/2. Reports the two-sided p-value (``pvalue``) and the one-sided
    p-value for "A better than B" (``p_greater``).
    """
    sa = np.asarray(success_a, dtype=bool)
    sb = np.asarray(success_b, dtype=bool)
    if sa.shape != sb.shape or sa.ndim != 1:
        raise ValueError(f"paired successes must be 1-D and equally long, got {sa.shape} and {sb.shape}")
    b = int(np.sum(sa & ~sb))
    c = int(np.sum(~sa & sb))
    n = b + c
    if n == 0:
        p_two, p_greater = 1.0, 1.0
    else:
        p_two = min(1.0, 2.0 * _binom_cdf_half(min(b, c), n))
        p_greater = 1.0 - _binom_cdf_half(b - 1, n)  # P(X >= b)
    return TestResult(
        "mcnemar-exact",
        float(min(b, c)),
        p_two,
        n,
        "two-sided",
        {"a_only": b, "b_only": c, "p_greater": float(p_greater), "n_queries": int(len(sa))},
    )


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm–Bonferroni adjusted p-values (same order as the input)."""
    p = np.asarray(pvalues, dtype=float)
    m = len(p)
    order = np.argsort(p, kind="stable")
    adjusted = np.empty(m)
    running = 0.0
    for rank, idx in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p[idx]))
        adjusted[idx] = running
    return adjusted.tolist()


@dataclass
class Interval:
    estimate: float
    low: float
    high: float
    level: float
    n_resamples: int
    seed: int

    def as_dict(self) -> dict:
        return {
            "estimate": self.estimate,
            "low": self.low,
            "high": self.high,
            "level": self.level,
            "n_resamples": self.n_resamples,
            "seed": self.seed,
        }


def bootstrap_ci(
    success: Sequence[bool] | np.ndarray,
    level: float = 0.95,
    n_resamples: int = 2000,
    seed: int = 0,
) -> Interval | list[Interval]:
    """Percentile bootstrap CI of a recall (percent) over queries.

    ``success`` is (queries,) booleans → one :class:`Interval`, or (queries, thresholds) → one per
    threshold, all from the same resampled query sets (seeded with ``seed``).
    """
    s = np.asarray(success, dtype=float)
    single = s.ndim == 1
    if single:
        s = s[:, None]
    if s.ndim != 2 or len(s) == 0:
        raise ValueError(f"bootstrap_ci needs at least one query, got shape {np.shape(success)}")
    if not 0 < level < 1:
        raise ValueError(f"confidence level must be in (0, 1), got {level}")
    rng = np.random.default_rng(seed)
    n = len(s)
    idx = rng.integers(0, n, size=(n_resamples, n))
    means = 100.0 * s[idx].mean(axis=1)  # (resamples, thresholds)
    alpha = (1.0 - level) / 2.0
    low = np.quantile(means, alpha, axis=0)
    high = np.quantile(means, 1.0 - alpha, axis=0)
    est = 100.0 * s.mean(axis=0)
    out = [Interval(float(e), float(lo), float(hi), level, n_resamples, seed) for e, lo, hi in zip(est, low, high)]
    return out[0] if single else out
