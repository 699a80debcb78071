"""Semantic experiments: Table 8.1 masking table, robustness-sweep CSV/plots, and (on the tiny
benchmark) filtering end to end."""

from __future__ import annotations

import csv
import io

import numpy as np

from semloc.experiments.filtering_sweep import plot_sweep, point_name, sweep_csv
from semloc.experiments.masking_study import format_masking_table, masking_csv, masking_experiment, masking_rows
from semloc.experiments.records import QueryOutcome, RunRecord

THRESHOLDS = [(0.25, 2.0), (0.5, 5.0), (5.0, 10.0)]


def _record(label: str, seed: int, errors: list[float]) -> RunRecord:
    queries = [QueryOutcome(f"q{i}", "day", e, e, False) for i, e in enumerate(errors)]
    return RunRecord(label, label, seed, {}, {}, THRESHOLDS, queries)


def test_masking_experiment_and_table():
    exp = masking_experiment("data/x", {"features": {"max_keypoints": 256}}, runs=2)
    names = [c.name for c in exp.configurations]
    assert names[0] == "none" and len(names) == 16 and len(set(names)) == 16
    assert exp.configurations[-1].set == {"semantics.mask_groups": ["human", "vehicle", "sky", "nature"]}
    assert exp.base["semantics"]["segmentation"]["provider"] == "labels" and exp.runs == 2
    assert exp.preset == "" and masking_experiment("data/x", preset="synth-small").preset == "synth-small"
    records = [
        _record("none", 0, [0.1, 0.4, 9.0]),
        _record("none", 1, [0.1, 3.0, 9.0]),
        _record("h", 0, [0.1, 0.1, 1.0]),
        _record("h", 1, [0.1, 0.1, 9.0]),
        _record("n", 0, [9.0, 9.0, 9.0]),
    ]
    rows = masking_rows(records)
    assert [r["groups"] for r in rows] == ["h", "none", "n"]
    np.testing.assert_allclose(rows[0]["mean"], [200 / 3, 200 / 3, 100 * 5 / 6])
    np.testing.assert_allclose(rows[1]["mean"], [100 / 3, 50.0, 200 / 3])
    assert rows[0]["seeds"] == [0, 1] and rows[2]["runs"] == 1
    table = format_masking_table(rows, "all queries")
    assert "| h | 66.7 / 66.7 / 83.3 | 2 |" in table
    parsed = list(csv.DictReader(io.StringIO(masking_csv(rows))))
    assert parsed[1]["groups"] == "none" and parsed[1]["seeds"] == "0 1"
    assert float(parsed[1]["recall_0.5m,5deg"]) == 50.0


def test_sweep_csv_and_plots(tmp_path):
    labels = ["0.1m", "0.2m", "0.5m"]
    records = []
    for dyn in (1.0, 0.0):
        for static in (1.0, 0.5, 0.05):
            base = static * (0.8 if dyn else 0.9)
            records.append(
                {
                    "static": static,
                    "dynamic": dyn,
                    "run": 0,
                    "seed": 4,
                    "kept_keypoints": 10,
                    "total_keypoints": 20,
                    "threshold_labels": labels,
                    "recall": {"all": {t: min(1.0, base + 0.05 * i) for i, t in enumerate(labels)}},
                }
            )
    rows = list(csv.DictReader(io.StringIO(sweep_csv(records))))
    assert [(r["static_pct"], r["dynamic_pct"]) for r in rows[:3]] == [("100", "100"), ("50", "100"), ("5", "100")]
    assert rows[3]["dynamic_pct"] == "0" and rows[3]["seed"] == "4" and float(rows[3]["recall_0.1m"]) == 90.0
    files = plot_sweep(records, tmp_path)
    assert set(files) == {"plot_all", "plot_0.1m", "plot_0.2m", "plot_0.5m"}
    for path in files.values():
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert point_name(0.05, 0.0, 2) == "static005-dynamic000-run2"


# -- end to end on the tiny benchmark (ground-truth labels) -----------------------------------------

import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import h5py  # noqa: E402
import pytest  # noqa: E402

from semloc.config import load_config, save_yaml  # noqa: E402
from semloc.datasets.base import LocalizationDataset  # noqa: E402

#: cheap settings: SIFT, few keypoints, mutual NN + ratio, oracle query pairs (retrieval is not under test)
E2E_CONFIG = {
    "features": {"model": "sift", "max_keypoints": 384, "resize_max": 320, "grayscale": True, "remove_borders": 0},
    "matching": {"model": "nn", "mutual": True, "ratio_threshold": 0.8, "features": ""},
    "reference_pairs": {"method": "poses", "num_pairs": 4, "max_angle": 45.0},
    "query_pairs": {"method": "poses"},
    "retrieval": {"num_loc": 3},
    "semantics": {"segmentation": {"provider": "labels"}},
}


@pytest.fixture(scope="module")
def sem_dataset(tiny_benchmark) -> LocalizationDataset:
    if isinstance(tiny_benchmark, LocalizationDataset):
        return tiny_benchmark
    from semloc.datasets import load_dataset

    return load_dataset(tiny_benchmark)


@pytest.fixture(scope="module")
def e2e(sem_dataset, tmp_path_factory):
    from semloc.pipeline.config import PipelineConfig

    work = tmp_path_factory.mktemp("sem_e2e")
    # one stage cache for every test here: the masking experiment's (its unmasked baseline is the
    # comparison's unfiltered run, and the sweep reuses its features and model)
    cache = work / "masking" / "work"
    return {"dataset": sem_dataset, "conf": load_config(PipelineConfig, E2E_CONFIG), "work": work, "cache": cache}


@pytest.fixture(scope="module")
def comparison(e2e):
    from semloc.experiments.compare_filtering import compare_filtering

    results = compare_filtering(
        e2e["dataset"],
        e2e["conf"],
        e2e["work"] / "compare",
        ["none", "query-drop", "reference-drop"],
        pipeline_dir=e2e["cache"],
    )
    return {r.variant: r for r in results}


def test_query_filtering_removes_dynamic_keypoints_and_inliers(e2e, comparison):
    """Done means 2: no query keypoint on a dynamic object survives, no inlier lies on one."""
    from semloc.semantics.cityscapes import group_label_ids
    from semloc.semantics.providers import find_label_file, read_label_file

    none, query = comparison["none"], comparison["query-drop"]
    assert none.dynamic_query_keypoints > 0 and none.dynamic_correspondences > 0
    assert query.dynamic_query_keypoints == 0 and query.dynamic_correspondences == 0
    assert query.dynamic_inliers == 0 and query.inliers > 0
    # independently of the masks file: read the GT label PNGs at the filtered query keypoints
    ds = e2e["dataset"]
    dyn_ids = group_label_ids("human") + group_label_ids("vehicle")
    with h5py.File(query.features, "r") as fh:
        for q in ds.queries:
            lab = read_label_file(find_label_file(ds.label_dir, q.name))
            kpts = fh[q.name]["keypoints"][()]
            rows = np.clip(np.floor(kpts[:, 1] + 0.5).astype(int), 0, lab.shape[0] - 1)
            cols = np.clip(np.floor(kpts[:, 0] + 0.5).astype(int), 0, lab.shape[1] - 1)
            assert not np.isin(lab[rows, cols], dyn_ids).any(), q.name


def test_reference_filtering_removes_dynamic_3d_points(comparison):
    none, ref = comparison["none"], comparison["reference-drop"]
    assert none.dynamic_points > 0
    assert ref.dynamic_points == 0 and ref.points > 0
    assert ref.dynamic_query_keypoints == none.dynamic_query_keypoints  # queries untouched


def test_compare_cli_prints_the_recall_table(e2e, comparison, tmp_path):
    """The CLI on the same output folder reuses every stage and prints the table."""
    conf_path = save_yaml(e2e["conf"], tmp_path / "pipeline.yaml")
    cmd = [
        sys.executable,
        "-m",
        "semloc.cli",
        "-q",
        "semantics",
        "compare",
        "--dataset",
        str(e2e["dataset"].root),
        "--output",
        str(e2e["work"] / "compare"),
        "--pipeline-output",
        str(e2e["cache"]),
        "--config",
        str(conf_path),
        "--variants",
        "none,query-drop",
    ]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    lines = [line for line in out.splitlines() if line.startswith("| none") or line.startswith("| query-drop")]
    assert len(lines) == 2 and "recall [%]" in out
    assert f"| {comparison['query-drop'].dynamic_inliers} of" in lines[1]
    saved = json.loads((e2e["work"] / "compare" / "compare.json").read_text())
    assert [v["variant"] for v in saved["variants"]] == ["none", "query-drop"]


def test_filtering_sweep_end_to_end(e2e, comparison):
    from semloc.experiments.filtering_sweep import SweepConfig, read_sweep_csv, run_filtering_sweep

    out = e2e["work"] / "sweep"
    sweep = SweepConfig(static_levels=[1.0, 0.5], dynamic_levels=[1.0, 0.0], runs=1, seed=5)
    pipeline = e2e["cache"]  # reuse the comparison's features and model
    files = run_filtering_sweep(e2e["dataset"], e2e["conf"], sweep, out, pipeline)
    rows = read_sweep_csv(files["csv"])
    assert [(r["static_pct"], r["dynamic_pct"], r["seed"]) for r in rows] == [
        ("100", "100", "5"),
        ("50", "100", "5"),
        ("100", "0", "5"),
        ("50", "0", "5"),
    ]
    kept = {(r["static_pct"], r["dynamic_pct"]): int(r["kept_keypoints"]) for r in rows}
    total = int(rows[0]["total_keypoints"])
    assert kept[("100", "100")] == total > kept[("100", "0")] > kept[("50", "0")]
    assert all(0.0 <= float(r["recall_" + k]) <= 100.0 for r in rows for k in ("0.25m,2deg",))
    for key in ("plot_all", "stats", "summary"):
        assert Path(files[key]).exists()
    assert "Major dynamic group of classes" in Path(files["stats"]).read_text()
    # keep_files: false: the points' query features and matches are gone, their localization stays
    rows_json = sorted((out / "points").glob("*/result.json"))
    assert len(rows_json) == 4
    for path in rows_json:
        point = json.loads(path.read_text())
        assert set(point["stages"]) == {"subsample", "query_matches", "localization"}
        assert not list(pipeline.glob(f"subsample/{point['stages']['subsample']}"))
        assert not list(pipeline.glob(f"query_matches/{point['stages']['query_matches']}"))
        assert (pipeline / "localization" / point["stages"]["localization"] / "stage.json").exists()
    written = {path: path.stat().st_mtime_ns for path in rows_json}
    before = Path(files["csv"]).read_text()
    again = run_filtering_sweep(e2e["dataset"], e2e["conf"], sweep, out, pipeline)
    assert Path(again["csv"]).read_text() == before  # resumed: the finished points are read back
    assert {path: path.stat().st_mtime_ns for path in rows_json} == written  # and not recomputed
    assert json.loads(Path(again["summary"]).read_text())["points"] == {"computed": 0, "read_back": 4}
    # each row holds its per-query errors (the pooled tests pair them); a row of an older sweep without
    # them gets them from its localization stage's poses when read back, nothing recomputed
    point = json.loads(rows_json[0].read_text())
    assert len(point["queries"]) == len(e2e["dataset"].queries) and point["thresholds"]
    assert "stage.localization" in point["timings"]
    found = sum(q["t_err"] is not None and q["t_err"] <= 5.0 and q["r_err"] <= 10.0 for q in point["queries"])
    assert found / len(point["queries"]) == pytest.approx(point["recall"]["all"]["5m,10deg"])
    old = {k: v for k, v in point.items() if k not in ("queries", "thresholds", "timings")}
    rows_json[0].write_text(json.dumps(old))
    run_filtering_sweep(e2e["dataset"], e2e["conf"], sweep, out, pipeline)
    upgraded = json.loads(rows_json[0].read_text())
    assert upgraded["queries"] == point["queries"] and upgraded["thresholds"] == point["thresholds"]
    assert {p: p.stat().st_mtime_ns for p in rows_json[1:]} == {p: written[p] for p in rows_json[1:]}


def test_sweep_table_wiring_and_keys(e2e, tmp_path):
    """Planning only: a point's table is the default one with ``subsample`` inserted; every stage but
    the point's three keeps the default key, and the point's share and seed change only those three."""
    from semloc.config import replace
    from semloc.experiments.filtering_sweep import POINT_STAGES, point_config, sweep_table
    from semloc.pipeline.stages import STAGES, plan_stages, replace_stage

    ds, conf = e2e["dataset"], e2e["conf"]
    default = plan_stages(conf, ds, tmp_path)
    a = plan_stages(point_config(conf, conf.seed), ds, tmp_path, sweep_table(0.5, 1.0, ["human", "vehicle"], 0))
    assert "segmentation" not in default  # the sweep's masks are a stage output all the same
    assert [n for n in a if n != "subsample"] == ["segmentation", *default]
    assert list(a)[list(a).index("query_pairs") + 1 :] == list(POINT_STAGES)
    assert a["subsample"].inputs == {"features": "features.features", "masks": "segmentation.masks"}
    assert a["query_matches"].inputs["features"] == "subsample.features"
    assert a["query_matches"].inputs["features_ref"] == "features.features"  # references unchanged
    assert a["localization"].inputs["features"] == "subsample.features"
    assert all(a[n].hash == default[n].hash for n in default if n not in POINT_STAGES)
    assert all(a[n].hash != default[n].hash for n in ("query_matches", "localization"))
    for other in (
        plan_stages(point_config(conf, conf.seed), ds, tmp_path, sweep_table(0.4, 1.0, ["human", "vehicle"], 0)),
        plan_stages(point_config(conf, conf.seed + 1), ds, tmp_path, sweep_table(0.5, 1.0, ["human", "vehicle"], 0)),
        plan_stages(point_config(conf, conf.seed), ds, tmp_path, sweep_table(0.5, 1.0, ["human"], 0)),
    ):
        assert [n for n in a if a[n].hash != other[n].hash] == list(POINT_STAGES)
    # a table with the default rows replaced keeps them: the sweep derives its rows from the table given
    bumped = replace_stage(STAGES, "mapping", version=99)
    b = plan_stages(conf, ds, tmp_path, sweep_table(0.5, 1.0, ["human", "vehicle"], 0, table=bumped))
    assert b["mapping"].hash != a["mapping"].hash and b["query_pairs"].hash == a["query_pairs"].hash
    # progressive localization (no query_matches stage): it matches the subsample's query features
    prog = replace(conf, {"localization": {"progressive": True}})
    c = plan_stages(prog, ds, tmp_path, sweep_table(0.5, 1.0, ["human", "vehicle"], 0))
    assert "query_matches" not in c
    assert c["localization"].inputs["features"] == c["localization"].inputs["query_features"] == "subsample.features"
    assert c["localization"].inputs["reference_features"] == "features.features"


@pytest.mark.slow
def test_sweep_points_share_the_stage_cache(e2e):
    """A sweep point is the default table with ``subsample`` inserted: a second point (another static
    share, or another run's seed) reuses every shared stage and recomputes only its own three."""
    from semloc.experiments.filtering_sweep import POINT_STAGES, point_config, sweep_table
    from semloc.pipeline.run import run_pipeline
    from semloc.semantics.filtering import dynamic_labels

    ds, conf, cache = e2e["dataset"], e2e["conf"], e2e["cache"]
    groups = ["human", "vehicle"]
    first = run_pipeline(ds, point_config(conf, 11), cache, sweep_table(0.9, 1.0, groups, 0))
    shared = ["segmentation", "features", "reference_pairs", "reference_matches", "mapping", "query_pairs"]
    assert list(first.stages) == [*shared, *POINT_STAGES]
    assert not any(first.stages[n].skipped for n in POINT_STAGES)

    second = run_pipeline(ds, point_config(conf, 11), cache, sweep_table(0.6, 1.0, groups, 0))
    assert [n for n in second.stages if second.stages[n].skipped] == shared
    assert all(second.stages[n].dir == first.stages[n].dir for n in shared)
    assert all(second.stages[n].dir != first.stages[n].dir for n in POINT_STAGES)
    # the point's share: round(60 % of each query's static keypoints) + all its dynamic ones
    queries = [q.name for q in ds.queries]
    labels = dynamic_labels(first.features, second.output("segmentation", "masks"), groups, queries, 0)
    with h5py.File(second.output("subsample", "features"), "r") as fh:
        # only the queries: matching reads the references from `features`
        assert not any(r.name in fh for r in ds.references)
        for q in queries:
            n_dyn = int(labels[q].sum())
            assert len(fh[q]["keypoints"]) == round(0.6 * (len(labels[q]) - n_dyn)) + n_dyn, q
    # the point's seed draws the subset and seeds RANSAC, and is in the keys
    assert second.stages["subsample"].key["config"]["seed"] == 11
    assert second.summary["seed"] == 11

    again = run_pipeline(ds, point_config(conf, 11), cache, sweep_table(0.6, 1.0, groups, 0))
    assert again.skipped == list(again.stages)  # a rerun of a finished point: every stage is a hit

    run2 = run_pipeline(ds, point_config(conf, 12), cache, sweep_table(0.6, 1.0, groups, 0))
    assert [n for n in run2.stages if not run2.stages[n].skipped] == list(POINT_STAGES)
    assert run2.summary["seed"] == 12 and run2.stages["subsample"].key["config"]["seed"] == 12


def test_masking_experiment_end_to_end(e2e, sem_dataset, comparison):
    from semloc.config import to_dict
    from semloc.experiments.masking_study import masking_experiment, run_masking
    from semloc.experiments.runner import PipelineRunner

    class Runner(PipelineRunner):  # the benchmark is already loaded
        def dataset(self, spec):
            return sem_dataset

    # the 16-configuration expansion is checked above; here the baseline (cached) + one combination
    exp = masking_experiment("tiny", to_dict(e2e["conf"]), groups=["vehicle"], runs=1)
    table = run_masking(exp, e2e["work"] / "masking", runner=Runner(), analyze_runs=False)
    first = table.read_text().split("###")[1]  # the "all queries" table
    rows = [line for line in first.splitlines() if line.startswith("| ") and "Groups" not in line]
    assert sorted(line.split("|")[1].strip() for line in rows) == ["none", "v"]
    assert all(line.rstrip().endswith("| 1 |") for line in rows)  # one run each
    assert (e2e["work"] / "masking" / "masking_table.csv").exists()
    none = [line for line in rows if line.startswith("| none |")][0]
    recall = comparison["none"].recall  # the baseline is the comparison's unfiltered run, reused from the cache
    assert none.split("|")[2].strip() == " / ".join(f"{100 * v:.1f}" for v in recall.values())
