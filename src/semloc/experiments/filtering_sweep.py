"""The static-keypoint robustness sweep (thesis §10.3, Figures 10.3–10.6, Table 10.10).

A sweep point is the default stage table with one row inserted: ``subsample`` (before
``query_matches``) keeps a seeded random share of each query's *static* and *dynamic* keypoints
(:func:`~semloc.semantics.filtering.subsample_features`), and ``query_matches`` and ``localization``
read its features instead of the full ones (:func:`sweep_table`). Every point runs that table with
:func:`~semloc.pipeline.run.run_pipeline` on the pipeline's stage cache, so features, segmentation
masks, reference pairs and matches, the model and the query pairs are computed once and are cache
hits for every point; only subsample, query matching, localization and the evaluation run per point.
Run ``r`` has seed ``seed + r`` (recorded): it is the pipeline's ``seed`` of the point, so it seeds
both the keypoint draw and the localization RANSAC, and it is part of those stages' keys.

Outputs in ``output_dir``::

    sweep.csv                    static %, dynamic %, run, seed, kept keypoints, recall per threshold
    sweep_all.png                every threshold: solid = with dynamic keypoints, dashed = without
    sweep_<threshold>.png        one figure per threshold
    keypoint_stats.md            Table 10.10-like keypoint statistics of the queries (and references)
    summary.json                 the sweep config, seeds, files
    points/<point>/result.json   one finished point's row, with the keys of its per-point stages

Resuming is the stage cache: a killed sweep reruns only the stages that did not finish; a point
whose row names the key of a finished localization stage (and of the same evaluation: config and
query ground truth, :func:`evaluation_key`) is read back, not redone.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from semloc.config import config_hash, field, replace, to_dict
from semloc.datasets.base import LocalizationDataset
from semloc.evaluation.metrics import Metrics
from semloc.experiments.records import QueryOutcome, RunRecord, normalize_thresholds
from semloc.io.atomic import atomic_write_text
from semloc.io.features import FeaturesFile
from semloc.pipeline.config import PipelineConfig
from semloc.pipeline.run import PipelineResult, run_pipeline
from semloc.pipeline.stages import (
    MARKER,
    STAGES,
    DatasetFingerprint,
    Stage,
    StageRun,
    StageSpec,
    StageTableError,
    insert_stage,
    plan_stages,
    replace_stage,
)
from semloc.semantics.cityscapes import parse_groups
from semloc.semantics.filtering import format_stats_table, keypoint_statistics, subsample_features

logger = logging.getLogger(__name__)

DEFAULT_STATIC_LEVELS = [round(1.0 - 0.05 * i, 2) for i in range(20)]  # 1.00, 0.95, ..., 0.05

#: the stages a sweep point computes itself (every other stage is shared by all points)
POINT_STAGES = ("subsample", "query_matches", "localization")
#: the per-point stages ``keep_files: false`` deletes once the point's row is written (the large files)
BULKY_STAGES = ("subsample", "query_matches")


@dataclass
class SweepConfig:
    static_levels: list[float] = field(DEFAULT_STATIC_LEVELS, help="shares of static query keypoints kept")
    dynamic_levels: list[float] = field([1.0, 0.0], help="shares of dynamic query keypoints kept")
    runs: int = field(1, help="repetitions; run r draws its subsets (and RANSAC) with seed + r")
    seed: int = field(0, help="seed of run 0")
    groups: list[str] = field(["human", "vehicle"], help="dynamic groups (Eq. 10.1)")
    margin: int = field(0, help="mask dilation (px) before labelling")
    keep_files: bool = field(
        False,
        help="keep each point's subsample and query_matches stage folders (its query features and matches) "
        "in the stage cache; false deletes them once the point's row is written (its localization stage "
        "and row stay, so a rerun reads the point back; a point whose localization folder is gone is "
        "recomputed)",
    )

    def __post_init__(self) -> None:
        if self.runs < 1:
            raise ValueError(f"runs must be >= 1, got {self.runs}")
        if not self.static_levels or not self.dynamic_levels:
            raise ValueError("static_levels and dynamic_levels need at least one share each")
        for v in list(self.static_levels) + list(self.dynamic_levels):
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"keypoint shares must lie in [0, 1], got {v}")
        self.groups = parse_groups(self.groups)


# -- the sweep's stage table --------------------------------------------------------------------------


def _row(table: Sequence[StageSpec], name: str) -> StageSpec:
    for spec in table:
        if spec.name == name:
            return spec
    raise StageTableError(f"no stage {name!r} in the table; stages: {', '.join(s.name for s in table)}")


def _subsample(run: StageRun) -> dict[str, Path]:
    """The ``subsample`` stage: the queries' features with a seeded share of their static and dynamic
    keypoints kept (only the queries: matching reads the references from the unchanged features)."""
    point = run.spec.config(run.conf)
    path = subsample_features(
        run.input("features"),
        run.input("masks"),
        point["static"],
        point["dynamic"],
        point["seed"],
        [q.name for q in run.dataset.queries],
        run.dir / "features.h5",
        point["groups"],
        point["margin"],
        only_selected=True,
    )
    return {"features": path}


def _always(conf: PipelineConfig) -> bool:
    return True


def _with_masks(table: Sequence[StageSpec]) -> tuple[StageSpec, ...]:
    """``table`` with the segmentation stage run even without masking or filtering: the sweep labels
    keypoints by its masks (its key is that of the segmentation stage, so the masks are shared)."""
    return replace_stage(table, "segmentation", applies=_always)


def sweep_table(
    static: float,
    dynamic: float,
    groups: Sequence[str],
    margin: int,
    table: Sequence[StageSpec] = STAGES,
) -> tuple[StageSpec, ...]:
    """The stage table of one sweep point: ``table`` with ``subsample`` inserted before
    ``query_matches``, and query matching and localization reading its features.

    ``subsample`` reads the features localization would use (``features`` or ``filter``) and the
    segmentation masks; its config is the point (static and dynamic share, the pipeline ``seed``,
    groups, margin), so its key, and those of the two stages after it, differ per point while every
    other stage keeps its key and is shared."""
    table = _with_masks(table)
    matches_inputs = _row(table, "query_matches").inputs
    loc_inputs = _row(table, "localization").inputs
    groups, static, dynamic, margin = list(groups), float(static), float(dynamic), int(margin)

    def config(conf: PipelineConfig) -> dict[str, Any]:
        return {"static": static, "dynamic": dynamic, "seed": conf.seed, "groups": groups, "margin": margin}

    def inputs(conf: PipelineConfig) -> dict[str, str]:
        return {"features": loc_inputs(conf)["features"], "masks": "segmentation.masks"}

    def rewired(
        base: Callable[[PipelineConfig], dict[str, str]], args: tuple[str, ...]
    ) -> Callable[[PipelineConfig], dict[str, str]]:
        def wiring(conf: PipelineConfig) -> dict[str, str]:
            wired = dict(base(conf))
            return {**wired, **{a: "subsample.features" for a in args if a in wired}}

        return wiring

    subsample = StageSpec(
        "subsample",
        _subsample,
        config=config,
        outputs=("features",),
        inputs=inputs,
        dataset=("queries",),
        help="sweep point: a seeded share of each query's static and dynamic keypoints (thesis §10.3)",
    )
    table = insert_stage(table, subsample, before="query_matches")
    table = replace_stage(table, "query_matches", inputs=rewired(matches_inputs, ("features",)))
    # progressive localization matches itself: its query features are the subsample's too
    return replace_stage(table, "localization", inputs=rewired(loc_inputs, ("features", "query_features")))


# -- running it ---------------------------------------------------------------------------------------


@dataclass
class SweepContext:
    """What every point shares, from the pipeline run."""

    features: Path  # features the pipeline localizes with (queries and references)
    masks: Path


def _context(dataset: LocalizationDataset, conf: PipelineConfig, pipeline_dir: Path) -> SweepContext:
    table = _with_masks(STAGES)
    result = run_pipeline(dataset, conf, pipeline_dir, table)
    features = result.output(*_row(table, "localization").inputs(conf)["features"].split(".", 1))
    return SweepContext(Path(features), Path(result.output("segmentation", "masks")))


def point_label(static: float, dynamic: float) -> str:
    """``static030-dynamic000``: a point's name without its run (the label of its run records)."""
    return f"static{round(100 * static):03d}-dynamic{round(100 * dynamic):03d}"


def point_name(static: float, dynamic: float, run: int) -> str:
    return f"{point_label(static, dynamic)}-run{run}"


def row_record(row: dict[str, Any]) -> RunRecord:
    """A point's row as a run record (label :func:`point_label`, the row's seed, its per-query errors)."""
    label = point_label(row["static"], row["dynamic"])
    queries = [
        QueryOutcome(
            q["name"],
            q.get("condition") or "",
            math.inf if q.get("t_err") is None else float(q["t_err"]),
            math.inf if q.get("r_err") is None else float(q["r_err"]),
        )
        for q in row.get("queries", [])
    ]
    return RunRecord(
        config_id=label,
        label=label,
        seed=int(row["seed"]),
        params={"static": row["static"], "dynamic": row["dynamic"]},
        pipeline_config={},
        thresholds=normalize_thresholds(row.get("thresholds", [])),
        queries=queries,
        timings=dict(row.get("timings", {})),
    )


def point_config(conf: PipelineConfig, seed: int) -> PipelineConfig:
    """The pipeline config of a point of run seed ``seed``: the same config with ``seed`` set."""
    return replace(conf, {"seed": int(seed)})


def _keypoints(features: Path, names: Sequence[str]) -> int:
    with FeaturesFile(features) as fh:
        return sum(fh.num_keypoints(n) for n in names)


def evaluation_key(dataset: LocalizationDataset, conf: PipelineConfig) -> str:
    """What a point's recall depends on beyond its localization stage: the evaluation config and the
    query ground truth (poses and conditions). A row is read back only when it is unchanged."""
    truth = DatasetFingerprint(dataset).part("query_poses")
    conditions = sorted((q.name, q.condition) for q in dataset.queries)
    return config_hash({"evaluation": to_dict(conf.evaluation), "ground_truth": truth, "conditions": conditions})


def _query_rows(metrics: Metrics) -> dict[str, Any]:
    """A point's per-query errors (for the paired tests of :mod:`semloc.experiments.pooled`)."""
    rows = [
        {k: q.get(k) for k in ("name", "condition", "t_err", "r_err", "estimated") if k in q} for q in metrics.queries
    ]
    return {"thresholds": metrics.thresholds, "queries": rows}


def _evaluate_stage(dataset: LocalizationDataset, conf: PipelineConfig, stage: Stage) -> Metrics:
    """The evaluation of a finished localization stage's poses (read from its marker)."""
    from semloc.evaluation.evaluate import evaluate
    from semloc.io.poses import read_submission

    outputs = json.loads((stage.dir / MARKER).read_text())["outputs"]
    poses = read_submission(stage.dir / outputs["poses"])
    gt = {q.name: q.pose for q in dataset.queries if q.pose is not None}
    return evaluate(poses, gt, {q.name: q.condition for q in dataset.queries}, conf.evaluation)


def run_point(
    dataset: LocalizationDataset,
    conf: PipelineConfig,
    sweep: SweepConfig,
    static: float,
    dynamic: float,
    run: int,
    pipeline_dir: str | Path,
    row_path: str | Path,
    total: int,
) -> tuple[dict, PipelineResult | None]:
    """One point: its row and the pipeline result (None when the row was read back: it names the key
    of the point's localization stage, that stage is finished and the evaluation is unchanged)."""
    seed = sweep.seed + run
    pconf = point_config(conf, seed)
    table = sweep_table(static, dynamic, sweep.groups, sweep.margin)
    row_path = Path(row_path)
    planned = plan_stages(pconf, dataset, pipeline_dir, table)["localization"]
    evaluation = evaluation_key(dataset, pconf)
    if row_path.exists() and planned.finished():
        row = json.loads(row_path.read_text())
        if row.get("stages", {}).get("localization") == planned.hash and row.get("evaluation") == evaluation:
            if "queries" not in row:  # a row of an older sweep: its per-query errors from the stage's poses
                row.update(_query_rows(_evaluate_stage(dataset, pconf, planned)))
                atomic_write_text(row_path, json.dumps(row, indent=1))
            return row, None
    result = run_pipeline(dataset, pconf, pipeline_dir, table)
    if result.metrics is None:
        raise ValueError(f"dataset {dataset.name}: sweep point {row_path.parent.name} was not evaluated")
    queries = [q.name for q in dataset.queries]
    row = {
        "static": static,
        "dynamic": dynamic,
        "run": run,
        "seed": seed,
        "kept_keypoints": _keypoints(result.output("subsample", "features"), queries),
        "total_keypoints": total,
        "threshold_labels": list(result.metrics.threshold_labels),
        "recall": result.metrics.recall,
        "stages": {name: result.stages[name].hash for name in POINT_STAGES if name in result.stages},
        "evaluation": evaluation,
        **_query_rows(result.metrics),
        "timings": {
            "total": result.seconds,
            **{f"stage.{n}": st.seconds for n, st in result.stages.items() if not st.skipped},
        },
    }
    atomic_write_text(row_path, json.dumps(row, indent=1))
    if not sweep.keep_files:
        for name in BULKY_STAGES:
            if name in result.stages:
                shutil.rmtree(result.stages[name].dir, ignore_errors=True)
    return row, result


def run_filtering_sweep(
    dataset: LocalizationDataset,
    conf: PipelineConfig,
    sweep: SweepConfig,
    output_dir: str | Path,
    pipeline_dir: str | Path | None = None,
) -> dict[str, Path]:
    """Run (or resume) the sweep; returns the written files by kind. The stage cache is
    ``pipeline_dir`` (default ``output_dir/pipeline``; point it at another run's output folder to
    reuse its features, masks and model)."""
    output_dir = Path(output_dir)
    if not any(q.pose is not None for q in dataset.queries):
        raise ValueError(f"dataset {dataset.name}: the sweep needs query ground-truth poses")
    pipeline_dir = Path(pipeline_dir) if pipeline_dir else output_dir / "pipeline"
    ctx = _context(dataset, conf, pipeline_dir)
    queries = [q.name for q in dataset.queries]
    stats = {
        "queries": keypoint_statistics(
            ctx.features, ctx.masks, sweep.groups, queries, conf.features.max_keypoints, sweep.margin
        ),
        "references": keypoint_statistics(
            ctx.features,
            ctx.masks,
            sweep.groups,
            [r.name for r in dataset.references],
            conf.features.max_keypoints,
            sweep.margin,
        ),
    }
    files = {"stats": atomic_write_text(output_dir / "keypoint_stats.md", format_stats_table(stats) + "\n")}
    total = _keypoints(ctx.features, queries)
    points = [(s, d, r) for r in range(sweep.runs) for d in sweep.dynamic_levels for s in sweep.static_levels]
    records = []
    computed = 0
    for static, dynamic, run in tqdm(points, desc="filtering sweep", unit="point", disable=None):
        row_path = output_dir / "points" / point_name(static, dynamic, run) / "result.json"
        row, result = run_point(dataset, conf, sweep, static, dynamic, run, pipeline_dir, row_path, total)
        computed += result is not None
        records.append(row)
    logger.info("filtering sweep: %d points computed, %d read back", computed, len(points) - computed)
    files["csv"] = atomic_write_text(output_dir / "sweep.csv", sweep_csv(records))
    files.update(plot_sweep(records, output_dir))
    summary = {
        "sweep": to_dict(sweep),
        "seeds": [sweep.seed + r for r in range(sweep.runs)],
        "points_dir": str(output_dir / "points"),
        "points": {"computed": computed, "read_back": len(points) - computed},  # by this invocation
        "pipeline_dir": str(pipeline_dir),
        "files": {k: str(v) for k, v in files.items()},
        "keypoints": {
            k: {
                "images": s.images,
                "total": s.total,
                "static": s.static,
                "dynamic": s.dynamic,
                "per_group": s.per_group,
            }
            for k, s in stats.items()
        },
    }
    files["summary"] = atomic_write_text(output_dir / "summary.json", json.dumps(summary, indent=1))
    return files


def sweep_csv(records: Sequence[dict], condition: str = "all") -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    labels = records[0]["threshold_labels"] if records else []
    writer.writerow(
        [
            "static_pct",
            "dynamic_pct",
            "run",
            "seed",
            "kept_keypoints",
            "total_keypoints",
            *[f"recall_{t}" for t in labels],
        ]
    )
    for r in sorted(records, key=lambda r: (r["run"], -r["dynamic"], -r["static"])):
        writer.writerow(
            [
                round(100 * r["static"]),
                round(100 * r["dynamic"]),
                r["run"],
                r["seed"],
                r["kept_keypoints"],
                r["total_keypoints"],
                *[f"{100 * r['recall'][condition][t]:.2f}" for t in labels],
            ]
        )
    return buf.getvalue()


def read_sweep_csv(path: str | Path) -> list[dict[str, Any]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _curves(records: Sequence[dict], label: str, condition: str) -> dict[float, tuple[np.ndarray, np.ndarray]]:
    """dynamic share -> (static %, mean recall % over runs) sorted by static share."""
    out = {}
    for dyn in sorted({r["dynamic"] for r in records}, reverse=True):
        pts: dict[float, list[float]] = {}
        for r in records:
            if r["dynamic"] == dyn:
                pts.setdefault(r["static"], []).append(100 * r["recall"][condition][label])
        xs = sorted(pts)
        out[dyn] = (100 * np.array(xs), np.array([np.mean(pts[x]) for x in xs]))
    return out


def plot_sweep(records: Sequence[dict], output_dir: str | Path, condition: str = "all") -> dict[str, Path]:
    """Figures like the thesis's 10.3 (all thresholds) and 10.4–10.6 (one per threshold)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    output_dir = Path(output_dir)
    labels = records[0]["threshold_labels"] if records else []
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    files: dict[str, Path] = {}

    def draw(ax, label: str, color: str) -> None:
        for dyn, (x, y) in _curves(records, label, condition).items():
            style = "-" if dyn > 0 else "--"
            ax.plot(
                x,
                y,
                style,
                color=color,
                marker="o",
                markersize=3,
                label=f"{label}, {round(100 * dyn)} % dynamic KPs" if dyn > 0 else f"{label}, dynamic KPs removed",
            )

    def finish(fig, ax, path: Path) -> Path:
        ax.set_xlabel("kept static keypoints [%]")
        ax.set_ylabel("localized queries [%]")
        ax.invert_xaxis()
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        with _atomic_png(path) as tmp:
            fig.savefig(tmp, dpi=120, format="png")
        plt.close(fig)
        return path

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for i, label in enumerate(labels):
        draw(ax, label, colors[i % len(colors)])
    ax.set_title("localization vs kept static keypoints: all thresholds")
    files["plot_all"] = finish(fig, ax, output_dir / "sweep_all.png")
    for i, label in enumerate(labels):
        fig, ax = plt.subplots(figsize=(7, 4.5))
        draw(ax, label, colors[i % len(colors)])
        ax.set_title(f"localization vs kept static keypoints: {label}")
        safe = label.replace(",", "_").replace(".", "p")
        files[f"plot_{label}"] = finish(fig, ax, output_dir / f"sweep_{safe}.png")
    return files


def _atomic_png(path: Path):
    from semloc.io.atomic import atomic_path

    return atomic_path(path, suffix=".png")
