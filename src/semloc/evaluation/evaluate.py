"""Localization accuracy: recall at (metres, degrees) thresholds per condition, median errors, per-query CSV.

A query is localized at threshold ``(d, θ)`` if its camera centre is within ``d`` metres of the truth and
its rotation within ``θ`` degrees (``θ <= 0``: translation only, as in the 4Seasons benchmark). Queries
with ground truth but no estimate count as failures at every threshold (their errors are infinite).
Median errors are over the queries that have an estimate (``num_missing`` says how many do not).
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from semloc.config import field, to_dict
from semloc.errors import SemlocError
from semloc.evaluation.metrics import ALL, Metrics
from semloc.evaluation.thresholds import Threshold, parse_thresholds
from semloc.geometry import Pose, pose_error
from semloc.io.atomic import atomic_write_text

logger = logging.getLogger(__name__)


class EvaluationInputError(SemlocError, ValueError):
    """A conditions or results file that cannot be read; the message names the file and line."""


AACHEN_THRESHOLDS = [[0.25, 2.0], [0.5, 5.0], [5.0, 10.0]]
FOURSEASONS_THRESHOLDS = [[0.10, 0.0], [0.20, 0.0], [0.50, 0.0]]
_ROW_KEYS = ("name", "condition", "estimated", "t_err", "r_err")


@dataclass
class EvaluationConfig:
    """Thresholds and error definition of the localization evaluation."""

    thresholds: list[list[float]] = field(
        AACHEN_THRESHOLDS, help="[metres, degrees] pairs; degrees <= 0 = translation only (4Seasons)"
    )
    translation_error: str = field(
        "center", help="center: camera-centre distance; translation: |t_est - t_gt| (4Seasons relative poses)"
    )
    match_basenames: bool = field(True, help="match result names to GT names by basename when not equal")

    def __post_init__(self) -> None:
        for th in self.thresholds:
            if len(th) != 2:
                raise ValueError(f"thresholds: each entry must be [metres > 0, degrees], got {th}")
            try:
                Threshold.parse(th)
            except (TypeError, ValueError) as err:
                raise ValueError(f"thresholds: {err}") from None
        if self.translation_error not in ("center", "translation"):
            raise ValueError(f"translation_error: {self.translation_error!r} is not center or translation")

    @classmethod
    def aachen(cls) -> EvaluationConfig:
        """visuallocalization.net thresholds (0.25 m, 2°), (0.5 m, 5°), (5 m, 10°)."""
        return cls(thresholds=[list(t) for t in AACHEN_THRESHOLDS])

    @classmethod
    def fourseasons(cls, relative: bool = False) -> EvaluationConfig:
        """4Seasons: translation only at 0.10 / 0.20 / 0.50 m (``relative``: on ``T_query_from_ref`` translations)."""
        return cls(
            thresholds=[list(t) for t in FOURSEASONS_THRESHOLDS],
            translation_error="translation" if relative else "center",
        )


EVALUATION_PRESETS = {"aachen": EvaluationConfig.aachen, "4seasons": EvaluationConfig.fourseasons}


def threshold_label(th: Threshold | list[float] | tuple[float, float]) -> str:
    """``0.25m,2deg`` or ``0.1m`` (translation only): :attr:`Threshold.label`."""
    return Threshold.parse(th).label


def query_errors(estimate: Pose, truth: Pose, translation_error: str = "center") -> tuple[float, float]:
    """(translation error in metres, rotation error in degrees) of one query."""
    dt, dr = pose_error(estimate, truth)
    if translation_error == "translation":
        dt = float(np.linalg.norm(estimate.t - truth.t))
    return dt, dr


def align_names(estimates: Mapping[str, Any], gt_names: list[str], match_basenames: bool = True) -> dict[str, str]:
    """{gt name: estimate name}: exact names first, then (if unique on both sides) basenames."""
    mapping = {n: n for n in gt_names if n in estimates}
    if not match_basenames or len(mapping) == len(gt_names):
        return mapping

    def by_base(names) -> dict[str, str | None]:
        out: dict[str, str | None] = {}
        for n in names:
            b = PurePosixPath(n).name
            out[b] = None if b in out else n  # None marks an ambiguous basename
        return out

    est_base = by_base(estimates)
    gt_base = by_base(gt_names)
    for n in gt_names:
        if n in mapping:
            continue
        b = PurePosixPath(n).name
        est_name = est_base.get(b)
        if gt_base.get(b) == n and est_name is not None:
            mapping[n] = est_name
    return mapping


def _recalls(t: np.ndarray, r: np.ndarray, thresholds: list[Threshold]) -> dict[str, float]:
    out = {}
    for th in thresholds:
        ok = t <= th.metres
        if th.degrees is not None:
            ok &= r <= th.degrees
        out[th.label] = float(ok.mean()) if len(t) else 0.0
    return out


def _median(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(np.median(x)) if len(x) else None


def evaluate(
    estimates: Mapping[str, Pose | None],
    gt: Mapping[str, Pose | None],
    conditions: dict[str, str] | None = None,
    conf: EvaluationConfig | None = None,
    output_dir: Path | None = None,
    details: dict[str, dict] | None = None,
) -> Metrics:
    """Evaluate estimated world → camera poses against ground truth.

    ``gt`` keys define the evaluated queries (entries with pose None are skipped: secret GT);
    an estimate of None counts as missing;
    ``estimates`` may use the same names or basenames (submission files). ``conditions`` maps GT
    names to a condition (day / night / ...) for the per-condition split. ``details`` (by GT name,
    e.g. inliers / fallback from the localization log) become extra per-query columns. With
    ``output_dir``, writes ``errors.csv`` (one row per query), ``metrics.json`` and ``recall.md``.

    Returns :class:`~semloc.evaluation.metrics.Metrics` (``recall[cond][label]``, medians, counts,
    per-query rows) where ``cond`` runs over ``"all"`` and every condition.
    """
    conf = conf or EvaluationConfig()
    conditions = conditions or {}
    found = {k: v for k, v in estimates.items() if v is not None}  # None = not localized
    known = {n: p for n, p in gt.items() if p is not None}
    names = sorted(known)
    if not names:
        raise ValueError("no ground-truth poses to evaluate against")
    mapping = align_names(found, names, conf.match_basenames)
    unused = len(found) - len(set(mapping.values()))
    if unused:
        logger.warning("%d estimated poses have no ground truth and are ignored", unused)
    rows = []
    for n in names:
        est = mapping.get(n)
        if est is None:
            dt, dr = math.inf, math.inf
        else:
            dt, dr = query_errors(found[est], known[n], conf.translation_error)
        extra = {f"x_{k}" if k in _ROW_KEYS else k: v for k, v in (details or {}).get(n, {}).items()}
        rows.append(
            {
                "name": n,
                "condition": conditions.get(n, ""),
                "estimated": est is not None,
                "t_err": dt,
                "r_err": dr,
                **extra,
            }
        )
    groups = {ALL: rows}
    for cond in sorted({r["condition"] for r in rows if r["condition"]}):
        groups[cond] = [r for r in rows if r["condition"] == cond]
    metrics: dict = {
        "thresholds": [list(map(float, th)) for th in conf.thresholds],
        "threshold_labels": [th.label for th in parse_thresholds(conf.thresholds)],
        "translation_error": conf.translation_error,
        "recall": {},
        "median_translation_m": {},
        "median_rotation_deg": {},
        "num_queries": {},
        "num_missing": {},
    }
    for cond, group in groups.items():
        t = np.array([r["t_err"] for r in group], np.float64)
        r = np.array([r["r_err"] for r in group], np.float64)
        metrics["recall"][cond] = _recalls(t, r, parse_thresholds(conf.thresholds))
        metrics["median_translation_m"][cond] = _median(t)
        metrics["median_rotation_deg"][cond] = _median(r)
        metrics["num_queries"][cond] = len(group)
        metrics["num_missing"][cond] = int(sum(not g["estimated"] for g in group))
    metrics["queries"] = [{**row, "t_err": _finite(row["t_err"]), "r_err": _finite(row["r_err"])} for row in rows]
    result = Metrics.from_dict(metrics)
    if output_dir is not None:
        result.files = write_evaluation(result, rows, conf, Path(output_dir))
    return result


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def errors_csv(rows: list[dict], conf: EvaluationConfig) -> str:
    """Per-query CSV: name, condition, estimated, t_err_m, r_err_deg, one 0/1 column per threshold."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    thresholds = parse_thresholds(conf.thresholds)
    labels = [th.label for th in thresholds]
    extras = sorted({k for row in rows for k in row} - set(_ROW_KEYS))
    writer.writerow(["name", "condition", "estimated", "t_err_m", "r_err_deg", *labels, *extras])
    for row in rows:
        t, r = row["t_err"], row["r_err"]
        ok = [int(th.passes(t, r)) for th in thresholds]
        writer.writerow(
            [
                row["name"],
                row["condition"],
                int(row["estimated"]),
                f"{t:.6g}" if math.isfinite(t) else "inf",
                f"{r:.6g}" if math.isfinite(r) else "inf",
                *ok,
                *(_cell(row.get(k)) for k in extras),
            ]
        )
    return buf.getvalue()


def _json_default(value: Any) -> Any:
    """numpy scalars / arrays and paths in ``details``."""
    if hasattr(value, "tolist"):
        return value.tolist()
    return str(value)


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return str(int(value))
    if isinstance(value, (dict, list, tuple)):
        return json.dumps(value, default=_json_default)
    return str(value)


def write_evaluation(
    metrics: Mapping[str, Any], rows: list[dict], conf: EvaluationConfig, output_dir: Path
) -> dict[str, str]:
    """Write ``errors.csv``, ``metrics.json`` and ``recall.md`` into ``output_dir``; returns their paths."""
    output_dir.mkdir(parents=True, exist_ok=True)
    files = {
        "errors_csv": str(atomic_write_text(output_dir / "errors.csv", errors_csv(rows, conf))),
        "recall_md": str(atomic_write_text(output_dir / "recall.md", format_recall_table(metrics) + "\n")),
    }
    files["metrics_json"] = str(output_dir / "metrics.json")
    payload = {**metrics, "config": to_dict(conf), "files": files}
    atomic_write_text(output_dir / "metrics.json", json.dumps(payload, indent=2, default=_json_default) + "\n")
    return files


def format_recall_table(metrics: Mapping[str, Any], title: str | None = None) -> str:
    """A markdown table: one row per condition (``all`` last), recall in % per threshold, medians."""
    labels = metrics["threshold_labels"]
    conds = [c for c in metrics["recall"] if c != ALL] + [ALL]
    header = ["condition", "queries", *[_pretty_label(label) for label in labels], "median t (m)", "median R (°)"]
    lines = [f"**{title}**", ""] if title else []
    lines += ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    for c in conds:
        rec = [f"{100 * metrics['recall'][c][label]:.1f}" for label in labels]
        mt, mr = metrics["median_translation_m"][c], metrics["median_rotation_deg"][c]
        n, miss = metrics["num_queries"][c], metrics["num_missing"][c]
        count = f"{n}" + (f" ({miss} missing)" if miss else "")
        lines.append(
            "| "
            + " | ".join([c, count, *rec, "-" if mt is None else f"{mt:.3f}", "-" if mr is None else f"{mr:.2f}"])
            + " |"
        )
    return "\n".join(lines)


def _pretty_label(label: str) -> str:
    return label.replace("m,", " m, ").replace("deg", "°") if "deg" in label else label.replace("m", " m")


def read_conditions(path: str | Path) -> dict[str, str]:
    """A conditions file: ``name condition`` per line (``#`` comments) → {name: condition}."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"conditions file not found: {path}")
    out: dict[str, str] = {}
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 2:
            raise EvaluationInputError(f"{path}:{lineno}: expected 'name condition', got {line!r}")
        out[parts[0]] = parts[1]
    return out


def read_relocalization_dirs(
    results: str | Path, gt: str | Path
) -> tuple[dict[str, Pose], dict[str, Pose | None], dict[str, str]]:
    """4Seasons: (estimates, GT, conditions) from a folder of relative-pose submissions and the
    relocalization ground-truth files (a folder searched recursively, or one file).

    Submissions are paired with GT files by file name; entries are keyed ``<file>:<ref_ts>/<q_ts>`` and
    their condition is the file's split (``hard`` / ``moderate`` / ``easy``) or its name. A GT file
    without a submission counts as all-missing.
    """
    import re

    from semloc.io.poses import read_relocalization

    results, gt = Path(results), Path(gt)
    gt_files = (sorted(gt.rglob("relocalizationFile_*.txt")) or sorted(gt.glob("*.txt"))) if gt.is_dir() else [gt]
    est_poses: dict[str, Pose] = {}
    gt_poses: dict[str, Pose | None] = {}
    conditions: dict[str, str] = {}
    for gt_file in gt_files:
        entries = read_relocalization(gt_file)
        if not entries or entries[0].relative is None:
            continue  # a test split without poses
        m = re.search(r"_(hard|moderate|easy)\.txt$", gt_file.name)
        cond = m.group(1) if m else gt_file.stem
        for e in entries:
            key = f"{gt_file.name}:{e.ref_ts}/{e.query_ts}"
            gt_poses[key], conditions[key] = e.relative, cond
        sub = results / gt_file.name if results.is_dir() else results
        if sub.exists():
            for e in read_relocalization(sub):
                if e.relative is not None:
                    est_poses[f"{gt_file.name}:{e.ref_ts}/{e.query_ts}"] = e.relative
        else:
            logger.warning("no submission %s for ground truth %s", sub, gt_file)
    if not gt_poses:
        raise ValueError(f"{gt}: no relocalization ground truth with poses")
    return est_poses, gt_poses, conditions
