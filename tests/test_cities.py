"""``semloc experiment cities`` end to end on two tiny cities: the rendered tiny benchmark (seed 0, an
existing folder) and a second one (seed 1) that the driver renders; a subset of every study from
benchmarks/cities/claims-tiny.yaml, a resumed second invocation through the CLI that computes nothing,
and the pooled table with a row per claim."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from semloc.config import read_yaml

REPO = Path(__file__).resolve().parents[1]
TINY_FILE = REPO / "benchmarks" / "cities" / "claims-tiny.yaml"

pytestmark = pytest.mark.slow


def _second_city(tmp_path_factory) -> Path:
    """Seed 1's folder: kept next to SEMLOC_TEST_TINY's benchmark between sessions, else rendered anew."""
    keep = os.environ.get("SEMLOC_TEST_TINY")
    return Path(keep).parent / (Path(keep).name + "-seed1") if keep else tmp_path_factory.mktemp("city") / "tiny1"


def _snapshot(out: Path) -> dict[Path, int]:
    """Every stage marker and run record under ``out`` with its modification time."""
    files = list(out.glob("cities/*/work/*/*/stage.json")) + list(out.glob("cities/*/*/configs/*/run-*/result.json"))
    files += list(out.glob("cities/*/sweep/points/*/result.json"))
    return {p: p.stat().st_mtime_ns for p in files}


@pytest.fixture(scope="module")
def cities_study(tiny_benchmark, tmp_path_factory) -> dict:
    from semloc.cli import main
    from semloc.experiments.cities import load_cities, run_cities

    root = tmp_path_factory.mktemp("cities")
    data = read_yaml(TINY_FILE)
    data["cities"] = [
        {"name": "tiny0", "dataset": str(tiny_benchmark)},
        {"name": "tiny1", "dataset": str(_second_city(tmp_path_factory)), "synth_preset": "tiny", "seed": 1},
    ]
    data["filtering"] = {"variants": ["none", "query-drop"]}
    data["masking"] = {"groups": "h"}
    data["sweep"] = {"static_levels": [1.0, 0.3], "dynamic_levels": [1.0, 0.0], "runs": 1}
    data["noise"]["levels"] = data["noise"]["levels"][:1]
    data["claims"]["sweep_levels"] = [1.0, 0.3]
    path = root / "cities.yaml"
    path.write_text(json.dumps(data))  # JSON is YAML
    out = root / "out"
    first = run_cities(load_cities(path), TINY_FILE.parent, out, progress=False)
    before = _snapshot(out)
    code = main(["-q", "experiment", "cities", str(path), "--output", str(out), "--report"])
    invocations = [json.loads(line) for line in (out / "invocations.jsonl").read_text().splitlines()]
    return {"out": out, "first": first, "before": before, "after": _snapshot(out), "code": code, "inv": invocations}


def test_first_invocation_renders_the_missing_city_and_runs_every_study(cities_study):
    first = cities_study["inv"][0]["cities"]
    assert [c["city"]["name"] for c in first] == ["tiny0", "tiny1"]
    assert first[0]["city"]["rendered_now"] is False  # an existing folder
    assert first[1]["city"]["synth_seed"] == 1 and (Path(first[1]["city"]["dataset"]) / "dataset.json").exists()
    for c in first:
        studies = c["studies"]
        assert set(studies) == {"filtering", "masking", "sweep", "noise"}
        assert all(not s["failed"] for s in studies.values()), studies
        assert studies["filtering"]["computed"] == 2 and studies["masking"]["computed"] == 2
        assert studies["sweep"]["computed"] == 4 and studies["noise"]["computed"] == 2
    if not os.environ.get("SEMLOC_TEST_TINY"):  # a kept second city is rendered once, in an earlier session
        assert first[1]["city"]["rendered_now"] is True


def test_second_invocation_computes_nothing(cities_study):
    """The CLI rerun reads every run and sweep point back: no stage marker and no record is new or rewritten."""
    assert cities_study["code"] == 0
    second = cities_study["inv"][1]["cities"]
    for c in second:
        assert c["city"]["rendered_now"] is False
        for study, s in c["studies"].items():
            assert s["computed"] == 0 and s["read_back"] > 0, (c["city"]["name"], study, s)
    assert cities_study["before"] and cities_study["after"] == cities_study["before"]


def _recall(out: Path, city: str, study: str, label: str) -> list[float]:
    """A run's recall [%] over all its queries, from its result.json's per-condition recall (independent
    of the pooling)."""
    (path,) = (out / "cities" / city / study / "configs").glob(f"{label}-*/run-0/result.json")
    rec = json.loads(path.read_text())
    counts = {c: sum(q["condition"] == c for q in rec["queries"]) for c in rec["recall"]}
    n = len(rec["queries"])
    return [sum(rec["recall"][c][k] * counts[c] for c in counts) / n for k in range(len(rec["thresholds"]))]


def test_pooled_table_has_a_row_per_claim_with_real_p_values(cities_study):
    out = cities_study["out"]
    pooled = json.loads((out / "pooled.json").read_text())
    assert [c["id"] for c in pooled["claims"]] == ["filtering", "masking", "sweep", "noise"]
    assert pooled["cities"] == ["tiny0", "tiny1"]
    for claim in pooled["claims"]:
        for row in claim["rows"]:
            if row["name"] in ("v vs none", "n vs none"):  # the test masks h only
                assert row["pooled"]["n_queries"] == 0 and row["pooled"]["verdict"] == "no data"
                continue
            s = row["pooled"]
            assert s["n_queries"] == 40 and set(s["cities"]) == {"tiny0", "tiny1"}, row["name"]
            assert all(0 < m["p"] <= m["p_holm"] <= 1 for m in s["mcnemar"])
            assert 0 < s["wilcoxon"]["p_holm"] <= 1
            assert s["verdict"] in ("holds", "does not hold", "inconclusive")
            assert set(row["cities"]) == {"tiny0", "tiny1"} and row["cities"]["tiny1"]["n_queries"] == 20
    md = (out / "claims.md").read_text()
    for row in ("query-drop vs none", "h vs none", "static030-dynamic000 vs static030-dynamic100", "query-drop@mild"):
        assert row in md
    assert "Holm-adjusted" in md and "Dynamic share" in md and "Compute time" in md


def test_pooled_recall_is_the_cities_recall(cities_study):
    """The pooled baseline recall is the query-weighted mean of each city's own evaluation."""
    out = cities_study["out"]
    pooled = json.loads((out / "pooled.json").read_text())
    row = pooled["claims"][0]["rows"][0]
    assert row["name"] == "query-drop vs none"
    per_city = [_recall(out, c, "filtering", "none") for c in ("tiny0", "tiny1")]
    expected = [(a + b) / 2 for a, b in zip(*per_city)]  # 20 queries each
    assert row["pooled"]["baseline_recall"] == pytest.approx(expected)
    cond = [_recall(out, c, "filtering", "query-drop") for c in ("tiny0", "tiny1")]
    assert row["pooled"]["effect"] == pytest.approx([(a + b) / 2 - e for a, b, e in zip(*cond, expected)])


def test_sweep_rows_carry_per_query_errors_and_timings(cities_study):
    out = cities_study["out"]
    for city in ("tiny0", "tiny1"):
        row = json.loads(
            (out / "cities" / city / "sweep" / "points" / "static030-dynamic000-run0" / "result.json").read_text()
        )
        assert len(row["queries"]) == 20 and "stage.localization" in row["timings"]
        found = sum(q["t_err"] is not None and q["t_err"] <= 5.0 and q["r_err"] <= 10.0 for q in row["queries"])
        assert found / 20 == pytest.approx(row["recall"]["all"]["5m,10deg"])
        timings = json.loads((out / "cities" / city / "timings.json").read_text())
        assert timings["sweep"]["runs"] == 4 and timings["filtering"]["stages_s"]["features"] > 0
        share = json.loads((out / "cities" / city / "city.json").read_text())["dynamic_share"]
        assert 0 < share["dynamic"] < share["total"]


def test_report_has_the_pooled_section_and_gallery(cities_study):
    page = (cities_study["out"] / "report" / "index.html").read_text()
    assert "Thesis claim → semloc" in page and "Per city" in page and "Failure gallery" in page
    assert "query-drop vs none" in page and "tiny1" in page
    pooled = json.loads((cities_study["out"] / "pooled.json").read_text())
    shown = sum(
        len(r["discordant"][k])
        for c in pooled["claims"]
        for r in c["rows"]
        if "discordant" in r
        for k in r["discordant"]
    )
    assert page.count("<div class='thumb'>") == shown
    assert len(list((cities_study["out"] / "report" / "gallery").glob("*.jpg"))) == len(
        {
            (e["city"], e["query"])
            for c in pooled["claims"]
            for r in c["rows"]
            if "discordant" in r
            for k in r["discordant"]
            for e in r["discordant"][k]
        }
    )
