"""Experiment sweeps on the real pipeline and the tiny benchmark: shared stages, kill + resume,
ranking, significance, combined results."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from semloc.config import ConfigError
from semloc.experiments.analysis import COMBINED_ID
from semloc.experiments.config import ExperimentConfig
from semloc.experiments.records import QueryOutcome, RunRecord, load_record
from semloc.experiments.sweep import expand, load_experiment, make_label


def test_expand_grid_and_explicit_configurations():
    exp = load_experiment(
        {
            "grid": {"features.max_keypoints": [512, 1024], "matching.match_threshold": [0.1, 0.2]},
            "configurations": [
                {"name": "day-tuned", "set": {"features.resize_max": 1600, "features.resize_force": True}}
            ],
            "include_base": True,
        }
    )
    configs = expand(exp, {"features": {"max_keypoints": 2048, "resize_max": 1024}})
    assert [c.label for c in configs][:2] == ["base", "max_keypoints=512,match_threshold=0.1"]
    assert len(configs) == 1 + 4 + 1
    tuned = configs[-1]
    assert tuned.pipeline_config["features"] == {"max_keypoints": 2048, "resize_max": 1600, "resize_force": True}
    assert len({c.config_id for c in configs}) == len(configs)
    # an id is the label plus the content hash: another base gives other ids
    other = expand(exp, {"features": {"max_keypoints": 4096}})
    assert configs[0].config_id != other[0].config_id
    assert make_label({"semantics.mask_groups": ["human", "vehicle"]}) == "mask_groups=human+vehicle"


def test_experiment_file_errors_name_the_key():
    with pytest.raises(ConfigError, match="grid.features.max_keypoints"):
        load_experiment({"grid": {"features.max_keypoints": []}})
    with pytest.raises(ConfigError, match="runs"):
        load_experiment({"runs": 0})
    with pytest.raises(ConfigError, match="identical"):
        expand(
            load_experiment({"configurations": [{"name": "a", "set": {"x": 1}}, {"name": "b", "set": {"x": 1}}]}), {}
        )


def test_record_roundtrip_and_thresholds(tmp_path):
    rec = RunRecord(
        "c-1",
        "c",
        3,
        {"k": 1},
        {},
        [(0.25, 2.0), (0.1, None)],
        [QueryOutcome("a.png", "day", 0.2, 1.0), QueryOutcome("b.png", "night", float("inf"), float("inf"), True)],
    )
    back = load_record(rec.save(tmp_path / "r.json"))
    assert back.thresholds == [(0.25, 2.0), (0.1, None)]
    assert back.queries[1].t_err == float("inf") and back.queries[1].fallback
    assert back.recall("day") == [100.0, 0.0]  # 0.2 m fails the translation-only 0.1 m threshold


def test_analysis_is_a_record_that_round_trips_through_analysis_json(tmp_path):
    from semloc.evaluation import Threshold
    from semloc.experiments.analysis import Analysis, analyze, write_analysis

    thresholds = [Threshold(0.25, 2.0), Threshold(5.0)]

    def record(cid: str, seed: int, errors: list[float]) -> RunRecord:
        queries = [QueryOutcome(f"{c}{i}.png", c, e, 1.0) for i, e in enumerate(errors) for c in ("day", "night")]
        return RunRecord(cid, cid, seed, {"k": cid}, {"k": cid}, thresholds, queries)

    records = [record("good", s, [0.1, 0.2, 0.3]) for s in (0, 1)] + [record("bad", s, [0.1, 9.0, 9.0]) for s in (0, 1)]
    analysis = analyze(records, n_resamples=50)
    assert isinstance(analysis, Analysis) and analysis.winner == "good"
    assert analysis.threshold_list() == thresholds and analysis.threshold_labels == ["0.25m,2deg", "5m"]
    analysis.experiment = "toy"
    path, _ = write_analysis(tmp_path, analysis, "toy")
    back = Analysis.load(path)
    assert back == json.loads(path.read_text()) and back.winner == analysis.winner and back.experiment == "toy"
    assert back.configs["good"]["recall"] == analysis.configs["good"]["recall"]


def test_sweep_reuses_features_resumes_after_kill_and_ranks(killed_experiment):
    k = killed_experiment
    folder, resumed = k["folder"], k["resumed"]
    assert k["killed_returncode"] == -9
    n_total = 4 * 2
    assert 1 <= len(k["before"]) < n_total, "the kill should interrupt the sweep"
    # resume: finished runs are not redone (files untouched), the rest are computed
    assert len(resumed.skipped) == len(k["before"])
    assert len(resumed.ran) == n_total - len(k["before"])
    assert not resumed.failed
    for path, mtime in k["before"].items():
        assert path.stat().st_mtime_ns == mtime
    # features extracted once for all configurations and seeds (only matcher and RANSAC vary)
    assert len(list((folder / "work" / "features").glob("*/stage.json"))) == 1
    computed = [
        load_record(p).artifacts["computed_stages"].split(",") for p in folder.glob("configs/*/run-*/result.json")
    ]
    assert sum("features" in c for c in computed) == 1
    # a RANSAC-only change reuses the query matches: 2 matchers -> 2 query-matching stages
    assert len(list((folder / "work" / "query_matches").glob("*/stage.json"))) == 2
    assert sum("query_matches" in c for c in computed) == 2
    record = load_record(next(folder.glob("configs/*/run-*/result.json")))
    assert all("retrieval_hit" in q.extra and "num_inliers" in q.extra for q in record.queries)
    kp = json.loads(Path(record.artifacts["keypoint_stats"]).read_text())
    assert 0 < kp["query: total"] <= 512 and 0 < kp["reference: total"] <= 512  # max_keypoints: 512
    # the ranking covers every configuration
    a = k["analysis"]
    assert sorted(a["ranking"]["order"]) == sorted(a["configs"])
    assert len(a["configs"]) == 4
    for _cid, s in a["configs"].items():
        assert set(s["recall"]) == {"day", "night"}
        for c in s["recall"].values():
            assert len(c["runs"]) == 2
            for mean, ci in zip(c["mean"], c["ci"]):
                assert ci["low"] <= mean + 1e-9 and mean <= ci["high"] + 1e-9
    comps = a["significance"]["comparisons"]
    assert len(comps) == 3 and all("wilcoxon" in c and c["mcnemar"] for c in comps)
    # combined: best per condition, marked, with a merged submission of every query
    assert a["combined"]["combined_from"].keys() == {"day", "night"}
    assert a["ranking_with_combined"] and COMBINED_ID in a["ranking_with_combined"]["order"]
    sources = json.loads((folder / "combined" / "sources.json").read_text())
    assert "optimistic" in sources["note"]
    from semloc.datasets import load_dataset

    wanted = {q.name for q in load_dataset(k["dataset"]).queries if q.condition in ("day", "night")}
    lines = [ln for ln in (folder / "combined" / "poses.txt").read_text().split("\n") if ln.strip()]
    assert sorted(ln.split()[0] for ln in lines) == sorted(wanted)
    assert "Combined (best per condition)" in (folder / "summary.md").read_text()


def test_rerun_is_a_no_op(killed_experiment):
    from semloc.experiments.sweep import run_experiment

    again = run_experiment(killed_experiment["exp"], killed_experiment["folder"], progress=False)
    assert not again.ran and len(again.skipped) == 8


def test_changed_base_config_is_not_reused(killed_experiment, tmp_path):
    """A record made with another config (fingerprint mismatch) is recomputed, not trusted."""
    from semloc.experiments.sweep import _finished

    path = next(killed_experiment["folder"].glob("configs/*/run-*/result.json"))
    assert _finished(path, load_record(path).fingerprint) is not None
    assert _finished(path, "another-config") is None


def test_cli_analyze(killed_experiment, capsys):
    from semloc.cli import main

    assert main(["-q", "experiment", "analyze", str(killed_experiment["folder"])]) == 0
    out = capsys.readouterr().out
    assert "| Rank | Method |" in out and "ratio_threshold" in out


def test_experiment_config_defaults():
    exp = ExperimentConfig(runs=3)
    assert exp.run_seeds() == [0, 1, 2]
    assert ExperimentConfig(seeds=[5, 7]).run_seeds() == [5, 7]


def test_typo_in_a_varied_key_fails_before_anything_runs(tmp_path):
    from semloc.experiments.sweep import run_experiment

    exp = load_experiment({"dataset": str(tmp_path / "missing"), "grid": {"features.max_keypoint": [512]}})
    with pytest.raises(ConfigError, match="features.max_keypoint"):
        run_experiment(exp, tmp_path / "exp", progress=False)
    assert not (tmp_path / "exp" / "configs").exists()
