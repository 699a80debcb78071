"""``semloc diagnose`` on the shared tiny pipeline run: every query in one class, the classes agree
with the evaluation and with the dataset poses, the CLI writes diagnosis.json and the report section."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil

import numpy as np
import pytest

from semloc.evaluation.diagnose import CLASSES, DiagnosisConfig, DiagnosisError
from semloc.evaluation.evaluate import threshold_label


@pytest.fixture(scope="module")
def diagnosis(tiny_pipeline_run):
    from semloc.pipeline.diagnose import diagnose_run

    return diagnose_run(tiny_pipeline_run["result"].run_dir)


def _centre_and_axis(pose) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre and optical axis in the world, from the world → camera quaternion and translation."""
    w, x, y, z = pose.qvec / np.linalg.norm(pose.qvec)
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    return -R.T @ pose.t, R.T @ np.array([0.0, 0.0, 1.0])


def _good(query_pose, ref_pose, metres: float, degrees: float) -> bool:
    cq, aq = _centre_and_axis(query_pose)
    cr, ar = _centre_and_axis(ref_pose)
    angle = np.degrees(np.arccos(np.clip(aq @ ar, -1.0, 1.0)))
    return bool(np.linalg.norm(cq - cr) <= metres and angle <= degrees)


def test_classes_partition_the_queries(diagnosis, tiny_pipeline_run):
    dataset = tiny_pipeline_run["dataset"]
    assert sorted(q.name for q in diagnosis.queries) == sorted(q.name for q in dataset.queries)
    assert {q.category for q in diagnosis.queries} <= set(CLASSES)
    counts = diagnosis.counts()
    for cond in dataset.conditions():
        assert sum(counts[cond].values()) == sum(q.condition == cond for q in dataset.queries)
    assert counts["all"] == {c: sum(counts[k][c] for k in counts if k != "all") for c in CLASSES}
    assert sum(counts["all"].values()) == len(dataset.queries)
    assert diagnosis.failures(), "the tiny run fails some queries: the diagnosis has something to say"


@pytest.mark.parametrize("threshold", [(0.5, 5.0), (5.0, 10.0)])
def test_localized_counts_agree_with_the_evaluation_recall(tiny_pipeline_run, threshold):
    from semloc.pipeline.diagnose import diagnose_run

    metrics = tiny_pipeline_run["result"].metrics
    diag = diagnose_run(tiny_pipeline_run["result"].run_dir, conf=DiagnosisConfig(*threshold))
    label = threshold_label(list(threshold))
    for cond, counts in diag.counts().items():
        n = sum(counts.values())
        assert n == metrics["num_queries"][cond]
        assert counts["localized"] == round(metrics["recall"][cond][label] * n), cond


def test_classes_follow_from_the_dataset_poses(diagnosis, tiny_pipeline_run):
    """Recomputed here from the dataset's poses: a query with no good reference has none within
    8 m and 35°, one whose retrieval missed has one but none retrieved, and the first good rank
    points at the first good retrieved reference."""
    dataset = tiny_pipeline_run["dataset"]
    refs = {r.name: r.pose for r in dataset.references}
    truth = {q.name: q.pose for q in dataset.queries}
    conf = diagnosis.config
    for q in diagnosis.failures():
        good = [n for n, p in refs.items() if _good(truth[q.name], p, conf.good_distance_m, conf.good_angle_deg)]
        retrieved = [r.name for r in q.retrieved]
        assert q.num_good_references == len(good), q.name
        if q.category == "no_good_reference":
            assert not good, q.name
        elif q.category == "retrieval_missed":
            assert good and not set(good) & set(retrieved), q.name
        else:
            assert q.category == "good_retrieved"
            first = next(i for i, n in enumerate(retrieved, 1) if n in good)
            assert q.first_good_rank == first, q.name


def test_good_thresholds_move_queries_between_the_failure_classes(tiny_pipeline_run, diagnosis):
    from semloc.pipeline.diagnose import diagnose_run

    folder = tiny_pipeline_run["result"].run_dir
    everything = diagnose_run(folder, conf=DiagnosisConfig(good_distance_m=1e6, good_angle_deg=180.0))
    nothing = diagnose_run(folder, conf=DiagnosisConfig(good_distance_m=1e-3, good_angle_deg=1e-3))
    n_failed = len(diagnosis.failures())
    # every reference is good: the top retrieved one is the first good; none is good: no good reference
    assert everything.counts()["all"]["good_retrieved"] == n_failed
    assert all(q.first_good_rank == 1 for q in everything.failures())
    assert nothing.counts()["all"]["no_good_reference"] == n_failed


def test_matches_and_inliers_per_retrieved_image_come_from_the_run(diagnosis, tiny_pipeline_run):
    from semloc.io.h5 import read_matches
    from semloc.io.inliers import read_inliers
    from semloc.pipeline.localize import read_log

    result = tiny_pipeline_run["result"]
    log = read_log(result.log)
    inliers = read_inliers(result.inliers)
    matches = result.output("query_matches", "matches")
    for q in diagnosis.queries:
        entry = log[q.name]
        assert [r.name for r in q.retrieved] == entry.retrieved
        assert sum(r.num_matches or 0 for r in q.retrieved) == entry.num_matches
        top = q.retrieved[0]
        assert top.num_matches == len(read_matches(matches, q.name, top.name)[0])
        if entry.fallback:  # no accepted pose: no inliers claimed per image
            assert all(r.num_inliers is None for r in q.retrieved)
        else:
            assert sum(r.num_inliers for r in q.retrieved) == entry.num_inliers == len(inliers[q.name])


def test_progressive_run_says_which_retrieved_images_were_not_matched(tiny_pipeline_run):
    """Progressive localization stops matching once the early-stop rule passes: the images after
    that are "not matched" (no match or inlier count), the matched ones counted from its own matches."""
    from semloc.config import replace
    from semloc.pipeline import run_pipeline
    from semloc.pipeline.diagnose import diagnose_run
    from semloc.pipeline.localize import read_log

    base = tiny_pipeline_run["result"]
    rule = ["localization.early_stop_inliers=30", "localization.early_stop_inlier_ratio=0.2"]
    conf = replace(tiny_pipeline_run["conf"], ["localization.progressive=true", *rule])
    result = run_pipeline(tiny_pipeline_run["dataset"], conf, base.output_dir)
    diag = diagnose_run(result.run_dir)
    assert diag.progressive
    log = read_log(result.log)
    stopped = 0
    for q in diag.queries:
        matched = log[q.name].matched
        assert [r.name for r in q.retrieved if r.num_matches is not None] == matched
        assert sum(r.num_matches or 0 for r in q.retrieved) == log[q.name].num_matches
        stopped += len(matched) < len(q.retrieved)
    assert stopped, "some queries stopped early: their later retrieved images were not matched"


def test_cli_writes_the_json_and_the_report_section(tiny_pipeline_run, tmp_path, capsys):
    from semloc.cli import main

    run_dir = tiny_pipeline_run["result"].run_dir
    out = tmp_path / "diag.json"
    report = tmp_path / "report"
    args = ["diagnose", str(run_dir), "--threshold", "0.25", "2", "--good-distance", "10", "--good-angle", "30"]
    assert main([*args, "--output", str(out), "--report", str(report)]) == 0
    text = capsys.readouterr().out
    data = json.loads(out.read_text())
    assert data["thresholds"] == {
        "max_error_m": 0.25,
        "max_error_deg": 2.0,
        "good_distance_m": 10.0,
        "good_angle_deg": 30.0,
        "by": "condition",
    }
    assert data["config_hash"] == run_dir.name
    assert sum(data["counts"]["all"].values()) == len(tiny_pipeline_run["dataset"].queries)
    assert "| condition | localized | failed, good retrieved |" in text
    failed = [q for q in data["queries"] if q["category"] != "localized"]
    assert failed and all(q["name"] in text for q in failed)
    html = (report / "index.html").read_text()
    assert "Failure diagnosis" in html and "Failed queries" in html
    assert "within 10 m" in html  # the section shows the diagnosis that was written, with its thresholds
    figures = re.findall(r"src='(figures/diagnosis/[^']+)'", html)
    assert len(figures) == min(len(failed), 12)  # the gallery shows at most 12
    assert all((report / f).is_file() for f in figures)


def test_report_of_a_run_diagnoses_it_without_the_command(tiny_pipeline_run, tmp_path):
    from semloc.report.html import write_report

    page = write_report(tiny_pipeline_run["result"].run_dir, tmp_path / "report")
    html = page.read_text()
    assert "Failure diagnosis" in html and "within 8 m" in html


def test_bad_input_is_one_line_naming_the_path(tiny_pipeline_run, tmp_path, caplog):
    from semloc.cli import main
    from semloc.pipeline.diagnose import diagnose_run

    assert main(["diagnose", str(tmp_path)]) == 2
    assert f"{tmp_path}: not a pipeline run folder" in caplog.text
    # a run without retrieval: its query pairs came from elsewhere
    run_dir = tiny_pipeline_run["result"].run_dir
    fake = tmp_path / "run"
    fake.mkdir()
    summary = json.loads((run_dir / "result.json").read_text())
    del summary["stages"]["query_pairs"]
    (fake / "result.json").write_text(json.dumps(summary))
    shutil.copy(run_dir / "poses.txt", fake / "poses.txt")
    caplog.clear()
    assert main(["diagnose", str(fake)]) == 2
    assert f"{fake}: the run has no retrieval" in caplog.text
    # a dataset without query ground truth
    dataset = tiny_pipeline_run["dataset"]
    secret = dataclasses.replace(dataset, queries=[dataclasses.replace(q, pose=None) for q in dataset.queries])
    with pytest.raises(DiagnosisError, match=f"dataset {dataset.root}: no query has a ground-truth pose"):
        diagnose_run(run_dir, secret)


def test_thresholds_are_checked():
    with pytest.raises(ValueError, match="good_distance_m must be > 0"):
        DiagnosisConfig(good_distance_m=0.0)
    with pytest.raises(ValueError, match="by must be condition or sequence"):
        DiagnosisConfig(by="route")
