"""Schulze proportional ranking (SPR), with the Schulze STV machinery it is built on.

The long-term localization benchmark orders its submissions with Schulze's *proportional ranking*
rather than with the plain beatpath order of :func:`semloc.experiments.stats.schulze`. This module
implements it for the same input: ``scores`` is a (ballots × candidates) array, higher is better,
NaN means "no result" (ranked below every result on that ballot, NaN and NaN are tied), equal scores
are an indifference, ``weights`` gives each ballot a (non-negative) number of voters.

Sources. The method is Markus Schulze's (described in "The Schulze Method of Voting",
arXiv:1804.02973, sections on Schulze STV and the Schulze proportional ranking, and in the earlier
papers it summarises: "Free Riding and Vote Management under Proportional Representation by the
Single Transferable Vote" (schulze2), "Implementing the Schulze STV Method" (schulze3), and the notes
calcul01 / calcul02). The text of those papers was not at hand when this was written; the
definitions below were taken from the author's own reference program for the proportional ranking
(C++, 2007, as redistributed in the quadelect project; read for the facts only, nothing here is a
translation of it) and checked against the papers' published worked examples (see
``tests/test_schulze_pr.py``: the schulze2 §6.2 ranking, the schulze3 A34 ranking, the schulze2 §5.5
and schulze3 A04 STV winners, the calcul02 vote-management strength).

Definitions
-----------
Vote management. Let ``A`` be a set of M candidates and ``g`` a candidate outside ``A``. A voter
*supports* a member ``a`` of ``A`` against ``g`` when the ballot ranks ``a`` strictly above ``g``.
Give every voter a capacity equal to its weight and let it spread that capacity over the members it
supports. The *strength of the vote management* for ``A`` against ``g`` is the largest ``T`` such
that every member of ``A`` can receive at least ``T`` this way. By max-flow/min-cut (Hall's
condition) ``T = min over non-empty S ⊆ A of W(S) / |S|`` where ``W(S)`` is the weight of the voters
supporting at least one member of ``S``. For M = 1 it is the number of voters ranking ``a`` above
``g``.

Proportional completion. A voter who is *indifferent* between ``g`` and some members ``F ⊆ A``
(equal scores, or both NaN) is replaced by fractional voters: look at the voters of the original
profile whose ballots are not indifferent between ``g`` and every member of ``F``; each of them
contributes, in proportion to its weight, a copy of the indifferent voter whose entries on ``F`` are
replaced by that voter's entries on ``F`` (support / oppose / indifferent). Copies that still hold
indifferences are completed again in the same way, on their smaller indifference set. When no voter
at all distinguishes ``F`` from ``g``, the voter is split into ``|F| + 1`` equal parts: one part per
member ``a`` of ``F`` that supports ``a`` (and stays indifferent on the rest of ``F``, completed
again), and one part that supports none of ``F``. The reference is always the original profile, so
each voter's completion depends only on its own indifference set (this module caches it per
``(F, g)`` for the whole ranking). The vote management is computed on the completed profile. For a
single member this turns ``d[a, g]`` into ``N · d[a, g] / (d[a, g] + d[g, a])`` (``N/2`` if nobody
distinguishes them): the *ratio* measure that Schulze names as the counterpart of proportional
completion, which differs from winning votes only when ballots hold ties.

Proportional ranking. Places are filled one after the other. With ``P`` the candidates already
placed, for every two unplaced candidates ``x ≠ y`` the link ``x → y`` has strength
``L[x, y]`` = strength of the vote management for ``P ∪ {x}`` against ``y``. The Schulze beatpath
method is applied to these links: ``p[x, y]`` is the strength of the widest path (a path is as strong
as its weakest link), and ``x`` is a potential winner of the place when no ``y`` has
``p[y, x] > p[x, y]``. By default every link takes part in the paths, as in the author's reference
program (``links="all"``); ``links="winning"`` keeps only links with ``L[x, y] > L[y, x]`` (the usual
winning-votes reading of the beatpath method). For place 1 (``P`` empty) both readings give the same
relation, because completed single-candidate strengths satisfy ``L[x, y] + L[y, x] = N``. On ballots
without ties place 1 is therefore exactly the winner of :func:`semloc.experiments.stats.schulze`;
with ties it is the Schulze winner under the ratio measure, which can differ (the tests show a case).
The last unplaced candidate takes the last place.

Tie handling
------------
* ties and NaN on ballots: as above (indifference, completed proportionally; NaN = worst);
* strengths are compared with a tolerance of ``1e-9 ×`` total weight;
* several potential winners for one place (the beatpath relation of that place ties them): the
  place goes to the one that no other tied candidate beats in the place-1 path relation (the rule of
  Schulze's program; it plays the role of the paper's tie-breaking ranking of candidates). If that
  still leaves several, the tie is exact and is broken by ``tiebreak`` (default: the higher mean
  score, NaN ignored, as in ``stats.schulze``) and then by name. :attr:`PlaceResult.tied` lists the
  potential winners and :attr:`PlaceResult.decided_by` says which rule decided the place
  (``"beatpath"``, ``"place-1 relation"`` or ``"tiebreak"``);
* ranks: the candidate at place ``k + 1`` shares the rank of the candidate at place ``k`` when place
  ``k`` needed the final tie-break and it was one of the candidates still tied there (the two were
  interchangeable); otherwise it gets rank ``k + 1`` (competition ranking: ``1, 1, 3, ...``). Without
  exact ties ranks are the places.

Complexity
----------
Place ``k`` (``r = C − k + 1`` unplaced candidates) needs ``r (r − 1)`` vote managements with sets of
``k`` members; the whole ranking needs about ``C³ / 3`` of them (results are cached per set and
candidate). Each one builds the completed support profile in ``O(B · c)`` (``B`` distinct ballots,
``c`` the size of the cached completion of a ballot's indifference set, 1 without indifferences) and
solves the max–min share exactly: for ``k ≤ 20`` by a subset-sum transform over all ``2^k`` member
subsets (``O(k 2^k)``, vectorised), above that by an augmenting-path max-flow whose min cuts give
successively smaller exact set ratios (Dinkelbach), with a cheap allocation-based certificate that
usually ends it at once (and the HiGHS LP as a safeguard). Beatpaths cost ``O(r³)`` per place.
Measured CPU time: 16 candidates × 40 heavily tied ballots (6 score levels, 15 % NaN) ≈ 0.2 s;
100 ballots × 20 candidates ≈ 0.8 s; 200 × 30 one-decimal percentages with 10 % NaN ≈ 9 s; 200 × 30
heavily tied ≈ 33 s (completions of large indifference sets dominate).
At most 62 candidates (support sets are int64 bitmasks). :func:`schulze_stv` enumerates all
``C choose M`` outcomes and is meant for small elections (and for testing the shared machinery).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import sparse
from scipy.optimize import linprog

__all__ = [
    "PlaceResult",
    "SPRResult",
    "STVResult",
    "max_min_share",
    "proportional_completion",
    "schulze_proportional",
    "schulze_stv",
    "scores_from_orders",
    "vote_management_strength",
]

_ENUMERATE_MAX_MEMBERS = 20  # exact subset enumeration up to this many members, flow above
_REL_TOL = 1e-9  # strengths closer than this × total weight are equal
MAX_CANDIDATES = 62  # support sets are int64 bitmasks


# ----------------------------------------------------------------------------------------------
# Input handling
# ----------------------------------------------------------------------------------------------


def _validate(candidates: Sequence[str], scores, weights) -> tuple[list[str], np.ndarray, np.ndarray]:
    candidates = [str(c) for c in candidates]
    if not candidates:
        raise ValueError("no candidates to rank")
    if len(set(candidates)) != len(candidates):
        raise ValueError("candidate names must be unique")
    arr = np.asarray(scores, dtype=float)
    if arr.ndim != 2:
        raise ValueError(f"scores must be a (ballots, candidates) array, got shape {arr.shape}")
    if arr.shape[1] != len(candidates):
        raise ValueError(f"scores shape {arr.shape} does not match {len(candidates)} candidates")
    if arr.shape[0] == 0:
        raise ValueError("no ballots: scores has zero rows")
    if np.isinf(arr).any():
        raise ValueError("scores must be finite or NaN (NaN = no result); got ±inf")
    if weights is None:
        w = np.ones(arr.shape[0])
    else:
        w = np.asarray(weights, dtype=float)
        if w.shape != (arr.shape[0],):
            raise ValueError(f"{w.size} weights for {arr.shape[0]} ballots")
        if not np.isfinite(w).all() or (w < 0).any():
            raise ValueError("weights must be finite and non-negative")
    if not w.sum() > 0:
        raise ValueError("the ballots' total weight must be positive")
    return candidates, arr, w


def scores_from_orders(candidates: Sequence[str], orders: Iterable[Sequence]) -> np.ndarray:
    """Score rows from preference orders (best first) for the ``scores`` argument.

    An order item is a candidate name or a collection of names that are tied (e.g. ``["a", {"b",
    "c"}, "d"]``); candidates not listed get NaN (below all listed ones, tied among themselves).
    """
    candidates = list(candidates)
    index = {c: i for i, c in enumerate(candidates)}
    rows = []
    for b, order in enumerate(orders):
        row = np.full(len(candidates), np.nan)
        groups = [[item] if isinstance(item, str) else list(item) for item in order]
        for level, group in enumerate(groups):
            for c in group:
                if c not in index:
                    raise ValueError(f"ballot {b} names unknown candidate {c!r}")
                if not np.isnan(row[index[c]]):
                    raise ValueError(f"ballot {b} lists candidate {c!r} twice")
                row[index[c]] = len(groups) - level
        rows.append(row)
    return np.array(rows, dtype=float).reshape(len(rows), len(candidates))


class _Profile:
    """Ballots grouped by their weak order, with per-(ballot, candidate) support / tie bitmasks."""

    def __init__(self, candidates: list[str], scores: np.ndarray, weights: np.ndarray):
        if len(candidates) > MAX_CANDIDATES:
            raise ValueError(f"at most {MAX_CANDIDATES} candidates are supported, got {len(candidates)}")
        self.candidates = candidates
        self.n = len(candidates)
        filled = np.where(np.isnan(scores), -np.inf, scores)
        groups: dict[tuple, float] = {}
        for row, wt in zip(filled, weights):
            if wt <= 0:
                continue  # a weightless ballot changes nothing, not even as a completion reference
            _, dense = np.unique(row, return_inverse=True)
            key = tuple(int(v) for v in dense.ravel())
            groups[key] = groups.get(key, 0.0) + float(wt)
        self.ranks = np.array(list(groups), dtype=int).reshape(len(groups), self.n)  # higher = better
        self.w = np.array(list(groups.values()), dtype=float)
        self.total = float(self.w.sum())
        self.tol = _REL_TOL * max(self.total, 1.0)
        bits = np.int64(1) << np.arange(self.n, dtype=np.int64)
        # plus[g][b]: candidates ballot b ranks strictly above g; tie[g][b]: tied with g (g excluded)
        self.plus: list[np.ndarray] = []
        self.tie: list[np.ndarray] = []
        for g in range(self.n):
            above = self.ranks > self.ranks[:, [g]]
            same = self.ranks == self.ranks[:, [g]]
            same[:, g] = False
            self.plus.append(above.astype(np.int64) @ bits)
            self.tie.append(same.astype(np.int64) @ bits)
        self._plus_list = [p.tolist() for p in self.plus]
        self._tie_list = [t.tolist() for t in self.tie]
        self._w_list = self.w.tolist()
        self._completion: dict[tuple[int, int], tuple[tuple[int, float], ...]] = {}
        self._strength: dict[tuple[int, int], float] = {}

    # -- proportional completion ---------------------------------------------------------------

    def completion(self, indifferent: int, g: int) -> tuple[tuple[int, float], ...]:
        """How a voter indifferent between ``g`` and the candidates in mask ``indifferent`` is split.

        Returns ``(support mask ⊆ indifferent, fraction)`` pairs, fractions summing to 1.
        """
        if indifferent == 0:
            return ((0, 1.0),)
        key = (indifferent, g)
        hit = self._completion.get(key)
        if hit is not None:
            return hit
        plus, tie, w = self._plus_list[g], self._tie_list[g], self._w_list
        reference: dict[tuple[int, int], float] = {}
        total = 0.0
        for b in range(len(w)):
            still = tie[b] & indifferent
            if still != indifferent:  # this voter distinguishes part of the set from g
                k = (plus[b] & indifferent, still)
                reference[k] = reference.get(k, 0.0) + w[b]
                total += w[b]
        if total > 0:
            parts = [(s, z, wt / total) for (s, z), wt in reference.items()]
        else:  # nobody distinguishes: one part per member supporting it, one part supporting none
            members = _bits(indifferent)
            share = 1.0 / (len(members) + 1)
            parts = [(1 << m, indifferent & ~(1 << m), share) for m in members] + [(0, 0, share)]
        out: dict[int, float] = {}
        for s, z, frac in parts:
            for s2, frac2 in self.completion(z, g):
                out[s | s2] = out.get(s | s2, 0.0) + frac * frac2
        result = tuple(out.items())
        self._completion[key] = result
        return result

    def support_profile(self, members: int, g: int) -> tuple[np.ndarray, np.ndarray]:
        """Completed profile for ``members`` (mask) against ``g``: (support masks, weights), no empty mask."""
        support = self.plus[g] & members
        indiff = self.tie[g] & members
        direct = indiff == 0
        masks = [support[direct]]
        weights = [self.w[direct]]
        extra_m: list[int] = []
        extra_w: list[float] = []
        for b in np.flatnonzero(~direct).tolist():
            s, wt = int(support[b]), self._w_list[b]
            for s2, frac in self.completion(int(indiff[b]), g):
                extra_m.append(s | s2)
                extra_w.append(wt * frac)
        masks.append(np.array(extra_m, dtype=np.int64))
        weights.append(np.array(extra_w, dtype=float))
        m_all, w_all = np.concatenate(masks), np.concatenate(weights)
        keep = m_all != 0
        return m_all[keep], w_all[keep]

    def strength(self, members: int, g: int) -> float:
        key = (members, g)
        hit = self._strength.get(key)
        if hit is None:
            if members >> g & 1:
                raise ValueError("the candidate against whom the vote management runs is in the set")
            order = _bits(members)
            glob, weights = self.support_profile(members, g)
            local = np.zeros_like(glob)
            for i, c in enumerate(order):
                local |= ((glob >> c) & 1) << i
            uniq, inverse = np.unique(local, return_inverse=True)
            merged = np.bincount(inverse.ravel(), weights=weights, minlength=len(uniq))
            hit = _max_min_share(uniq, merged, len(order), self.tol)
            self._strength[key] = hit
        return hit


def _mask(indices: Iterable[int]) -> int:
    m = 0
    for i in indices:
        m |= 1 << int(i)
    return m


def _bits(mask: int) -> list[int]:
    out = []
    i = 0
    while mask:
        if mask & 1:
            out.append(i)
        mask >>= 1
        i += 1
    return out


# ----------------------------------------------------------------------------------------------
# Strength of a vote management (max–min share)
# ----------------------------------------------------------------------------------------------

_SUBSETS: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _subsets(m: int) -> tuple[np.ndarray, np.ndarray]:
    hit = _SUBSETS.get(m)
    if hit is None:
        s = np.arange(1, 1 << m, dtype=np.int64)
        count = np.zeros_like(s)
        for i in range(m):
            count += (s >> i) & 1
        hit = (s, count.astype(float))
        _SUBSETS[m] = hit
    return hit


def _coverage(masks: np.ndarray, weights: np.ndarray, subset: int) -> float:
    return float(weights[(masks & subset) != 0].sum())


def _max_min_share(masks: np.ndarray, weights: np.ndarray, m: int, tol: float = 1e-9, method: str = "auto") -> float:
    """Largest T such that voters (support mask, weight) can give every one of ``m`` members ≥ T."""
    if m < 1:
        raise ValueError("a vote management needs at least one member")
    keep = masks != 0
    masks, weights = masks[keep], weights[keep]
    if len(masks) == 0:
        return 0.0
    per_member = weights @ (((masks[:, None] >> np.arange(m, dtype=np.int64)) & 1) == 1)
    if m == 1 or per_member.min() <= 0:
        return float(per_member.min())
    if method == "auto":
        method = "enumerate" if m <= _ENUMERATE_MAX_MEMBERS else "flow"
    if method == "enumerate":
        if m > 22:
            raise ValueError("subset enumeration is limited to 22 members")
        # inside[X] = weight of voters whose support lies inside X (subset-sum transform), so the
        # weight supporting someone in S is total - inside[complement of S]
        inside = np.bincount(masks, weights=weights, minlength=1 << m)
        for i in range(m):
            view = inside.reshape(-1, 2, 1 << i)
            view[:, 1, :] += view[:, 0, :]
        subsets, count = _subsets(m)
        full = (1 << m) - 1
        cover = float(weights.sum()) - inside[full ^ subsets]
        return float((cover / count).min())
    if method == "flow":
        return _max_min_share_flow(masks, weights, m, tol)
    if method == "lp":
        return _max_min_share_lp(masks, weights, m, tol)
    raise ValueError(f"unknown method {method!r}")


def _rebalancing_reaches(w: np.ndarray, supf: np.ndarray, lam: float, tolf: float) -> bool:
    """Cheap certificate: proportional rebalancing (each voter splits its weight over its members in
    inverse proportion to what they already get) gives an allocation, hence a lower bound; whether
    it reaches ``lam`` (the best set ratio found so far, which is then the answer)."""
    share = w[:, None] * supf / supf.sum(axis=1, keepdims=True)
    for _ in range(30):
        pull = supf / np.maximum(share.sum(axis=0), tolf)[None, :]
        share = w[:, None] * pull / pull.sum(axis=1, keepdims=True)
    return bool(share.sum(axis=0).min() >= lam - 10 * tolf)


def _greedy_flow(sup: np.ndarray, w: np.ndarray, lam: float, tolf: float) -> np.ndarray:
    """A sparse greedy start: voters with few members first, each filling its currently least-filled
    member up to ``lam``."""
    k_n, m = sup.shape
    flow = np.zeros((k_n, m))
    level = [0.0] * m
    members_of = [np.flatnonzero(row).tolist() for row in sup]
    for k in np.argsort(sup.sum(axis=1), kind="stable").tolist():
        left = float(w[k])
        cand = members_of[k]
        while left > tolf:
            i = min(cand, key=level.__getitem__)
            room = lam - level[i]
            if room <= tolf:
                break  # the least-filled member is full, so all of them are
            give = min(left, room)
            flow[k, i] += give
            level[i] += give
            left -= give
    return flow


def _augmenting_path(
    flow: np.ndarray, w: np.ndarray, sup: np.ndarray, supf: np.ndarray, lam: float, inflow: np.ndarray, tolf: float
) -> tuple[list[int], np.ndarray]:
    """(a path of members, from one that a voter with spare weight supports to one below ``lam``,
    or [] when there is none; the members reached)."""
    m = sup.shape[1]
    spare = (w - flow.sum(axis=1)) > tolf
    reach = sup[spare].any(axis=0)
    deficit = lam - inflow
    adj = ((flow > tolf).T.astype(float) @ supf) > 0.5  # i -> j: a voter feeding i supports j
    prev = np.full(m, -1)
    frontier = list(np.flatnonzero(reach))
    seen = reach.copy()
    target = next((i for i in frontier if deficit[i] > tolf), -1)
    while target < 0 and frontier:
        nxt = []
        for i in frontier:
            for j in np.flatnonzero(adj[i] & ~seen):
                seen[j] = True
                prev[j] = i
                nxt.append(j)
                if deficit[j] > tolf:
                    target = j
                    break
            if target >= 0:
                break
        frontier = nxt
    if target < 0:
        return [], seen
    path = [int(target)]
    while prev[path[-1]] >= 0:
        path.append(int(prev[path[-1]]))
    path.reverse()
    return path, seen


def _augment(flow: np.ndarray, w: np.ndarray, sup: np.ndarray, path: list[int], deficit: float, tolf: float) -> None:
    """Push as much as the path allows (at most ``deficit``) along it, in place."""
    resid = w - flow.sum(axis=1)
    spare = resid > tolf
    amount = deficit
    k0 = int(np.argmax(np.where(sup[:, path[0]] & spare, resid, -1.0)))
    amount = min(amount, resid[k0])
    hops = []
    for src, dst in itertools.pairwise(path):
        k = int(np.argmax(np.where(sup[:, dst], flow[:, src], -1.0)))
        hops.append((k, src, dst))
        amount = min(amount, flow[k, src])
    flow[k0, path[0]] += amount
    for k, src, dst in hops:
        flow[k, src] -= amount
        flow[k, dst] += amount


def _max_min_share_flow(masks: np.ndarray, w: np.ndarray, m: int, tol: float) -> float:
    """Exact max–min share via Dinkelbach steps on min cuts of the voter→member flow network.

    ``lam`` is always the ratio of an actual member set (an upper bound); the flow either reaches it
    for every member (then it is the answer, up to ~1e-11 × total weight) or its min cut names a
    set with a smaller ratio, which becomes the next ``lam``.
    """
    k_n = len(masks)
    sup = ((masks[:, None] >> np.arange(m, dtype=np.int64)[None, :]) & 1).astype(bool)
    cover = w @ sup
    if cover.min() <= 0:
        return float(cover.min())
    supf = sup.astype(float)
    tolf = 1e-12 * max(float(w.sum()), 1.0)
    lam = float(min(cover.min(), w.sum() / m))
    if _rebalancing_reaches(w, supf, lam, tolf):
        return lam
    # exact: the greedy start, then augmenting paths; each min cut gives a smaller set ratio
    flow = _greedy_flow(sup, w, lam, tolf)
    inflow = flow.sum(axis=0)
    budget = 20 * (k_n + m)  # augmentations before giving up on the flow (then: the LP)
    while True:
        while True:  # augment until no path from a voter with spare weight to a member below lam
            budget -= 1
            if budget < 0:  # pragma: no cover - a safeguard against creeping float augmentations
                return _max_min_share_lp(masks, w, m, tol)
            path, seen = _augmenting_path(flow, w, sup, supf, lam, inflow, tolf)
            if not path:
                break
            _augment(flow, w, sup, path, lam - inflow[path[-1]], tolf)
            inflow = flow.sum(axis=0)
        if inflow.sum() >= m * lam - 10 * m * tolf:
            return lam
        unreached = ~seen
        new = float(w[sup[:, unreached].any(axis=1)].sum()) / int(unreached.sum())
        if new >= lam:
            return lam
        lam = new
        over = inflow > lam
        flow[:, over] *= lam / inflow[over]
        inflow = flow.sum(axis=0)


def _max_min_share_lp(masks: np.ndarray, weights: np.ndarray, m: int, tol: float) -> float:
    # variables: x[k, i] for every voter group k and member i it supports, then T; maximise T
    rows, cols = [], []
    for k, mk in enumerate(masks.tolist()):
        for i in _bits(mk):
            rows.append(k)
            cols.append(i)
    nx = len(rows)
    kk = len(masks)
    var = np.arange(nx)
    cap = sparse.coo_matrix((np.ones(nx), (np.array(rows), var)), shape=(kk, nx + 1))
    share = sparse.coo_matrix(
        (
            np.concatenate([-np.ones(nx), np.ones(m)]),
            (np.concatenate([np.array(cols), np.arange(m)]), np.concatenate([var, np.full(m, nx)])),
        ),
        shape=(m, nx + 1),
    )
    a_ub = sparse.vstack([cap, share]).tocsr()
    b_ub = np.concatenate([weights, np.zeros(m)])
    c = np.zeros(nx + 1)
    c[-1] = -1.0
    res = linprog(c, A_ub=a_ub, b_ub=b_ub, bounds=(0, None), method="highs")
    if res.status != 0:  # pragma: no cover - the LP is always feasible and bounded
        raise RuntimeError(f"vote-management LP failed: {res.message}")
    t_lp = -float(res.fun)
    # the optimal dual weights on the share constraints: their level sets contain a minimising S
    y = -np.asarray(res.ineqlin.marginals)[kk:]
    order = np.argsort(-y, kind="stable")
    best, subset = np.inf, 0
    for j, i in enumerate(order, start=1):
        subset |= 1 << int(i)
        best = min(best, _coverage(masks, weights, subset) / j)
    return best if best <= t_lp + max(tol, 1e-7 * max(t_lp, 1.0)) else t_lp


def max_min_share(profile: Mapping[Sequence[bool], float], method: str = "auto") -> float:
    """Strength of a vote management from a completed profile.

    ``profile`` maps a support pattern (one truthy entry per member: the voters rank that member
    above the candidate the management runs against) to the weight of such voters. ``method``:
    ``"enumerate"`` (all subsets via a subset-sum transform, ≤ 22 members), ``"flow"`` (exact
    augmenting-path / min-cut iteration), ``"lp"`` (HiGHS linear program; a cross-check),
    ``"auto"`` (enumerate up to 20 members, flow above).
    """
    patterns = [tuple(bool(v) for v in p) for p in profile]
    if not patterns:
        raise ValueError("empty profile")
    m = len(patterns[0])
    if m == 0 or any(len(p) != m for p in patterns):
        raise ValueError("all patterns must have the same, non-zero length")
    masks = np.array([sum(1 << i for i, v in enumerate(p) if v) for p in patterns], dtype=np.int64)
    weights = np.array([float(v) for v in profile.values()])
    if (weights < 0).any():
        raise ValueError("weights must be non-negative")
    return _max_min_share(masks, weights, m, _REL_TOL * max(weights.sum(), 1.0), method)


def _index_set(candidates: list[str], names: Iterable[str], what: str) -> list[int]:
    out = []
    for c in names:
        if c not in candidates:
            raise ValueError(f"unknown {what} {c!r}")
        out.append(candidates.index(c))
    return out


def vote_management_strength(
    candidates: Sequence[str],
    scores: np.ndarray,
    members: Iterable[str],
    against: str,
    weights: Sequence[float] | None = None,
) -> float:
    """Strength of the vote management for the set ``members`` against ``against`` (completed)."""
    candidates, arr, w = _validate(candidates, scores, weights)
    idx = _index_set(candidates, members, "member")
    (g,) = _index_set(candidates, [against], "candidate")
    if not idx:
        raise ValueError("the vote management needs at least one member")
    if g in idx:
        raise ValueError(f"{against!r} is both a member and the candidate run against")
    return _Profile(candidates, arr, w).strength(_mask(idx), g)


def proportional_completion(
    candidates: Sequence[str],
    scores: np.ndarray,
    members: Sequence[str],
    against: str,
    weights: Sequence[float] | None = None,
) -> dict[tuple[bool, ...], float]:
    """Completed profile: support pattern over ``members`` (in the given order) → weight.

    Every voter ends up in a pattern without indifference; the weights sum to the total weight.
    """
    candidates, arr, w = _validate(candidates, scores, weights)
    idx = _index_set(candidates, members, "member")
    (g,) = _index_set(candidates, [against], "candidate")
    if g in idx or len(set(idx)) != len(idx) or not idx:
        raise ValueError("members must be distinct, non-empty and exclude the candidate run against")
    prof = _Profile(candidates, arr, w)
    masks, weights_ = prof.support_profile(_mask(idx), g)
    out: dict[tuple[bool, ...], float] = {}
    covered = 0.0
    for m, wt in zip(masks.tolist(), weights_.tolist()):
        key = tuple(bool(m >> i & 1) for i in idx)
        out[key] = out.get(key, 0.0) + wt
        covered += wt
    none = tuple(False for _ in idx)
    if prof.total - covered > 0:
        out[none] = out.get(none, 0.0) + prof.total - covered
    return out


# ----------------------------------------------------------------------------------------------
# Beatpaths
# ----------------------------------------------------------------------------------------------


def _widest_paths(links: np.ndarray) -> np.ndarray:
    p = np.array(links, dtype=float)
    np.fill_diagonal(p, 0.0)
    for k in range(len(p)):
        p = np.maximum(p, np.minimum(p[:, k][:, None], p[k, :][None, :]))
        np.fill_diagonal(p, 0.0)
    return p


def _link_graph(strengths: np.ndarray, links: str) -> np.ndarray:
    if links == "all":
        return strengths
    if links == "winning":
        return np.where(strengths > strengths.T, strengths, 0.0)
    raise ValueError(f"links must be 'all' or 'winning', got {links!r}")


def _unbeaten(p: np.ndarray, tol: float) -> np.ndarray:
    beaten = np.asarray((p.T > p + tol).any(axis=1))  # i is beaten when some j has p[j, i] > p[i, j]
    return ~beaten


# ----------------------------------------------------------------------------------------------
# Schulze proportional ranking
# ----------------------------------------------------------------------------------------------


@dataclass
class PlaceResult:
    """How one place was filled. Matrices are indexed like :attr:`remaining`."""

    place: int  # 1-based
    winner: str
    remaining: list[str]  # unplaced candidates competing for this place
    strengths: np.ndarray  # strengths[i, j]: vote management of placed ∪ {remaining[i]} vs remaining[j]
    paths: np.ndarray  # widest-path strengths over the links used
    tied: list[str]  # potential winners of the place (winner first); several = a tie
    still_tied: list[str]  # those the place-1 relation could not separate (empty unless exact tie)
    decided_by: str  # "beatpath", "place-1 relation" or "tiebreak"

    @property
    def tie_broken(self) -> bool:
        return self.decided_by != "beatpath"

    def as_dict(self) -> dict:
        return {
            "place": self.place,
            "winner": self.winner,
            "remaining": list(self.remaining),
            "strengths": self.strengths.tolist(),
            "paths": self.paths.tolist(),
            "tied": list(self.tied),
            "still_tied": list(self.still_tied),
            "decided_by": self.decided_by,
        }


@dataclass
class SPRResult:
    """Outcome of a Schulze proportional ranking."""

    candidates: list[str]
    order: list[str]  # best first
    ranks: dict[str, int]  # 1-based; shared only where the method ties (see module docstring)
    places: list[PlaceResult] = field(default_factory=list)
    links: str = "all"

    @property
    def ties(self) -> list[list[str]]:
        """Places whose beatpath relation tied several potential winners (winner first)."""
        return [p.tied for p in self.places if p.tie_broken]

    @property
    def exact_ties(self) -> list[list[str]]:
        """Ties that only the final tie-break (mean score, name) could resolve."""
        return [p.still_tied for p in self.places if p.decided_by == "tiebreak"]

    def as_dict(self) -> dict:
        return {
            "method": "schulze-proportional-ranking",
            "links": self.links,
            "order": list(self.order),
            "ranks": dict(self.ranks),
            "candidates": list(self.candidates),
            "places": [p.as_dict() for p in self.places],
        }


def _mean_scores(scores: np.ndarray) -> np.ndarray:
    with np.errstate(all="ignore"):
        means = np.array([np.nanmean(col) if np.isfinite(col).any() else np.nan for col in scores.T])
    return np.nan_to_num(means, nan=-np.inf)


def schulze_proportional(
    candidates: Sequence[str],
    scores: np.ndarray,
    weights: Sequence[float] | None = None,
    tiebreak: Sequence[float] | None = None,
    links: str = "all",
) -> SPRResult:
    """Schulze proportional ranking of ``candidates`` from (ballots × candidates) ``scores``.

    Same conventions as :func:`semloc.experiments.stats.schulze`: higher score = better, NaN = no
    result (below all results), equal scores = no preference, ``weights`` = voters per ballot.
    ``tiebreak`` (one value per candidate, higher first) replaces the mean score in the tie-break.
    """
    candidates, arr, w = _validate(candidates, scores, weights)
    _link_graph(np.zeros((1, 1)), links)  # validate early
    n = len(candidates)
    prof = _Profile(candidates, arr, w)
    tb = _mean_scores(arr) if tiebreak is None else np.asarray(tiebreak, dtype=float)
    if tb.shape != (n,):
        raise ValueError(f"{tb.size} tiebreak values for {n} candidates")

    placed: list[int] = []
    placed_mask = 0
    places: list[PlaceResult] = []
    first_paths: np.ndarray | None = None  # place-1 path relation, for tie-breaks
    for place in range(1, n + 1):
        remaining = [i for i in range(n) if not placed_mask >> i & 1]
        r = len(remaining)
        strengths = np.zeros((r, r))
        for a, x in enumerate(remaining):
            base = placed_mask | (1 << x)
            for b, y in enumerate(remaining):
                if a != b:
                    strengths[a, b] = prof.strength(base, y)
        paths = _widest_paths(_link_graph(strengths, links))
        if first_paths is None:
            first_paths = paths
        unbeaten = _unbeaten(paths, prof.tol)
        if not unbeaten.any():  # only possible through rounding at the tolerance edge
            beaten_by = (paths.T > paths + prof.tol).sum(axis=1)
            unbeaten = beaten_by == beaten_by.min()
        tied = [remaining[a] for a in np.flatnonzero(unbeaten)]
        # among tied potential winners: those no other tied one beats in the place-1 relation
        still = [i for i in tied if not any(first_paths[j, i] > first_paths[i, j] + prof.tol for j in tied if j != i)]
        still = still or tied
        still.sort(key=lambda i: (-tb[i], candidates[i]))
        winner = still[0]
        decided_by = "beatpath" if len(tied) == 1 else ("place-1 relation" if len(still) == 1 else "tiebreak")
        places.append(
            PlaceResult(
                place=place,
                winner=candidates[winner],
                remaining=[candidates[i] for i in remaining],
                strengths=strengths,
                paths=paths,
                tied=[candidates[i] for i in still] + [candidates[i] for i in tied if i not in still],
                still_tied=[candidates[i] for i in still] if len(still) > 1 else [],
                decided_by=decided_by,
            )
        )
        placed.append(winner)
        placed_mask |= 1 << winner

    order = [candidates[i] for i in placed]
    ranks: dict[str, int] = {}
    for k, pl in enumerate(places):
        if k > 0 and pl.winner in places[k - 1].still_tied:
            ranks[pl.winner] = ranks[places[k - 1].winner]
        else:
            ranks[pl.winner] = k + 1
    return SPRResult(candidates, order, ranks, places, links)


# ----------------------------------------------------------------------------------------------
# Schulze STV (small elections; shares the vote-management machinery)
# ----------------------------------------------------------------------------------------------


@dataclass
class STVResult:
    candidates: list[str]
    seats: int
    winners: list[str]  # the chosen winning set (candidate order)
    winning_sets: list[list[str]]  # all potential winning sets (several = tie, first one chosen)
    sets: list[tuple[str, ...]]  # the outcomes compared, indexing the matrices below
    strengths: np.ndarray  # strengths[X, Y]: link from outcome X to outcome Y (0 = no link)
    paths: np.ndarray


def schulze_stv(
    candidates: Sequence[str],
    scores: np.ndarray,
    seats: int,
    weights: Sequence[float] | None = None,
    links: str = "all",
    max_outcomes: int = 5000,
) -> STVResult:
    """Schulze STV: the ``seats``-member set that no other set beats in the beatpath sense.

    Two outcomes are linked when they differ in one candidate; the link from ``X`` to ``Y`` has the
    strength of the vote management for ``X`` against the candidate that ``Y`` has and ``X`` lacks.
    All ``C choose seats`` outcomes are enumerated, so this is for small elections only.
    """
    candidates, arr, w = _validate(candidates, scores, weights)
    n = len(candidates)
    if not 1 <= seats < n:
        raise ValueError(f"seats must be between 1 and {n - 1}, got {seats}")
    if math.comb(n, seats) > max_outcomes:
        raise ValueError(f"{math.comb(n, seats)} outcomes exceed max_outcomes={max_outcomes}")
    prof = _Profile(candidates, arr, w)
    sets = [tuple(s) for s in itertools.combinations(range(n), seats)]
    index = {s: i for i, s in enumerate(sets)}
    strengths = np.zeros((len(sets), len(sets)))
    for bigger in itertools.combinations(range(n), seats + 1):
        for out in bigger:
            x = tuple(c for c in bigger if c != out)
            s = prof.strength(_mask(x), out)
            for other in bigger:
                if other != out:
                    y = tuple(c for c in bigger if c != other)
                    strengths[index[x], index[y]] = s
    paths = _widest_paths(_link_graph(strengths, links))
    unbeaten = np.flatnonzero(_unbeaten(paths, prof.tol))
    winning = [[candidates[c] for c in sets[i]] for i in unbeaten]
    return STVResult(
        candidates,
        seats,
        list(winning[0]),
        winning,
        [tuple(candidates[c] for c in s) for s in sets],
        strengths,
        paths,
    )
