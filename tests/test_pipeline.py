"""End to end on the tiny synthetic benchmark: recall, results files, reproducibility, caching, CLI."""

from __future__ import annotations

import csv
import json
import shutil

import pytest

from semloc.config import describe, replace
from semloc.io.poses import read_submission
from semloc.pipeline import plan_stages, run_pipeline
from semloc.pipeline.presets import pipeline_preset, preset_names


def _label(metres: float, degrees: float) -> str:
    from semloc.evaluation.evaluate import threshold_label

    return threshold_label([metres, degrees])


def test_day_queries_reach_80_percent_recall(tiny_pipeline_run):
    result = tiny_pipeline_run["result"]
    recall = result.metrics["recall"]
    assert recall["day"][_label(0.5, 5.0)] >= 0.8, recall
    assert result.metrics["num_queries"]["all"] == len(tiny_pipeline_run["dataset"].queries)


def test_results_files_parse_back(tiny_pipeline_run):
    result, dataset = tiny_pipeline_run["result"], tiny_pipeline_run["dataset"]
    poses = read_submission(result.poses)
    assert set(poses) == {q.name for q in dataset.queries}
    summary = json.loads((result.run_dir / "result.json").read_text())
    assert summary["seed"] == tiny_pipeline_run["conf"].seed
    assert summary["model"]["num_points3D"] > 100
    assert summary["localization"]["num_queries"] == len(poses)
    assert set(summary["stages"]) >= {"features", "mapping", "localization"}
    with open(result.run_dir / "evaluation" / "errors.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert {r["name"] for r in rows} == set(poses)
    log = [json.loads(line) for line in result.log.read_text().splitlines()]
    assert {entry["name"] for entry in log} == set(poses)
    for entry in log:
        assert entry["retrieved"] and entry["seed"] > 0 and entry["time_s"] >= 0
        assert entry["num_inliers"] <= entry["num_correspondences"] <= entry["num_matches"] or entry["fallback"]
    # the resolved config reloads to the same configuration
    from semloc.config import load_config
    from semloc.pipeline.config import PipelineConfig

    assert load_config(PipelineConfig, result.run_dir / "config.yaml") == tiny_pipeline_run["conf"]


def test_rerun_skips_every_stage_and_gives_identical_poses(tiny_pipeline_run):
    first = tiny_pipeline_run["result"]
    before = first.poses.read_bytes()
    again = run_pipeline(tiny_pipeline_run["dataset"], tiny_pipeline_run["conf"], first.output_dir)
    assert set(again.skipped) == set(again.stages)
    assert again.poses.read_bytes() == before


def test_recomputed_model_and_localization_are_bit_identical(tiny_pipeline_run, tmp_path):
    """A fresh run with the same seed (reusing only the extracted features and matches, the
    deterministic network stages) rebuilds the model and relocalizes: identical poses file."""
    first = tiny_pipeline_run["result"]
    out = tmp_path / "fresh"
    for name in ("features", "reference_pairs", "reference_matches", "query_pairs", "query_matches"):
        shutil.copytree(first.stages[name].dir, out / name / first.stages[name].hash)
    fresh = run_pipeline(tiny_pipeline_run["dataset"], tiny_pipeline_run["conf"], out)
    assert not fresh.stages["mapping"].skipped and not fresh.stages["localization"].skipped
    assert fresh.poses.read_bytes() == first.poses.read_bytes()


def test_downstream_change_shares_upstream_stages(tiny_pipeline_run):
    conf, dataset = tiny_pipeline_run["conf"], tiny_pipeline_run["dataset"]
    base = plan_stages(conf, dataset, "out")
    loc = plan_stages(replace(conf, ["localization.ransac_max_error=8", "seed=3"]), dataset, "out")
    assert [n for n in base if base[n].hash != loc[n].hash] == ["localization"]
    matcher = plan_stages(replace(conf, ["matching.ratio_threshold=0.9"]), dataset, "out")  # the run's nn matcher
    changed = [n for n in base if base[n].hash != matcher[n].hash]
    assert changed == ["reference_matches", "mapping", "query_matches", "localization"]
    # knobs of another matcher (LightGlue's) are not part of the nn matcher's key: nothing changes
    unused = plan_stages(
        replace(conf, ["matching.filter_threshold=0.5", "matching.depth_confidence=0.5"]), dataset, "out"
    )
    assert all(base[n].hash == unused[n].hash for n in base)
    filt = plan_stages(
        replace(conf, ["semantics.filter.side=query", "semantics.segmentation.provider=labels"]), dataset, "out"
    )
    assert {"segmentation", "filter"} <= set(filt)
    for name in ("features", "reference_matches", "mapping", "query_pairs"):
        assert filt[name].hash == base[name].hash, name
    assert filt["query_matches"].hash != base["query_matches"].hash
    masked = plan_stages(
        replace(conf, ["semantics.mask_groups=[human]", "semantics.segmentation.provider=labels"]), dataset, "out"
    )
    assert masked["features"].hash != base["features"].hash


def test_cli_run_reuses_the_finished_stages(tiny_pipeline_run, capsys):
    from semloc.cli import main

    result = tiny_pipeline_run["result"]
    args = [
        "run",
        "--dataset",
        str(tiny_pipeline_run["root"]),
        "--output",
        str(result.output_dir),
        "--config",
        "synth-tiny",
    ]
    for override in tiny_pipeline_run["overrides"]:
        args += ["--set", override]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "day" in out and "(cached)" in out
    assert (result.output_dir / "poses.txt").read_bytes() == result.poses.read_bytes()


def test_run_help_documents_every_config_key(capsys):
    from semloc.cli import main
    from semloc.pipeline.config import PipelineConfig

    with pytest.raises(SystemExit):
        main(["run", "--help"])
    text = capsys.readouterr().out
    for key, _, _, help_ in describe(PipelineConfig):
        assert key in text, key
        assert help_, f"{key} has no help text"


@pytest.mark.parametrize("name", preset_names())
def test_presets_load(name):
    conf = pipeline_preset(name)
    assert conf.retrieval.num_loc >= 1
    if name == "4seasons":
        assert conf.retrieval.num_loc == 10 and all(th[1] <= 0 for th in conf.evaluation.thresholds)
    if name.startswith("aachen"):
        assert conf.retrieval.num_loc == 50 and conf.features.resize_max == 1024


def test_realtime_preset_is_xfeat_and_lighterglue_for_run_map_and_benchmarks():
    """``realtime`` as ``semloc run --config`` / ``semloc map build --preset`` take it (on ``default``)
    and as benchmarks/speed.py does (on a benchmark preset): XFeat features, LighterGlue (which
    accepts them) for map and queries, progressive localization; every key valid."""
    from semloc.config import to_dict
    from semloc.features.base import EXTRACTORS
    from semloc.map.build import map_config
    from semloc.matching.base import MATCHERS
    from semloc.pipeline.presets import build_pipeline_config, preset_dict

    run, mapped, bench = (
        build_pipeline_config("realtime", []),
        map_config("realtime"),
        build_pipeline_config("realtime", [], base="synth-tiny"),
    )
    for conf in (run, mapped, bench):
        assert conf.features.model == "xfeat" and conf.features.max_keypoints == 2048
        assert conf.matching.model == "lighterglue" and conf.matching.features == ""
        assert EXTRACTORS.get("xfeat").family in MATCHERS.get("lighterglue").accepts
        assert conf.localization.progressive
    assert to_dict(run) == to_dict(mapped)
    # the overlay sets only features, matching and localization: pairs, mapping, retrieval are the base's
    assert set(preset_dict("realtime")) == {"features", "matching", "localization"}
    assert bench.retrieval.num_loc == pipeline_preset("synth-tiny").retrieval.num_loc


def test_unknown_config_key_is_a_clear_error():
    from semloc.config import ConfigError
    from semloc.pipeline.presets import build_pipeline_config

    with pytest.raises(ConfigError, match="localization.ransac_max_eror"):
        build_pipeline_config("synth-tiny", ["localization.ransac_max_eror=3"])


@pytest.mark.parametrize("mode", ["drop", "weight"])
def test_query_side_semantic_filtering_reuses_the_reference_model(tiny_pipeline_run, mode):
    """Dynamic-keypoint filtering of the queries (GT labels): the reference stages are reused,
    dropped keypoints are gone from the query features, weight mode runs weighted RANSAC."""
    import h5py

    base, dataset = tiny_pipeline_run["result"], tiny_pipeline_run["dataset"]
    conf = replace(
        tiny_pipeline_run["conf"],
        [
            "semantics.segmentation.provider=labels",
            "semantics.filter.side=query",
            f"semantics.filter.mode={mode}",
        ],
    )
    result = run_pipeline(dataset, conf, base.output_dir)
    reused = ["features", "reference_pairs", "reference_matches", "mapping", "query_pairs"]
    if mode == "weight":  # every keypoint is kept: the unfiltered matches are reused too
        reused.append("query_matches")
    for name in reused:
        assert result.stages[name].skipped and result.stages[name].dir == base.stages[name].dir, name
    assert not result.stages["localization"].skipped
    filtered = result.stages["filter"].outputs["features"]
    query = dataset.queries[0].name
    with h5py.File(filtered, "r") as fh, h5py.File(base.stages["features"].outputs["features"], "r") as orig:
        n_filtered, n_orig = len(fh[query]["keypoints"]), len(orig[query]["keypoints"])
        if mode == "drop":
            assert n_filtered <= n_orig
        else:
            assert n_filtered == n_orig and "weights" in fh[query]
    log = [json.loads(line) for line in result.log.read_text().splitlines()]
    expected = "weighted-ransac" if mode == "weight" else "pycolmap-lo-ransac"
    assert {entry["method"] for entry in log} == {expected}
    assert set(read_submission(result.poses)) == {q.name for q in dataset.queries}


def test_reference_side_weights_reach_the_localization(tiny_pipeline_run):
    """reference-weight: matching and mapping are the unfiltered run's; the localization reads the
    reference weights of the filtered file and down-weights the 3D points seen on dynamic objects."""
    base, dataset = tiny_pipeline_run["result"], tiny_pipeline_run["dataset"]
    conf = replace(
        tiny_pipeline_run["conf"],
        [
            "semantics.segmentation.provider=labels",
            "semantics.filter.side=reference",
            "semantics.filter.mode=weight",
        ],
    )
    result = run_pipeline(dataset, conf, base.output_dir)
    for name in ("features", "reference_matches", "mapping", "query_pairs", "query_matches"):
        assert result.stages[name].skipped and result.stages[name].dir == base.stages[name].dir, name
    summary = json.loads(result.stages["localization"].outputs["summary"].read_text())
    assert summary["weighted"] and summary["num_weighted_points"] > 0
    query_weight = run_pipeline(dataset, replace(conf, ["semantics.filter.side=query"]), base.output_dir)
    assert query_weight.stages["localization"].dir != result.stages["localization"].dir
    assert json.loads(query_weight.stages["localization"].outputs["summary"].read_text())["num_weighted_points"] == 0


def test_demo_command_reuses_benchmark_and_run(tiny_pipeline_run, tmp_path, capsys):
    """``semloc demo --preset tiny`` on an already generated benchmark and finished run: prints the
    recall table per condition and writes the results file, recomputing nothing."""
    from semloc.cli import main

    out = tmp_path / "demo"
    out.mkdir()
    (out / "benchmark-tiny").symlink_to(tiny_pipeline_run["root"], target_is_directory=True)
    shutil.copytree(tiny_pipeline_run["result"].output_dir, out / "run", symlinks=True)
    args = ["demo", "--preset", "tiny", "--output", str(out)]
    for override in tiny_pipeline_run["overrides"]:
        args += ["--set", override]
    assert main(args) == 0
    text = capsys.readouterr().out
    for condition in tiny_pipeline_run["dataset"].conditions():
        assert f"| {condition} |" in text
    assert "(cached)" in text and "day" in text
    summary = json.loads((out / "run" / "result.json").read_text())
    assert summary["metrics"]["recall"]["day"]


def test_demo_compare_filtering_prints_both_recall_rows(tiny_pipeline_run, tmp_path, capsys):
    """``semloc demo --compare-filtering none,query-drop``: the unfiltered row reuses the demo run,
    the filtered row localizes with no query keypoint and no inlier on a dynamic object."""
    from semloc.cli import main

    out = tmp_path / "demo"
    out.mkdir()
    (out / "benchmark-tiny").symlink_to(tiny_pipeline_run["root"], target_is_directory=True)
    shutil.copytree(tiny_pipeline_run["result"].output_dir, out / "run", symlinks=True)
    args = ["demo", "--preset", "tiny", "--output", str(out), "--compare-filtering", "none,query-drop"]
    for override in tiny_pipeline_run["overrides"]:
        args += ["--set", override]
    assert main(args) == 0
    text = capsys.readouterr().out
    rows = {line.split("|")[1].strip(): line for line in text.splitlines() if line.startswith("| ")}
    assert {"none", "query-drop"} <= set(rows)
    cells = [c.strip() for c in rows["query-drop"].split("|")]
    assert cells[4].startswith("0 of ") and cells[5].startswith("0 of ")  # dynamic inliers / query keypoints
    report = json.loads((out / "compare-filtering" / "compare.json").read_text())
    none, drop = report["variants"]
    assert none["dynamic_query_keypoints"] > 0 and drop["dynamic_query_keypoints"] == 0
    assert none["run_dir"].startswith(str(out / "run"))


def test_demo_rejects_a_bad_filtering_variant_before_any_work(tmp_path, caplog):
    from semloc.cli import main

    assert (
        main(["demo", "--preset", "tiny", "--output", str(tmp_path / "d"), "--compare-filtering", "query-erase"]) != 0
    )
    assert "--compare-filtering: variant 'query-erase'" in caplog.text
    assert not (tmp_path / "d").exists()


def test_normalization_changes_the_query_features_only(tiny_pipeline_run, tmp_path):
    """``normalize.method: clahe`` (side query): a features stage of its own key whose reference
    entries are the unnormalized run's, bit for bit, and whose query entries differ."""
    import numpy as np

    from semloc.features.extract import read_features
    from semloc.pipeline.run import run_stages
    from semloc.pipeline.stages import STAGES

    conf, dataset = replace(tiny_pipeline_run["conf"], ["normalize.method=clahe"]), tiny_pipeline_run["dataset"]
    stages = plan_stages(conf, dataset, tmp_path, [s for s in STAGES if s.name == "features"])
    base = tiny_pipeline_run["result"].stages["features"]
    assert stages["features"].hash != base.hash
    run_stages(stages, dataset, conf, tmp_path)
    new, old = stages["features"].outputs["features"], base.outputs["features"]
    for rec in dataset.references:
        a, b = read_features(new, rec.name), read_features(old, rec.name)
        assert np.array_equal(a.keypoints, b.keypoints) and np.array_equal(a.descriptors, b.descriptors), rec.name
    changed = [
        q.name
        for q in dataset.queries
        if not np.array_equal(read_features(new, q.name).keypoints, read_features(old, q.name).keypoints)
    ]
    assert len(changed) == len(dataset.queries)
