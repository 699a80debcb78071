"""Localization evaluation on a tiny example whose recall is worked out by hand."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from semloc.evaluation import EvaluationConfig, evaluate, format_recall_table
from semloc.geometry import Pose
from semloc.io.poses import write_submission


def rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def at(center, deg: float = 0.0) -> Pose:
    return Pose.from_center(rot_z(deg), np.asarray(center, float))


@pytest.fixture()
def example():
    """Four day and two night queries; errors chosen so each threshold decides differently.

    name  est. error           (0.25m,2°) (0.5m,5°) (5m,10°)  | 0.1m 0.2m 0.5m
    d1    0 m, 0°              yes        yes       yes       | yes  yes  yes
    d2    0.3 m, 0°            no         yes       yes       | no   no   yes
    d3    0.09 m, 3°           no         yes       yes       | yes  yes  yes
    d4    missing              no         no        no        | no   no   no
    n1    1 m, 8°              no         no        yes       | no   no   no
    n2    6 m, 0°              no         no        no        | no   no   no
    """
    gt = {
        "query/day/d1.jpg": at([0, 0, 0], 10),
        "query/day/d2.jpg": at([5, 0, 0]),
        "query/day/d3.jpg": at([0, 5, 0], -20),
        "query/day/d4.jpg": at([1, 1, 1]),
        "query/night/n1.jpg": at([9, 9, 0]),
        "query/night/n2.jpg": at([0, 0, 9]),
        "query/night/secret.jpg": None,  # no GT: not evaluated
    }
    est = {
        "query/day/d1.jpg": at([0, 0, 0], 10),
        "query/day/d2.jpg": at([5, 0.3, 0]),
        "d3.jpg": at([0.09, 5, 0], -17),  # submission-style basename
        "n1.jpg": at([10, 9, 0], 8),
        "query/night/n2.jpg": at([6, 0, 9]),
    }
    conditions = {n: n.split("/")[1] for n in gt}
    return est, gt, conditions


def test_recall_by_hand(example, tmp_path):
    est, gt, conditions = example
    m = evaluate(est, gt, conditions, EvaluationConfig.aachen(), tmp_path)
    labels = ["0.25m,2deg", "0.5m,5deg", "5m,10deg"]
    assert m["threshold_labels"] == labels
    assert [m["recall"]["day"][k] for k in labels] == pytest.approx([1 / 4, 3 / 4, 3 / 4])
    assert [m["recall"]["night"][k] for k in labels] == pytest.approx([0, 0, 1 / 2])
    assert [m["recall"]["all"][k] for k in labels] == pytest.approx([1 / 6, 3 / 6, 4 / 6])
    assert m["num_queries"] == {"all": 6, "day": 4, "night": 2}
    assert m["num_missing"] == {"all": 1, "day": 1, "night": 0}
    # medians over the estimated queries: day t (0, 0.3, 0.09) → 0.09, night (1, 6) → 3.5
    assert m["median_translation_m"]["day"] == pytest.approx(0.09)
    assert m["median_translation_m"]["night"] == pytest.approx(3.5)
    assert m["median_rotation_deg"]["day"] == pytest.approx(0.0, abs=1e-6)
    assert m["median_rotation_deg"]["night"] == pytest.approx(4.0)


def test_translation_only_thresholds(example):
    est, gt, conditions = example
    m = evaluate(est, gt, conditions, EvaluationConfig.fourseasons())
    assert m["threshold_labels"] == ["0.1m", "0.2m", "0.5m"]
    assert list(m["recall"]["day"].values()) == pytest.approx([2 / 4, 2 / 4, 3 / 4])
    assert list(m["recall"]["night"].values()) == pytest.approx([0, 0, 0])


def test_missing_queries_are_failures():
    gt = {f"q{i}.jpg": at([i, 0, 0]) for i in range(4)}
    m = evaluate({"q0.jpg": at([0, 0, 0])}, gt)
    assert all(v == pytest.approx(0.25) for v in m["recall"]["all"].values())
    assert m["num_missing"]["all"] == 3
    m = evaluate({"q1.jpg": None}, gt)
    assert all(v == 0 for v in m["recall"]["all"].values())
    assert m["median_translation_m"]["all"] is None


def test_csv_json_and_table_written(example, tmp_path):
    est, gt, conditions = example
    details = {"query/day/d2.jpg": {"inliers": 57, "fallback": False}, "query/day/d4.jpg": {"fallback": True}}
    m = evaluate(est, gt, conditions, EvaluationConfig.aachen(), tmp_path / "eval", details=details)
    with open(tmp_path / "eval" / "errors.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["name"] for r in rows] == sorted(n for n, p in gt.items() if p is not None)
    by_name = {r["name"]: r for r in rows}
    assert by_name["query/day/d4.jpg"]["estimated"] == "0"
    assert by_name["query/day/d4.jpg"]["t_err_m"] == "inf"
    assert float(by_name["query/day/d2.jpg"]["t_err_m"]) == pytest.approx(0.3)
    assert by_name["query/day/d2.jpg"]["0.5m,5deg"] == "1" and by_name["query/day/d2.jpg"]["0.25m,2deg"] == "0"
    assert by_name["query/night/n1.jpg"]["condition"] == "night"
    assert (by_name["query/day/d2.jpg"]["inliers"], by_name["query/day/d2.jpg"]["fallback"]) == ("57", "0")
    assert (by_name["query/day/d4.jpg"]["inliers"], by_name["query/day/d4.jpg"]["fallback"]) == ("", "1")
    saved = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert saved["recall"] == m["recall"]
    assert saved["config"]["thresholds"] == [[0.25, 2.0], [0.5, 5.0], [5.0, 10.0]]
    table = format_recall_table(m)
    assert "| day | 4 (1 missing) | 25.0 | 75.0 | 75.0 | 0.090 |" in table
    assert table.splitlines()[-1].startswith("| all | 6 (1 missing) | 16.7 | 50.0 | 66.7 |")
    assert (tmp_path / "eval" / "recall.md").read_text().strip() == table


def test_cli_evaluate(example, tmp_path, capsys):
    from semloc.cli import main

    est, gt, conditions = example
    write_submission(tmp_path / "results.txt", est)
    write_submission(tmp_path / "gt.txt", {k: v for k, v in gt.items() if v is not None})
    (tmp_path / "conditions.txt").write_text("".join(f"{k} {v}\n" for k, v in conditions.items()))
    rc = main(
        [
            "evaluate",
            "--results",
            str(tmp_path / "results.txt"),
            "--gt",
            str(tmp_path / "gt.txt"),
            "--conditions",
            str(tmp_path / "conditions.txt"),
            "--output",
            str(tmp_path / "out"),
        ]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "| night | 2 | 0.0 | 0.0 | 50.0 |" in out
    assert (tmp_path / "out" / "errors.csv").exists()
    (tmp_path / "bad.txt").write_text("x.jpg 1 0 0\n")
    rc = main(["evaluate", "--results", str(tmp_path / "bad.txt"), "--gt", str(tmp_path / "gt.txt")])
    assert rc == 2


def test_bad_thresholds_rejected():
    with pytest.raises(ValueError, match="thresholds"):
        EvaluationConfig(thresholds=[[0.0, 2.0]])


def test_threshold_type_parses_labels_and_applies():
    from semloc.evaluation import Threshold

    assert Threshold.parse([0.25, 2]) == Threshold(0.25, 2.0) == (0.25, 2.0)
    assert Threshold.parse([0.1, 0]) == Threshold.parse([0.1, None]) == Threshold.parse([0.1]) == Threshold(0.1)
    assert Threshold(0.25, 2.0).label == "0.25m,2deg" and Threshold(0.1).label == "0.1m"
    assert Threshold(0.1).as_list() == [0.1, 0.0]
    assert Threshold(0.5, 5).passes(0.5, 5.0) and not Threshold(0.5, 5).passes(0.5, 5.01)
    assert Threshold(0.1).passes(0.05, 170.0)  # translation only
    assert not Threshold(5, 10).passes(float("inf"), 0.0) and not Threshold(5, 10).passes(0.0, float("nan"))
    for bad in ([], [None, 2], [0, 2], [-1, 2], [1, 2, 3]):
        with pytest.raises(ValueError, match="threshold"):
            Threshold.parse(bad)


def test_metrics_dataclass_round_trips_through_json(example, tmp_path):
    from semloc.evaluation import Metrics, Threshold

    est, gt, conditions = example
    m = evaluate(est, gt, conditions, EvaluationConfig.aachen(), tmp_path)
    assert isinstance(m, Metrics)
    assert m.conditions == ["day", "night", "all"]
    assert m.recall_at(Threshold(0.5, 5.0), "day") == pytest.approx(3 / 4)
    assert m.recall_at("5m,10deg") == m.recall_at(2) == pytest.approx(4 / 6)
    with pytest.raises(KeyError, match="dusk"):
        m.recall_at(0, "dusk")
    # the file the evaluation wrote loads back as the same record (it also holds the config)
    back = Metrics.load(tmp_path / "metrics.json")
    assert back.config is not None and back.config["thresholds"] == EvaluationConfig.aachen().thresholds
    assert {k: v for k, v in back.items() if k != "config"} == json.loads(json.dumps(dict(m)))
    m.save(tmp_path / "again.json")
    again = Metrics.load(tmp_path / "again.json")
    assert again == m and again.config is None and "config" not in again
    assert m.without_queries().queries == [] and len(m.queries) == 6
    # a 0.1.0 metrics dict (no translation_error, no files) reads the same
    old = {k: v for k, v in json.loads((tmp_path / "metrics.json").read_text()).items() if k not in ("files",)}
    old.pop("translation_error")
    assert Metrics.from_dict(old).recall == m.recall
    with pytest.raises(ValueError, match="broken.json: not a Metrics record: missing recall"):
        Metrics.from_dict({k: v for k, v in old.items() if k != "recall"}, source="broken.json")
