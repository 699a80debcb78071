"""The image-masking experiment (thesis Chapter 8, Table 8.1).

For every non-empty combination of the groups (15 for human, vehicle, sky, nature) plus the unmasked
baseline, run the whole pipeline with those groups blacked out in the images (query and reference,
``semantics.mask_side``), ``runs`` seeded times each, through the generic experiment framework
(``semloc.experiments.sweep``: resumable, shared stage cache, significance analysis). Then write the
Table 8.1-like table: mean recall per threshold per combination, sorted best first.

    semloc semantics masking --dataset data/tiny --output experiments/masking --runs 5

Outputs in the experiment folder, beside the framework's files (``plan.json``, ``configs/``,
``analysis.json``, ``summary.md``): ``masking_table.md`` and ``masking_table.csv``.
"""

from __future__ import annotations

import csv
import io
import logging
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from semloc.config import deep_merge
from semloc.experiments.config import ConfigurationSpec, ExperimentConfig
from semloc.experiments.records import RunRecord, threshold_label
from semloc.io.atomic import atomic_write_text
from semloc.semantics.cityscapes import combination_name, group_combinations

logger = logging.getLogger(__name__)

BASELINE = "none"


def masking_experiment(
    dataset: str | Path,
    base: dict[str, Any] | None = None,
    groups: Sequence[str] = ("human", "vehicle", "sky", "nature"),
    runs: int = 1,
    seeds: Sequence[int] = (),
    conditions: Sequence[str] = (),
    thresholds: Sequence[Sequence[float]] = (),
    provider: str = "labels",
    name: str = "masking",
    preset: str = "",
) -> ExperimentConfig:
    """The experiment: baseline + every non-empty combination of ``groups`` as mask_groups. ``base``
    is merged over the pipeline ``preset`` ('' = the built-in defaults)."""
    seg = {"semantics": {"segmentation": {"provider": provider}}}
    configs = [ConfigurationSpec(BASELINE, {"semantics.mask_groups": []})]
    configs += [
        ConfigurationSpec(combination_name(c), {"semantics.mask_groups": list(c)}) for c in group_combinations(groups)
    ]
    return ExperimentConfig(
        name=name,
        dataset=str(dataset),
        preset=preset,
        base=deep_merge(seg, base or {}),
        configurations=configs,
        runs=runs,
        seeds=list(seeds),
        conditions=list(conditions),
        thresholds=[list(t) for t in thresholds],
    )


def masking_rows(records: Iterable[RunRecord], condition: str | None = None) -> list[dict[str, Any]]:
    """One row per combination: label, runs, seeds, mean and std recall per threshold; sorted best first
    (by the recall at the tightest threshold, then the next ones, as Table 8.1)."""
    by_label: dict[str, list[RunRecord]] = {}
    for r in records:
        by_label.setdefault(r.label, []).append(r)
    rows = []
    for label, recs in by_label.items():
        recalls = np.array([r.recall(condition) for r in recs], float)
        rows.append(
            {
                "groups": label,
                "runs": len(recs),
                "seeds": sorted(r.seed for r in recs),
                "mean": recalls.mean(axis=0).tolist(),
                "std": recalls.std(axis=0).tolist(),
                "thresholds": [threshold_label(t, d) for t, d in recs[0].thresholds],
            }
        )
    rows.sort(key=lambda row: [-v for v in row["mean"]] + [row["groups"] != BASELINE, row["groups"]])
    return rows


def format_masking_table(rows: list[dict[str, Any]], title: str = "") -> str:
    if not rows:
        return "(no finished runs)"
    header = " / ".join(rows[0]["thresholds"])
    lines = [
        f"### {title}" if title else "",
        "",
        f"| Groups of classes | Recall [%] ({header}) | runs |",
        "|---|---|---|",
    ]
    for row in rows:
        recall = " / ".join(f"{m:.1f}" for m in row["mean"])
        lines.append(f"| {row['groups']} | {recall} | {row['runs']} |")
    return "\n".join(line for line in lines if line is not None).strip() + "\n"


def masking_csv(rows: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf)
    if rows:
        writer.writerow(
            ["groups", "runs", "seeds"]
            + [f"recall_{t}" for t in rows[0]["thresholds"]]
            + [f"std_{t}" for t in rows[0]["thresholds"]]
        )
        for row in rows:
            writer.writerow(
                [row["groups"], row["runs"], " ".join(map(str, row["seeds"]))]
                + [f"{v:.4f}" for v in row["mean"]]
                + [f"{v:.4f}" for v in row["std"]]
            )
    return buf.getvalue()


def write_masking_table(exp_dir: str | Path, records: list[RunRecord], conditions: Sequence[str] = ()) -> Path:
    """``masking_table.md`` (all queries, then each condition) and ``masking_table.csv`` (all queries)."""
    exp_dir = Path(exp_dir)
    rows = masking_rows(records)
    parts = [format_masking_table(rows, "all queries")]
    for cond in conditions or sorted({q.condition for r in records for q in r.queries if q.condition}):
        parts.append(format_masking_table(masking_rows(records, cond), f"condition: {cond}"))
    atomic_write_text(exp_dir / "masking_table.csv", masking_csv(rows))
    return atomic_write_text(exp_dir / "masking_table.md", "\n".join(parts))


def run_masking(
    exp: ExperimentConfig,
    exp_dir: str | Path,
    runner=None,
    analyze_runs: bool = True,
    work_dir: str | Path | None = None,
    progress: bool = True,
) -> Path:
    """Run (or resume) the masking experiment and write its tables; returns ``masking_table.md``.
    ``work_dir``: the pipeline's stage cache (default ``exp_dir/work``)."""
    from semloc.experiments.sweep import run_experiment

    result = run_experiment(exp, exp_dir, runner=runner, work_dir=work_dir, progress=progress)
    for cid, seed, err in result.failed:
        logger.error("masking: %s seed %d failed: %s", cid, seed, err)
    if not result.records:
        raise RuntimeError(f"masking experiment in {exp_dir}: no run finished")
    if analyze_runs:
        from semloc.experiments.analysis import analyze, write_analysis

        analysis = analyze(
            result.records,
            conditions=exp.conditions,
            thresholds=exp.thresholds,
            alpha=exp.alpha,
            n_resamples=exp.bootstrap.n_resamples,
            level=exp.bootstrap.level,
            bootstrap_seed=exp.bootstrap.seed,
            ranking=exp.ranking,
        )
        analysis.experiment = exp.name
        write_analysis(exp_dir, analysis, exp.name)
    return write_masking_table(exp_dir, result.records, exp.conditions)
