"""Schulze proportional ranking (and the Schulze STV machinery under it).

Checked against Schulze's published examples (orders, winning sets, a vote-management strength),
against the single-winner implementation in ``semloc.experiments.stats``, and against numbers
derived by hand in the docstrings.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from semloc.experiments.schulze_pr import (
    max_min_share,
    proportional_completion,
    schulze_proportional,
    schulze_stv,
    scores_from_orders,
    vote_management_strength,
)
from semloc.experiments.stats import pairwise_preferences, schulze, strongest_paths


def _parse(lines: str) -> tuple[list[float], list[list[str]]]:
    """``"count: A > B > C"`` lines → counts and orders (unlisted candidates rank last, tied)."""
    counts, orders = [], []
    for line in lines.strip().splitlines():
        n, order = line.split(":")
        counts.append(float(n))
        orders.append([c.strip() for c in order.split(">")])
    return counts, orders


def _profile(orders_with_counts, candidates):
    counts = [n for n, _ in orders_with_counts]
    return scores_from_orders(candidates, [list(o) for _, o in orders_with_counts]), counts


# ----------------------------------------------------------------------------------------------
# 1. Published examples
# ----------------------------------------------------------------------------------------------

# Schulze, "Free Riding and Vote Management under Proportional Representation by the Single
# Transferable Vote" (schulze2.pdf), section 6.2: the proportional-ranking example, 504 voters.
SPR_504 = [
    (6, "adbce"),
    (12, "adecb"),
    (72, "adebc"),
    (6, "aebdc"),
    (30, "bdcea"),
    (48, "beadc"),
    (24, "bedca"),
    (168, "caebd"),
    (108, "dbeca"),
    (30, "eabdc"),
]


def test_published_proportional_ranking_504_voters():
    """Schulze (schulze2.pdf) §6.2: the proportional ranking is e, c, a, b, d.

    Hand check of two place-2 links (e placed): {e, c} against a is supported by the voters ranking
    e or c above a — {e, c}: 30 + 24 + 108 = 162, {e}: 48 + 30 = 78, {c}: 168 — so the share is
    min(f{e} = 240, f{c} = 330, f{e, c} / 2 = 408 / 2) = 204. {e, a} against c: {a}: 6, {a, e}:
    12 + 72 + 6 + 48 + 30 = 168, {e}: 24 + 108 = 132, so min(174, 300, 306 / 2) = 153.
    """
    s, w = _profile(SPR_504, list("abcde"))
    res = schulze_proportional(list("abcde"), s, w)
    assert res.order == list("ecabd")
    assert res.ranks == {"e": 1, "c": 2, "a": 3, "b": 4, "d": 5}
    assert all(p.decided_by == "beatpath" for p in res.places)
    first = res.places[0]  # strict ballots: place-1 links are the plain pairwise counts
    assert np.array_equal(first.strengths, pairwise_preferences(s, w))
    second = res.places[1]
    assert second.remaining == list("abcd")
    assert second.strengths[2, 0] == pytest.approx(204.0, abs=1e-9)  # {e, c} vs a
    assert second.strengths[0, 2] == pytest.approx(153.0, abs=1e-9)  # {e, a} vs c


# Schulze, "Implementing the Schulze STV Method" (schulze3), data set A34: 63 truncated ballots over
# 14 candidates (unlisted candidates are tied last), with its published proportional ranking.
A34 = """
1: I > H > D > E
1: I > L > A > N > D > J
1: N > A > B > J > E > G > K > M > C > D > L
1: B > G > J > F
1: G > F
1: G > K > J > A > E > F > N > B > H > D > L > C
1: G > H > J > F > L > N > D > K
1: K > D > J > C > M > H > N > B > L > G > F > A
1: K > C > G > J > D > M > B > A > F > N > H > L
1: K > A > M > L > I > J > F > E > D > C > B > G
1: K > N > L > J > A > F > G > H > D
1: N > C > D > E > L > M > F > I
1: B > C > K > G > H > N > I > M
1: C > B > G > K > F > E > N > A > L > H > D > J
1: C > H > L > A > M > B > N > D > K > J > G > F
1: C > K > D > E > H > L > J > M
1: C > K > J > M > D > A > B > E > N > L > G > H > F
1: E > B > A > H > L > J
1: E > D > A > B > F > L > J > H > M > N > C > G
1: E > H > F > G > J > L > A > D > K
1: B > F > H > D > E > J > L > N > G > A > K > C
1: B > F > N > J > D > A > H > M > E > L
1: F > B > J > H > G > K > L > A > N > C
1: F > N > H > D > E > L > A
1: F > K > N > G > A > M > H > B > C > J > L > D > E > I
1: E > J > M > L > B > F > D > K > G > A > H
1: J > H > M > D > A > G > N > K > F > L > E > B > C
1: M > H > L > E > N > D
1: M > L > H > D
1: M > J > F > D > N > H > K > C > A > G > B > L > E
1: M > J > F > D > N > H > K > C > A > G > B > L > E
1: N > L > M > J > E > D > F > B > K > H > G > A > C > I
1: N > H > J > B > A > L > K > F > E > G > C > D
1: N > L > B > E > H > J > A > K > F > M > D > C
1: E > H > N > B > L > F > D
1: E > L > F > B > A > D > G > J > K > I > H > C > N > M
1: E > H > N > B > L > D > F
1: J > L > H > M > C > G > F > E > D > K > N > A
1: J > B > N > L > H > F > E > K > M > A > D > C > G > I
1: B > E > L > M > N > H > A > G > J > K > C > F
1: L > J > M > D > A > K > N > F
1: L > J > F > M > K > C > B > A > D > N > H
1: J > A > H > K > G > F > D > M > C > N > B > L > E > I
1: J > B > H > A > D > E > K
1: J > N > A > D > E > H > L > F > M > B > C > G > I > K
1: B > J > A > E > N > D > G > I > L > C > F
1: A > L > B > J > K > M > C > D > F > G > H > N
1: A > G > F > J > K > B > I > D > H > L
1: A > B > M > D > C > J > I > E > K > L > N > H > F > G
1: E > D > L > J > B
1: J > D > A > F > H > N > K > L > M > B > G > C
1: J > D > A > B > N > E > F > M > H > L
1: B > D > E > A > I > J > L > N
1: B > D > J > M > N > A > E > K > L > G > C > H > F
1: D > H > L > E > B > J
1: D > J > M > I > E > L > H > B > A > N > K > G > F > C
1: D > J > A > N > K > F > B > E > H > G > M > L
1: H > J > E > A > F > G > K > D > N > M > C > L > B > I
1: H > N > M > K > G > L > D > J > A > C > B > F
1: H > J > N > D > A > K > F > E > L > G > B
1: H > J > E > F > K > G > C > L > M > D
1: H > F > G > E > K > M > C
1: B
"""
LETTERS14 = list("ABCDEFGHIJKLMN")


def test_published_proportional_ranking_a34_with_truncated_ballots():
    """Schulze3 (A34): J B H E N K L M C A D F G I.

    Most ballots are truncated, so the result depends on proportional completion (treating the
    indifferences as "no support" or as "support" gives other orders). Several places have two or
    three potential winners with equal path strengths; the place-1 relation separates them all, as
    in Schulze's program, so no exact tie (shared rank) remains. With only winning links in the
    beatpaths the published order is *not* reproduced — evidence for the all-links reading.
    """
    counts, orders = _parse(A34)
    s = scores_from_orders(LETTERS14, orders)
    res = schulze_proportional(LETTERS14, s, counts)
    assert "".join(res.order) == "JBHENKLMCADFGI"
    assert res.ranks == {c: i + 1 for i, c in enumerate(res.order)}
    assert res.exact_ties == []
    assert [p.decided_by for p in res.places].count("place-1 relation") == 5
    assert res.places[3].tied == ["E", "L"]  # place 4: equal paths, E beats L at place 1
    winning = schulze_proportional(LETTERS14, s, counts, links="winning")
    assert "".join(winning.order) != "JBHENKLMCADFGI"


# schulze2.pdf §5.5 (p. 38): Schulze STV, 600 voters, 3 seats → {a, d, e}.
STV_600 = [
    (60, "abcde"),
    (45, "acebd"),
    (30, "adbec"),
    (15, "aedcb"),
    (12, "baedc"),
    (48, "bcdea"),
    (39, "bdace"),
    (21, "becad"),
    (27, "cadbe"),
    (9, "cbaed"),
    (51, "cdeab"),
    (33, "cebda"),
    (42, "daceb"),
    (18, "dbeca"),
    (6, "dcbae"),
    (54, "deabc"),
    (57, "eabcd"),
    (36, "ebdac"),
    (24, "ecadb"),
    (3, "edcba"),
]

# Schulze3 data set A04: 2 seats → {A, I} (truncated ballots again).
A04 = """
1: A > B
1: A > B > F
1: A > B > I
1: A > C > N
1: A > H > B
1: A > I > B > H
1: A > I > L > M
2: B > A
1: B > E > I > A > J > K
1: C > F > I
1: C > F > M > I
1: C > I > F > K
1: C > I > K
1: C > I > K > J > N > G > H > M
1: D > E > C > K > I
1: D > F > I > K > C
1: D > H > F > M > N > K > A > B > C > E > I > J > L > G
1: E > F > B > M
1: E > I > N > K > H > C > L > J > A > B > G > F > M > D
1: E > J > I > N > F
1: F > A > I > E > C > K
1: F > I > K
1: F > I > K > C > B > A
1: G > I > H
1: G > I > J
1: G > K > I > F > E > H > A > C > L > D > M > B > N > J
1: H > M > K
3: I > K
1: I > K > F
1: I > K > F > E > A
1: I > K > F > E > C
1: I > K > H > E > A > B > F
1: I > M > F > N > J > B
1: J > E > I
1: K > H > E > I > L
1: K > I > A > G > J > C > F > H > M > B > E > N > L > D
1: K > I > F > A > M > N > L > J > H > G > E > D > C > B
1: K > N > E
1: L > N > E
1: M > I > B > F > J > E > H
"""


def test_published_schulze_stv_winning_sets():
    """Schulze STV on published elections: schulze2 §5.5 → {a, d, e}; schulze3 A04 → {A, I}."""
    s, w = _profile(STV_600, list("abcde"))
    res = schulze_stv(list("abcde"), s, 3, w)
    assert res.winning_sets == [["a", "d", "e"]]
    counts, orders = _parse(A04)
    res = schulze_stv(LETTERS14, scores_from_orders(LETTERS14, orders), 2, counts)
    assert res.winning_sets == [["A", "I"]]


def test_schulze_stv_andrea_brad_carter_links_by_hand():
    """The two-seat Schulze STV example (Andrea / Brad / Carter; Wikipedia "Schulze STV") → {A, B}.

    Ballots: 12 A>B>C, 26 + 12 A>C>B, 13 C>A>B, 27 B (A, C unranked). Links, derived by hand:
    {A,B}→{A,C} = strength of {A,B} against C: supports {A,B}: 12, {A}: 38, {B}: 27, so
    min(50, 39, 77/2) = 38.5. {A,C}→{A,B} = {A,C} against B: {A}: 12, {A,C}: 51, so
    min(63, 51, 63/2) = 31.5. {B,C}→{A,B} = {B,C} against A: the 27 B-voters are indifferent
    between C and A; 13 of the 63 voters who separate C from A prefer C, so 27·13/63 of them
    support C as well: {B}: 27·50/63, {B,C}: 27·13/63, {C}: 13, so min(27, 130/7, 40/2) = 130/7.
    """
    names = ["Andrea", "Brad", "Carter"]
    ballots = [
        (12, ["Andrea", "Brad", "Carter"]),
        (26, ["Andrea", "Carter", "Brad"]),
        (12, ["Andrea", "Carter", "Brad"]),
        (13, ["Carter", "Andrea", "Brad"]),
        (27, ["Brad"]),
    ]
    s, w = _profile(ballots, names)
    res = schulze_stv(names, s, 2, w)
    assert res.winning_sets == [["Andrea", "Brad"]]
    ab, ac, bc = (res.sets.index(x) for x in [("Andrea", "Brad"), ("Andrea", "Carter"), ("Brad", "Carter")])
    assert res.strengths[ab, ac] == pytest.approx(38.5, abs=1e-12)
    assert res.strengths[ac, ab] == pytest.approx(31.5, abs=1e-12)
    assert res.strengths[bc, ab] == pytest.approx(130 / 7, abs=1e-12)
    assert vote_management_strength(names, s, ["Brad", "Carter"], "Andrea", w) == pytest.approx(130 / 7)
    completed = proportional_completion(names, s, ["Brad", "Carter"], "Andrea", w)
    assert completed[(True, True)] == pytest.approx(27 * 13 / 63)
    assert completed[(True, False)] == pytest.approx(27 * 50 / 63)
    assert completed[(False, True)] == pytest.approx(13)
    assert completed[(False, False)] == pytest.approx(50)
    assert sum(completed.values()) == pytest.approx(90)


# Schulze, calcul02 ("the calculation of the strengths of the vote managements"): a completed
# profile of four members (1 = the voters rank that member above the excluded candidate).
CALCUL02 = {
    (1, 1, 1, 1): 36.597383,
    (1, 1, 1, 3): 5.481150,
    (1, 1, 3, 1): 13.27913,
    (1, 1, 3, 3): 4.859413,
    (1, 3, 1, 1): 35.425375,
    (1, 3, 1, 3): 5.490934,
    (1, 3, 3, 1): 22.855333,
    (1, 3, 3, 3): 19.835570,
    (3, 1, 1, 1): 22.928716,
    (3, 1, 1, 3): 5.538309,
    (3, 1, 3, 1): 13.130227,
    (3, 1, 3, 3): 6.056291,
    (3, 3, 1, 1): 23.992772,
    (3, 3, 1, 3): 16.699207,
    (3, 3, 3, 1): 98.165759,
    (3, 3, 3, 3): 129.66443,
}


def test_published_vote_management_strength_calcul02():
    """calcul02: the strength of this vote management is 77.38994 (to the digits given there).

    By hand: the minimum over member subsets S of (weight supporting someone in S) / |S| is
    attained by the first three members — every pattern except (3,3,3,1) and (3,3,3,3) supports one
    of them: (460 − 98.165759 − 129.66443) / 3 = 77.3899367 (the next best, all four members, gives
    82.58).
    """
    profile = {tuple(v == 1 for v in k): w for k, w in CALCUL02.items()}
    by_hand = (sum(CALCUL02.values()) - CALCUL02[(3, 3, 3, 1)] - CALCUL02[(3, 3, 3, 3)]) / 3
    for method in ("enumerate", "flow", "lp"):
        assert max_min_share(profile, method=method) == pytest.approx(77.389937, abs=5e-7)
    assert max_min_share(profile) == pytest.approx(by_hand, abs=1e-12)


def test_max_min_share_methods_agree_on_random_profiles():
    rng = np.random.default_rng(3)
    for _ in range(60):
        m = int(rng.integers(2, 9))
        k = int(rng.integers(1, 40))
        pats = rng.random((k, m)) < rng.uniform(0.1, 0.9)
        profile: dict[tuple, float] = {}
        for row in pats:
            key = tuple(bool(v) for v in row)
            profile[key] = profile.get(key, 0.0) + float(rng.integers(1, 5))
        exact = max_min_share(profile, method="enumerate")
        assert max_min_share(profile, method="flow") == pytest.approx(exact, rel=1e-9, abs=1e-9)
        assert max_min_share(profile, method="lp") == pytest.approx(exact, rel=1e-7, abs=1e-7)


# ----------------------------------------------------------------------------------------------
# 2. Place 1 and the single-winner Schulze method
# ----------------------------------------------------------------------------------------------


def _random_profile(rng, ballots, cands, ties: bool):
    if ties:
        s = rng.integers(0, 3, size=(ballots, cands)).astype(float)
        s[rng.random(s.shape) < 0.2] = np.nan
    else:
        s = np.array([rng.permutation(cands) for _ in range(ballots)], dtype=float)
    return s, rng.integers(1, 6, size=ballots).astype(float)


def _winners(p: np.ndarray) -> set[int]:
    return {i for i in range(len(p)) if not any(p[j, i] > p[i, j] + 1e-9 for j in range(len(p)))}


def test_place_one_is_the_schulze_winner_on_strict_ballots():
    """Without ties the place-1 links are the pairwise counts ``d`` and the potential winners of
    place 1 are exactly the rank-1 candidates of ``stats.schulze`` (all links and winning links
    give the same relation here)."""
    rng = np.random.default_rng(7)
    for _trial in range(40):
        n = int(rng.integers(3, 7))
        s, w = _random_profile(rng, int(rng.integers(3, 16)), n, ties=False)
        names = [f"c{i}" for i in range(n)]
        res = schulze_proportional(names, s, w)
        ref = schulze(names, s, w)
        first = res.places[0]
        assert np.array_equal(first.strengths, ref.d)
        assert set(first.tied) == {c for c, r in ref.ranks.items() if r == 1}
        if len(first.tied) == 1:
            assert res.order[0] == ref.order[0]


def test_place_one_with_ties_and_nan_uses_completed_pairwise_strengths():
    """With ties/NaN, proportional completion turns ``d[x, y]`` into ``N d[x, y] / (d[x, y] +
    d[y, x])`` (``N/2`` when nobody separates x and y); place 1 is the Schulze winner of those."""
    rng = np.random.default_rng(8)
    for _trial in range(40):
        n = int(rng.integers(3, 7))
        s, w = _random_profile(rng, int(rng.integers(2, 14)), n, ties=True)
        names = [f"c{i}" for i in range(n)]
        d = pairwise_preferences(s, w)
        both = d + d.T
        completed = np.where(both > 0, w.sum() * d / np.where(both > 0, both, 1), w.sum() / 2)
        np.fill_diagonal(completed, 0)
        res = schulze_proportional(names, s, w)
        assert np.allclose(res.places[0].strengths, completed, rtol=0, atol=1e-9)
        assert {names.index(c) for c in res.places[0].tied} == _winners(strongest_paths(completed))
        winning = schulze_proportional(names, s, w, links="winning")  # same relation at place 1
        assert set(winning.places[0].tied) == set(res.places[0].tied)


def test_place_one_can_differ_from_winning_votes_when_ballots_tie():
    """3 voters b=c>a, 5 voters a=c>b, 4 voters b>a>c.

    Winning votes: b→a 7, c→b 5, a→c 4 — a cycle whose weakest link is a→c, so c wins
    (``stats.schulze``). Completed (ratio) strengths with N = 12: b→a 7, a→c 12·4/7 = 6.86,
    c→b 12·5/9 = 6.67 — now c→b is the weakest link and b wins place 1.
    """
    s = np.array([[0, 1, 1], [2, 0, 2], [1, 2, 0]], dtype=float)
    w = [3, 5, 4]
    assert schulze(list("abc"), s, w).order[0] == "c"
    res = schulze_proportional(list("abc"), s, w)
    assert res.order[0] == "b" and res.places[0].decided_by == "beatpath"
    L = res.places[0].strengths
    assert L[0, 2] == pytest.approx(48 / 7) and L[2, 1] == pytest.approx(20 / 3) and L[1, 0] == 7


# ----------------------------------------------------------------------------------------------
# 3. Small cases, unanimity, weights
# ----------------------------------------------------------------------------------------------


def test_two_candidates_follow_the_majority():
    s = np.array([[1, 0], [0, 1], [1, 0], [0.5, 0.5]])  # the last ballot is indifferent
    res = schulze_proportional(["x", "y"], s)
    assert res.order == ["x", "y"] and res.ranks == {"x": 1, "y": 2}
    assert res.places[0].strengths[0, 1] == pytest.approx(4 * 2 / 3)  # 2 of 3 separating voters
    assert schulze_proportional(["x", "y"], s, [1, 3, 1, 1]).order == ["y", "x"]
    tie = schulze_proportional(["x", "y"], np.array([[1, 0], [0, 1]]))
    assert tie.ranks == {"x": 1, "y": 1} and tie.exact_ties == [["x", "y"]]
    # a NaN (no result) loses against any result
    assert schulze_proportional(["x", "y"], np.array([[np.nan, 3.0]])).order == ["y", "x"]


def test_unanimous_profiles_give_the_common_order():
    order = list("dbeac")
    s = scores_from_orders(list("abcde"), [order] * 4)
    res = schulze_proportional(list("abcde"), s)
    assert res.order == order and res.ranks == {c: i + 1 for i, c in enumerate(order)}
    single = scores_from_orders(list("ABC"), [["A", "B", "C"]])  # a single voter's order
    assert schulze_proportional(list("ABC"), single).order == ["A", "B", "C"]


def test_weights_act_like_repeated_ballots():
    rng = np.random.default_rng(12)
    for trial in range(6):
        n = int(rng.integers(3, 6))
        s, w = _random_profile(rng, int(rng.integers(2, 7)), n, ties=bool(trial % 2))
        names = [f"m{i}" for i in range(n)]
        weighted = schulze_proportional(names, s, w)
        repeated = schulze_proportional(names, np.repeat(s, w.astype(int), axis=0))
        assert weighted.order == repeated.order and weighted.ranks == repeated.ranks
        for a, b in zip(weighted.places, repeated.places):
            assert np.allclose(a.strengths, b.strengths, atol=1e-9)
        scaled = schulze_proportional(names, s, 2.5 * w)  # only proportions matter
        assert scaled.order == weighted.order
        assert np.allclose(scaled.places[1].strengths, 2.5 * weighted.places[1].strengths)
    s = np.array([[3.0, 2.0, 1.0], [1.0, 2.0, 3.0]])  # zero weight = the ballot is absent
    assert schulze_proportional(list("abc"), s, [1, 0]).order == list("abc")


def test_exact_ties_share_ranks_and_are_reported():
    s = np.full((3, 4), 50.0)  # every ballot indifferent between everyone
    res = schulze_proportional(list("dcba"), s)
    assert res.order == list("abcd")  # equal means → names
    assert set(res.ranks.values()) == {1}
    assert all(p.decided_by == "tiebreak" for p in res.places[:-1])
    res = schulze_proportional(list("dcba"), s, tiebreak=[4, 3, 2, 1])
    assert res.order == list("dcba")


# ----------------------------------------------------------------------------------------------
# 4. Proportionality
# ----------------------------------------------------------------------------------------------


def test_minority_favourite_is_placed_earlier_than_by_beatpath():
    """60 voters A>B>C>D, 40 voters D>C>B>A.

    Beatpath: A, B, C, D (each beats the later ones 60–40). SPR, place 2 (A placed):
    {A,B} against D is supported only by the 60 (both members), so min(60, 60, 60/2) = 30, while
    {A,D} against B has the 60 for A and the 40 for D: min(60, 40, 100/2) = 40. Likewise
    L[D,C] = 40 > L[C,D] = 30 and L[C,B] = 40 > L[B,C] = 30, so D takes place 2 — the 40 % faction
    gets its favourite in second place. Place 3 ({A,D} placed): {A,D,B} against C: {A,B}: 60,
    {D}: 40 → min over subsets = 60/2 = 30; {A,D,C} against B: {A}: 60, {D,C}: 40 → 40/2 = 20;
    so B precedes C: A, D, B, C.
    """
    s, w = _profile([(60, "ABCD"), (40, "DCBA")], list("ABCD"))
    assert schulze(list("ABCD"), s, w).order == list("ABCD")
    res = schulze_proportional(list("ABCD"), s, w)
    assert res.order == list("ADBC")
    p2 = res.places[1]
    idx = {c: i for i, c in enumerate(p2.remaining)}
    L = p2.strengths
    assert (L[idx["D"], idx["B"]], L[idx["B"], idx["D"]]) == (40, 30)
    assert (L[idx["D"], idx["C"]], L[idx["C"], idx["D"]]) == (40, 30)
    assert (L[idx["C"], idx["B"]], L[idx["B"], idx["C"]]) == (40, 30)
    p3 = res.places[2]
    assert p3.remaining == ["B", "C"]
    assert p3.strengths.tolist() == [[0, 30], [20, 0]]


# ----------------------------------------------------------------------------------------------
# 5. Bad input, speed
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "candidates, scores, weights, message",
    [
        ([], np.zeros((2, 0)), None, "no candidates"),
        (["a", "a"], np.zeros((2, 2)), None, "unique"),
        (["a", "b"], np.zeros(2), None, "ballots, candidates"),
        (["a", "b"], np.zeros((2, 3)), None, "does not match"),
        (["a", "b"], np.zeros((0, 2)), None, "no ballots"),
        (["a", "b"], np.array([[1.0, np.inf]]), None, "finite"),
        (["a", "b"], np.zeros((2, 2)), [1.0], "weights for"),
        (["a", "b"], np.zeros((2, 2)), [1.0, -1.0], "non-negative"),
        (["a", "b"], np.zeros((2, 2)), [1.0, np.nan], "non-negative"),
        (["a", "b"], np.zeros((2, 2)), [0.0, 0.0], "total weight"),
    ],
)
def test_bad_input_raises(candidates, scores, weights, message):
    with pytest.raises(ValueError, match=message):
        schulze_proportional(candidates, scores, weights)


def test_bad_options_raise():
    s = np.eye(3)
    with pytest.raises(ValueError, match="links"):
        schulze_proportional(list("abc"), s, links="margins")
    with pytest.raises(ValueError, match="tiebreak"):
        schulze_proportional(list("abc"), s, tiebreak=[1, 2])
    with pytest.raises(ValueError, match="seats"):
        schulze_stv(list("abc"), s, 3)
    with pytest.raises(ValueError, match="both a member"):
        vote_management_strength(list("abc"), s, ["a", "b"], "a")
    with pytest.raises(ValueError, match="unknown"):
        vote_management_strength(list("abc"), s, ["a", "z"], "c")
    with pytest.raises(ValueError, match="unknown candidate"):
        scores_from_orders(list("ab"), [["a", "q"]])
    with pytest.raises(ValueError, match="empty"):
        max_min_share({})


def test_sixteen_candidates_forty_ballots_is_fast():
    rng = np.random.default_rng(21)
    s = rng.integers(0, 6, size=(40, 16)).astype(float)
    s[rng.random(s.shape) < 0.15] = np.nan
    start = time.process_time()
    res = schulze_proportional([f"m{i:02d}" for i in range(16)], s)
    assert time.process_time() - start < 5.0  # CPU seconds; about 0.2 s on an idle core
    assert sorted(res.order) == sorted(res.candidates) and len(res.places) == 16
