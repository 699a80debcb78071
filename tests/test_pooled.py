"""The pooled per-claim statistics (semloc.experiments.pooled) on constructed per-query outcomes whose
McNemar, Holm and verdicts can be computed by hand; the cities file's checks."""

from __future__ import annotations

import math

import pytest

from semloc.config import ConfigError, load_config
from semloc.experiments.cities_config import CitiesConfig, ClaimsConfig
from semloc.experiments.claims import Claim, ClaimRow, thesis_claims
from semloc.experiments.pooled import (
    FAILS,
    HOLDS,
    INCONCLUSIVE,
    NO_DATA,
    claim_result,
    claims_markdown,
    pair,
    pooled_claims,
    resolution,
    verdict,
)
from semloc.experiments.records import DEFAULT_THRESHOLDS, QueryOutcome, RunRecord

FINE = (0.1, 1.0)  # within every default threshold (0.25 m, 2° / 0.5 m, 5° / 5 m, 10°)
LOST = (math.inf, math.inf)  # not localized


def record(label: str, seed: int, errors: dict[str, tuple[float, float]], condition: str = "day") -> RunRecord:
    queries = [QueryOutcome(n, condition, t, r) for n, (t, r) in sorted(errors.items())]
    return RunRecord(label, label, seed, {}, {}, list(DEFAULT_THRESHOLDS), queries)


def city(n: int, gained: int, prefix: str, seeds=(0,), condition: str = "day") -> dict[str, list[RunRecord]]:
    """``n`` queries; the baseline ("none") loses the first ``gained`` of them, "query-drop" localizes
    every one, "reference-drop" equals the baseline."""
    names = [f"{prefix}/q{i:02d}.png" for i in range(n)]
    base = {q: (LOST if i < gained else FINE) for i, q in enumerate(names)}
    full = dict.fromkeys(names, FINE)
    return {
        "none": [record("none", s, base, condition) for s in seeds],
        "query-drop": [record("query-drop", s, full, condition) for s in seeds],
        "reference-drop": [record("reference-drop", s, base, condition) for s in seeds],
    }


CLAIM = Claim(
    "filtering",
    "filtering",
    "filtering helps",
    "§10",
    "",
    [ClaimRow("query-drop", "none", "+", [0.2, 0.2, 0.0]), ClaimRow("reference-drop", "none", "+", None)],
)


@pytest.fixture()
def two_cities():
    return {"A": city(10, 5, "a"), "B": city(6, 3, "b", condition="night")}


def test_pooled_mcnemar_holm_and_verdicts_by_hand(two_cities):
    """8 discordant queries, all the condition's: exact two-sided McNemar p = 2 / 2^8 = 1/128 at each
    threshold. Holm over 2 rows × 3 thresholds: the three 1/128 become 6/128, 5/128, 4/128 and the
    running maximum makes all three 6/128 = 0.046875 < 0.05: query-drop holds; reference-drop (no
    discordant query, p = 1) is inconclusive."""
    res = claim_result(CLAIM, two_cities, DEFAULT_THRESHOLDS, ClaimsConfig())
    qd, rd = res["rows"][0]["pooled"], res["rows"][1]["pooled"]
    assert qd["n_queries"] == 16 and qd["runs"] == 1
    assert qd["recall"] == [100.0] * 3 and qd["baseline_recall"] == [50.0] * 3
    assert qd["effect"] == pytest.approx([50.0] * 3)
    for m in qd["mcnemar"]:
        assert (m["a_only"], m["b_only"]) == (8, 0)
        assert m["p"] == pytest.approx(1 / 128)
        assert m["p_holm"] == pytest.approx(6 / 128)
    assert [m["p_holm"] for m in rd["mcnemar"]] == [1.0, 1.0, 1.0]
    assert qd["verdict"] == HOLDS and rd["verdict"] == INCONCLUSIVE
    # position errors: 8 queries 0.1 m against the 100 m cap, the rest equal
    assert qd["wilcoxon"]["n"] == 8 and qd["wilcoxon"]["p"] < 0.05
    assert qd["wilcoxon"]["median_diff_m"] == pytest.approx((0.1 - 100.0) / 2)  # half the queries gain
    # bootstrap CI of a difference that is 1 for half the queries and 0 for the rest
    for lo, hi in qd["ci"]:
        assert 20.0 < lo < 50.0 < hi < 80.0


def test_per_city_and_per_condition_have_their_own_holm_family(two_cities):
    """City A: 5 discordant → p = 2/32 = 0.0625, Holm ×6 = 0.375: not significant on its own."""
    res = claim_result(CLAIM, two_cities, DEFAULT_THRESHOLDS, ClaimsConfig())
    a = res["rows"][0]["cities"]["A"]
    assert a["n_queries"] == 10 and a["mcnemar"][0]["p"] == pytest.approx(0.0625)
    assert a["mcnemar"][0]["p_holm"] == pytest.approx(0.375)
    assert a["verdict"] == INCONCLUSIVE
    # B's queries are the night ones: the per-condition split is the per-city split here
    night = res["rows"][0]["conditions"]["night"]
    assert night["n_queries"] == 6 and night["mcnemar"][0]["p"] == pytest.approx(2 / 8)


def test_runs_pair_by_seed_and_the_largest_p_counts():
    """Seed 0: 4 discordant (p = 2/16), seed 1: 8 (p = 1/128): the reported p is 0.125 (every run
    must agree), the counts are summed, and the effect is the mean over the runs."""
    names = [f"q{i}" for i in range(10)]
    base0 = {q: (LOST if i < 4 else FINE) for i, q in enumerate(names)}
    base1 = {q: (LOST if i < 8 else FINE) for i, q in enumerate(names)}
    full = dict.fromkeys(names, FINE)
    recs = {
        "A": {
            "none": [record("none", 0, base0), record("none", 1, base1), record("none", 7, base1)],
            "query-drop": [record("query-drop", 0, full), record("query-drop", 1, full)],
        }
    }
    p = pair(recs, CLAIM.rows[0], DEFAULT_THRESHOLDS)
    assert p is not None and p.success_a.shape == (10, 2, 3)  # seed 7 has no partner
    res = claim_result(Claim("f", "f", "", "", "", [CLAIM.rows[0]]), recs, DEFAULT_THRESHOLDS, ClaimsConfig())
    s = res["rows"][0]["pooled"]
    assert s["mcnemar"][0]["p"] == pytest.approx(0.125)
    assert (s["mcnemar"][0]["a_only"], s["mcnemar"][0]["b_only"]) == (12, 0)
    assert s["effect"][0] == pytest.approx(60.0)  # (40 + 80) / 2 points


def test_pairing_keeps_common_queries_and_cities_with_both_labels():
    recs = {
        "A": {
            "none": [record("none", 0, {"x": FINE, "y": LOST, "only-none": FINE})],
            "query-drop": [record("query-drop", 0, {"x": FINE, "y": FINE})],
        },
        "B": {"none": [record("none", 0, {"z": FINE})]},  # no condition runs: left out
    }
    p = pair(recs, CLAIM.rows[0], DEFAULT_THRESHOLDS, cap=50.0)
    assert p is not None and p.names == ["x", "y"] and p.cities == ["A", "A"]
    assert p.error_b[:, 0].tolist() == [0.1, 50.0]
    assert pair(recs, ClaimRow("both-drop", "none", "+"), DEFAULT_THRESHOLDS) is None


def _stats(effect, ci, p_holm, n=500):
    return {"n_queries": n, "effect": effect, "ci": ci, "mcnemar": [{"p": p, "p_holm": p} for p in p_holm]}


def test_verdict_rule():
    """n = 500 paired queries: the resolution 300 / n = 0.6 points widens every CI to at least ±0.6."""
    assert resolution(500) == pytest.approx(0.6)
    plus = ClaimRow("c", "b", "+", [2.0, 1.0, 0.0])
    # significant in the thesis's direction
    assert verdict(_stats([3, 1, 0], [[1, 5], [-1, 3], [0, 0]], [0.01, 0.5, 1]), plus, 0.05, 2.0) == HOLDS
    # significant the other way at one threshold, even with a gain at another
    assert verdict(_stats([3, -2, 0], [[1, 5], [-4, -1], [0, 0]], [0.01, 0.02, 1]), plus, 0.05, 2.0) == FAILS
    # nothing significant, but the CIs rule out the thesis's +2 and +1 (upper bounds 1.5 and 0.5 → 0.6)
    assert verdict(_stats([0, 0, 0], [[-1, 1.5], [-1, 0.5], [-2, 2]], [1, 1, 1]), plus, 0.05, 2.0) == FAILS
    # ... not with 250 queries: the resolution 1.2 reaches the thesis's +1
    assert (
        verdict(_stats([0, 0, 0], [[-1, 1.5], [-1, 0.5], [-2, 2]], [1, 1, 1], n=250), plus, 0.05, 2.0) == INCONCLUSIVE
    )
    # ... nor when one CI reaches the thesis's effect
    assert verdict(_stats([0, 0, 0], [[-1, 2.5], [-1, 0.5], [-2, 2]], [1, 1, 1]), plus, 0.05, 2.0) == INCONCLUSIVE
    # queries that never disagree ([0, 0] CIs) cannot rule out +0.2 with 500 queries, can with 2000
    aachen = ClaimRow("c", "b", "+", [0.2, 0.2, 0.0])
    assert verdict(_stats([0, 0, 0], [[0, 0]] * 3, [1, 1, 1]), aachen, 0.05, 2.0) == INCONCLUSIVE
    assert verdict(_stats([0, 0, 0], [[0, 0]] * 3, [1, 1, 1], n=2000), aachen, 0.05, 2.0) == FAILS
    # without a thesis effect only significance decides
    assert verdict(_stats([0, 0, 0], [[-1, 0.1]] * 3, [1, 1, 1]), ClaimRow("c", "b", "+"), 0.05, 2.0) == INCONCLUSIVE
    minus = ClaimRow("n", "none", "-", [-1.1, -0.5, -0.3])
    assert verdict(_stats([-3, -1, 0], [[-5, -1], [-2, 0], [0, 0]], [0.001, 1, 1]), minus, 0.05, 2.0) == HOLDS
    assert verdict(_stats([3, 0, 0], [[1, 5], [-1, 1], [0, 0]], [0.001, 1, 1]), minus, 0.05, 2.0) == FAILS
    # "at least as good": CI lower bounds within the margin, nothing significantly worse
    geq = ClaimRow("h", "none", ">=", [0.0, 0.1, 0.0])
    assert verdict(_stats([0, 0, 0], [[-1.9, 1], [-1, 1], [0, 0]], [1, 1, 1]), geq, 0.05, 2.0) == HOLDS
    assert verdict(_stats([0, 0, 0], [[-2.5, 1], [-1, 1], [0, 0]], [1, 1, 1]), geq, 0.05, 2.0) == INCONCLUSIVE
    # 20 queries, none lost: the bootstrap says [0, +15], the resolution (15 points) says not shown
    assert verdict(_stats([5, 5, 5], [[0, 15]] * 3, [1, 1, 1], n=20), geq, 0.05, 2.0) == INCONCLUSIVE
    assert verdict(_stats([-3, 0, 0], [[-5, -1], [-1, 1], [0, 0]], [0.01, 1, 1]), geq, 0.05, 2.0) == FAILS
    assert verdict({"n_queries": 0}, plus, 0.05, 2.0) == NO_DATA


def test_pooled_claims_table_has_a_row_per_claim_row(two_cities):
    conf = load_config(
        CitiesConfig,
        {
            "cities": [{"name": "A", "dataset": "a"}, {"name": "B", "dataset": "b"}],
            "studies": ["filtering", "masking"],
            "filtering": {"variants": ["none", "query-drop", "reference-drop"]},
            "claims": {"bootstrap": {"n_resamples": 200}},
        },
    )
    claims = thesis_claims(conf)
    assert [c.id for c in claims] == ["filtering", "masking"]
    pooled = pooled_claims(claims, {"filtering": two_cities}, conf.claims)
    assert pooled["cities"] == ["A", "B"]
    rows = {r["name"]: r["pooled"] for c in pooled["claims"] for r in c["rows"]}
    assert rows["query-drop vs none"]["verdict"] == HOLDS
    assert rows["h vs none"]["n_queries"] == 0 and rows["h vs none"]["verdict"] == NO_DATA  # masking never ran
    md = claims_markdown(pooled)
    assert "| query-drop vs none (16 queries × 1 runs)" in md and "**holds**" in md
    assert "| h vs none | — |" in md and "no data" in md
    assert "Holm-adjusted" in md  # the verdict rule is stated
    wins = pooled["claims"][0]["rows"][0]["discordant"]["wins"]
    assert len(wins) == 6 and {w["city"] for w in wins} <= {"A", "B"}
    assert all(w["error"] == pytest.approx(0.1) and w["baseline_error"] == 100.0 for w in wins)


def test_bootstrap_is_seeded():
    recs = {"A": city(13, 5, "a"), "B": city(7, 2, "b")}
    conf = {"bootstrap": {"n_resamples": 50}}
    a = claim_result(CLAIM, recs, DEFAULT_THRESHOLDS, load_config(ClaimsConfig, conf))
    b = claim_result(CLAIM, recs, DEFAULT_THRESHOLDS, load_config(ClaimsConfig, conf))
    c = claim_result(CLAIM, recs, DEFAULT_THRESHOLDS, load_config(ClaimsConfig, conf, ["bootstrap.seed=5"]))
    assert a["rows"][0]["pooled"]["ci"] == b["rows"][0]["pooled"]["ci"]
    assert a["rows"][0]["pooled"]["ci"] != c["rows"][0]["pooled"]["ci"]


@pytest.mark.parametrize(
    "data, message",
    [
        ({}, "cities: the file names no city"),
        ({"cities": [{"name": "a", "dataset": "x"}, {"name": "a", "dataset": "y"}]}, "names must be unique"),
        ({"cities": [{"name": "a", "dataset": "x", "seed": 3}]}, "synth_preset"),
        ({"cities": [{"name": "a"}]}, "names no dataset"),
        ({"cities": [{"name": "a", "dataset": "x"}], "studies": ["maskin"]}, "studies: use some of"),
        ({"cities": [{"name": "a", "dataset": "x"}], "noise": {"variants": ["none"]}}, "noise.variants"),
        ({"cities": [{"name": "a", "dataset": "x"}], "filtering": {"variants": ["query-drop"]}}, "needs 'none'"),
        ({"cities": [{"name": "a", "dataset": "x"}], "filtering": {"variants": ["none", "side-drop"]}}, "side-drop"),
        ({"cities": [{"name": "a", "dataset": "x"}], "claims": {"alpha": 2}}, "claims.alpha"),
    ],
)
def test_cities_file_errors_name_the_key(data, message):
    with pytest.raises((ConfigError, ValueError), match=message):
        load_config(CitiesConfig, data)


def test_pooled_only_on_a_folder_without_runs_is_one_line_and_writes_nothing(tmp_path, capsys, caplog):
    """``--pooled-only`` pointed at the wrong (empty) folder: exit 2, one line naming the folder, and
    no folder or file created (it used to end in a ValueError traceback after writing cities.yaml)."""
    from semloc.cli import main

    cities = tmp_path / "cities.yaml"
    cities.write_text("cities:\n  - {name: a, dataset: nowhere}\n")
    out = tmp_path / "study"
    assert main(["experiment", "cities", str(cities), "--output", str(out), "--pooled-only"]) == 2
    errors = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert len(errors) == 1 and "\n" not in errors[0]
    assert str(out) in errors[0] and "no finished runs to pool" in errors[0]
    assert not out.exists()


def test_gallery_shows_the_query_with_its_dynamic_pixels_tinted(tmp_path):
    """A query the condition wins: its picture (person pixels, labelId 24, tinted magenta) and the
    position error with and without filtering."""
    import cv2
    import numpy as np

    from semloc.report.pooled import THUMB_WIDTH, gallery_html

    (tmp_path / "images" / "seq").mkdir(parents=True)
    (tmp_path / "labels" / "seq").mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "images" / "seq" / "q.png"), np.full((60, 80, 3), 100, np.uint8))
    labels = np.zeros((60, 80), np.uint8)
    labels[10:30, 20:40] = 24  # person
    cv2.imwrite(str(tmp_path / "labels" / "seq" / "q.png"), labels)
    win = {"city": "A", "query": "seq/q.png", "condition": "night", "seed": 0, "error": 0.1, "baseline_error": 100.0}
    pooled = {
        "thresholds": [[0.25, 2.0], [5.0, 10.0]],
        "threshold_labels": ["0.25m,2deg", "5m,10deg"],
        "error_cap": 100.0,
        "city_info": {
            "A": {"artifacts": {"image_dir": str(tmp_path / "images"), "label_dir": str(tmp_path / "labels")}}
        },
        "claims": [
            {
                "rows": [
                    {
                        "name": "query-drop vs none",
                        "condition": "query-drop",
                        "baseline": "none",
                        "discordant": {"wins": [win], "losses": []},
                    }
                ]
            }
        ],
    }
    page = gallery_html(pooled, tmp_path / "report")
    assert "gallery/A_seq_q.png.jpg" in page and "query-drop: 0.1 m; none: not localized" in page
    assert "at 0.25m,2deg" in page
    thumb = cv2.imread(str(tmp_path / "report" / "gallery" / "A_seq_q.png.jpg"))
    assert thumb.shape == (60 * THUMB_WIDTH // 80, THUMB_WIDTH, 3)
    s = THUMB_WIDTH / 80
    inside = thumb[int(20 * s), int(30 * s)].astype(int)  # BGR, half magenta (230, 0, 230)
    outside = thumb[int(50 * s), int(70 * s)].astype(int)
    assert np.abs(inside - [165, 50, 165]).max() <= 6 and np.abs(outside - 100).max() <= 3
