"""The static-keypoint robustness sweep (thesis §10.3, Figures 10.3–10.6, Table 10.10).

The pipeline runs once (features, reference model, query pairs — its stage cache is reused). Then for
every run ``r`` (seed ``seed + r``, recorded), every share of *dynamic* query keypoints kept (100 %
= the original method, 0 % = filtered) and every share of *static* ones kept (100, 95, …, 5 %), a
random subset of each query's keypoints is drawn (:func:`~semloc.semantics.filtering.subsample_features`),
and only matching, localization and evaluation are redone.

Outputs in ``output_dir``::

    sweep.csv                    static %, dynamic %, run, seed, kept keypoints, recall per threshold
    sweep_all.png                every threshold: solid = with dynamic keypoints, dashed = without
    sweep_<threshold>.png        one figure per threshold
    keypoint_stats.md            Table 10.10-like keypoint statistics of the queries (and references)
    summary.json                 the sweep config, seeds, files
    points/<level>/result.json   one finished point (resumable: finished points are not redone)
"""

from __future__ import annotations

import csv
import io
import json
import logging
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from tqdm import tqdm

from semloc.config import config_hash, field, from_dict, to_dict
from semloc.datasets.base import LocalizationDataset
from semloc.io.atomic import atomic_write_text

logger = logging.getLogger(__name__)

DEFAULT_STATIC_LEVELS = [round(1.0 - 0.05 * i, 2) for i in range(20)]  # 1.00, 0.95, ..., 0.05


@dataclass
class SweepConfig:
    static_levels: list[float] = field(DEFAULT_STATIC_LEVELS, help="shares of static query keypoints kept")
    dynamic_levels: list[float] = field([1.0, 0.0], help="shares of dynamic query keypoints kept")
    runs: int = field(1, help="repetitions; run r draws its subsets (and RANSAC) with seed + r")
    seed: int = field(0, help="seed of run 0")
    groups: list[str] = field(["human", "vehicle"], help="dynamic groups (Eq. 10.1)")
    margin: int = field(0, help="mask dilation (px) before labelling")
    keep_files: bool = field(False, help="keep each point's subsampled features and matches")

    def __post_init__(self) -> None:
        from semloc.semantics.cityscapes import parse_groups

        if self.runs < 1:
            raise ValueError(f"runs must be >= 1, got {self.runs}")
        for v in list(self.static_levels) + list(self.dynamic_levels):
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"keypoint shares must lie in [0, 1], got {v}")
        self.groups = parse_groups(self.groups)


@dataclass
class SweepContext:
    """What the sweep reuses from the pipeline run."""

    features: Path  # features the pipeline localizes with (queries and references)
    masks: Path
    model: Path
    query_pairs: Path


def _context(dataset: LocalizationDataset, conf, output_dir: Path, pipeline_dir: Path) -> SweepContext:
    from semloc.pipeline.run import run_pipeline
    from semloc.semantics.masks import dataset_masks

    result = run_pipeline(dataset, conf, pipeline_dir)
    stages = result.stages
    feats = stages["filter"].outputs["features"] if "filter" in stages else stages["features"].outputs["features"]
    masks = (
        stages["segmentation"].outputs["masks"]
        if "segmentation" in stages
        else dataset_masks(dataset, conf.semantics, output_dir)
    )
    return SweepContext(
        Path(feats), Path(masks), stages["mapping"].outputs["model"], stages["query_pairs"].outputs["pairs"]
    )


def point_name(static: float, dynamic: float, run: int) -> str:
    return f"static{round(100 * static):03d}-dynamic{round(100 * dynamic):03d}-run{run}"


def _run_point(
    dataset, conf, ctx: SweepContext, labels, static, dynamic, run, seed, sweep: SweepConfig, out: Path
) -> dict:
    from semloc.evaluation.evaluate import evaluate
    from semloc.io.poses import read_submission
    from semloc.localization import localize
    from semloc.localization.config import LocalizationConfig
    from semloc.matching.match import match
    from semloc.pipeline.stages import effective_localization, point_weights_for
    from semloc.semantics.filtering import subsample_features

    queries = [q.name for q in dataset.queries]
    feats = subsample_features(
        ctx.features,
        labels,
        static,
        dynamic,
        seed,
        queries,
        out / "features.h5",
        sweep.groups,
        sweep.margin,
        only_selected=True,
    )
    matches = match(ctx.query_pairs, feats, conf.matching, out / "matches.h5", features_ref=ctx.features)
    loc_conf = from_dict(LocalizationConfig, effective_localization(conf))
    weights = point_weights_for(loc_conf, Path(ctx.model), Path(feats))
    poses = localize(
        dataset.queries,
        ctx.model,
        feats,
        matches,
        ctx.query_pairs,
        loc_conf,
        out / "localization",
        seed,
        point_weights=weights,
    )
    gt = {q.name: q.pose for q in dataset.queries if q.pose is not None}
    metrics = evaluate(read_submission(poses), gt, {q.name: q.condition for q in dataset.queries}, conf.evaluation)
    with h5py.File(feats, "r") as fh:
        kept = int(sum(fh[n]["keypoints"].shape[0] for n in queries))
    total = int(sum(len(labels[n]) for n in queries))
    record = {
        "static": static,
        "dynamic": dynamic,
        "run": run,
        "seed": seed,
        "kept_keypoints": kept,
        "total_keypoints": total,
        "threshold_labels": metrics["threshold_labels"],
        "recall": metrics["recall"],
    }
    atomic_write_text(out / "result.json", json.dumps(record, indent=1))
    if not sweep.keep_files:
        for name in ("features.h5", "matches.h5"):
            (out / name).unlink(missing_ok=True)
    return record


def run_filtering_sweep(
    dataset: LocalizationDataset,
    conf,
    sweep: SweepConfig,
    output_dir: str | Path,
    pipeline_dir: str | Path | None = None,
) -> dict[str, Path]:
    """Run (or resume) the sweep; returns the written files by kind. The pipeline's stage cache is
    ``pipeline_dir`` (default ``output_dir/pipeline``; point it at another run's output folder to
    reuse its features and model)."""
    from semloc.semantics.filtering import dynamic_labels, format_stats_table, keypoint_statistics

    output_dir = Path(output_dir)
    if not any(q.pose is not None for q in dataset.queries):
        raise ValueError(f"dataset {dataset.name}: the sweep needs query ground-truth poses")
    ctx = _context(dataset, conf, output_dir, Path(pipeline_dir) if pipeline_dir else output_dir / "pipeline")
    queries = [q.name for q in dataset.queries]
    labels = dynamic_labels(ctx.features, ctx.masks, sweep.groups, queries, sweep.margin)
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
    key = config_hash(
        {
            "context": {k: str(v) for k, v in vars(ctx).items()},
            "matching": to_dict(conf.matching),
            "localization": to_dict(conf.localization),
            "groups": sweep.groups,
            "margin": sweep.margin,
        }
    )
    points = [(s, d, r) for r in range(sweep.runs) for d in sweep.dynamic_levels for s in sweep.static_levels]
    records = []
    for static, dynamic, run in tqdm(points, desc="filtering sweep", unit="point", disable=None):
        out = output_dir / "points" / key / point_name(static, dynamic, run)
        done = out / "result.json"
        if done.exists():
            records.append(json.loads(done.read_text()))
            continue
        if out.exists():  # a killed point: start it again from scratch
            shutil.rmtree(out)
        records.append(_run_point(dataset, conf, ctx, labels, static, dynamic, run, sweep.seed + run, sweep, out))
    files["csv"] = atomic_write_text(output_dir / "sweep.csv", sweep_csv(records))
    files.update(plot_sweep(records, output_dir))
    summary = {
        "sweep": to_dict(sweep),
        "seeds": [sweep.seed + r for r in range(sweep.runs)],
        "points_dir": str(output_dir / "points" / key),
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
