"""Matplotlib figures of a report (Agg backend, written as PNG next to the page)."""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from semloc.evaluation.thresholds import Threshold
from semloc.experiments.records import RunRecord  # noqa: E402

logger = logging.getLogger(__name__)

#: at most this many configurations are drawn as curves (the best-ranked ones)
MAX_CURVES = 8


def _save(fig: plt.Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90, bbox_inches="tight")
    plt.close(fig)
    return path


def _errors(records: Sequence[RunRecord], condition: str, rotation_max: float | None) -> np.ndarray:
    """Translation errors of all runs' queries in ``condition`` (inf when rotation exceeds the cap)."""
    errs = []
    for r in records:
        for q in r.queries:
            if (q.condition or "all") != condition:
                continue
            bad_rot = rotation_max is not None and not (math.isfinite(q.r_err) and q.r_err <= rotation_max)
            errs.append(math.inf if bad_rot else q.t_err)
    return np.array(errs, dtype=float)


def recall_curves(
    records_by_config: dict[str, list[RunRecord]],
    order: Sequence[str],
    labels: dict[str, str],
    conditions: Sequence[str],
    thresholds: Sequence[tuple[float, float | None]],
    path: Path,
) -> Path:
    """Recall vs translation-error threshold, one panel per condition, one curve per configuration.

    Rotation is capped at the loosest benchmark rotation threshold (if any); the benchmark's own
    (metres, degrees) thresholds are marked with dots on each curve.
    """
    rot_cap = max((r for _, r in thresholds if r is not None), default=None)
    t_max = max(t for t, _ in thresholds)
    xs = np.logspace(math.log10(min(t for t, _ in thresholds) / 10), math.log10(t_max * 2), 200)
    fig, axes = plt.subplots(1, len(conditions), figsize=(5.2 * len(conditions), 4), squeeze=False)
    for ax, cond in zip(axes[0], conditions):
        for i, cid in enumerate(list(order)[:MAX_CURVES]):
            errs = _errors(records_by_config.get(cid, []), cond, rot_cap)
            if not len(errs):
                continue
            ys = 100.0 * (errs[None, :] <= xs[:, None]).mean(axis=1)
            (line,) = ax.plot(xs, ys, label=labels.get(cid, cid), lw=2 if i == 0 else 1.2)
            for t, r in thresholds:
                recs = records_by_config[cid]
                vals = [
                    100.0
                    * np.mean([q.succeeds([Threshold(t, r)])[0] for q in rec.queries if (q.condition or "all") == cond])
                    for rec in recs
                ]
                ax.plot([t], [np.mean(vals)], "o", color=line.get_color(), ms=4)
        for t, _ in thresholds:
            ax.axvline(t, color="0.8", lw=0.8, zorder=0)
        ax.set_xscale("log")
        ax.set_ylim(0, 100)
        ax.set_xlabel("translation error threshold [m]" + (f" (rotation ≤ {rot_cap:g}°)" if rot_cap else ""))
        ax.set_ylabel("queries localized [%]")
        ax.set_title(cond)
        ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=7, loc="lower right")
    return _save(fig, path)


def _wrap(label: str, limit: int = 60) -> str:
    """A configuration label over several lines (one varied key per line)."""
    return "\n".join(part[:30] for part in label[: limit * 3].split(","))


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def sweep_series(configs: dict[str, dict]) -> list[tuple[tuple[str, ...], list[Any], list[list[str]]]]:
    """What the sweep plots show: ``(keys, values, config ids per value)`` rows.

    A one-factor-at-a-time study (configurations that each set one key, or one group of keys set
    together such as ``resize_max`` + ``resize_force``) gets one row per factor, and the unchanged
    configurations (the base) join each row at their own value of the factor, read from their full
    config (``values``). A grid, where every configuration sets the same several keys, gets one row
    per key with each point averaged over the other keys. Rows with fewer than two values are left out.
    """

    def values_of(s: dict, keys: tuple[str, ...]) -> Any:
        vals = tuple(s["params"].get(k, s.get("values", {}).get(k)) for k in keys)
        return vals[0] if len(vals) == 1 else vals

    factors = list(dict.fromkeys(tuple(sorted(s["params"])) for s in configs.values() if s["params"]))
    rows: list[tuple[tuple[str, ...], list[Any], list[list[str]]]] = []
    if len(factors) == 1 and len(factors[0]) > 1 and all(s["params"] for s in configs.values()):  # a grid
        groups = [((k,), [cid for cid in configs]) for k in factors[0]]
    else:
        base = [cid for cid, s in configs.items() if not s["params"] and s.get("values")]
        groups = [(f, [cid for cid, s in configs.items() if tuple(sorted(s["params"])) == f] + base) for f in factors]
    for keys, members in groups:
        by_value: dict[str, tuple[Any, list[str]]] = {}
        for cid in members:
            v = values_of(configs[cid], keys)
            by_value.setdefault(repr(v), (v, []))[1].append(cid)
        if len(by_value) < 2:
            continue
        items = list(by_value.values())
        if all(_is_number(v) for v, _ in items):
            items.sort(key=lambda item: item[0])
        rows.append((keys, [v for v, _ in items], [ids for _, ids in items]))
    return rows


def sweep_plots(analysis: Mapping[str, Any], path: Path) -> Path | None:
    """Recall at each threshold vs the value of every varied parameter (see :func:`sweep_series`)."""
    configs = analysis["configs"]
    rows = sweep_series(configs)
    if not rows:
        return None
    conds = analysis["conditions"]
    thr = analysis["threshold_labels"]
    fig, axes = plt.subplots(len(rows), len(conds), figsize=(4.6 * len(conds), 3.2 * len(rows)), squeeze=False)
    for axrow, (keys, values, members) in zip(axes, rows):
        numeric = all(_is_number(v) for v in values)
        xpos = values if numeric else list(range(len(values)))
        for ax, cond in zip(axrow, conds):
            for k, tl in enumerate(thr):
                means, spreads = [], []
                for ids in members:
                    runs = [
                        np.array(configs[c]["recall"][cond]["runs"])[:, k] for c in ids if cond in configs[c]["recall"]
                    ]
                    allv = np.concatenate(runs) if runs else np.array([np.nan])
                    means.append(float(np.mean(allv)))
                    spreads.append(float(np.std(allv)))
                ax.errorbar(xpos, means, yerr=spreads, marker="o", capsize=3, label=tl)
            ax.set_title(f"{cond}: {', '.join(keys)}", fontsize=9)
            ax.set_ylabel("recall [%]")
            ax.set_ylim(0, 100)
            if not numeric:
                ax.set_xticks(xpos)
                ax.set_xticklabels([str(v) for v in values], rotation=20, fontsize=7)
            elif len(values) > 2 and values[0] > 0 and values[-1] / values[0] >= 8:
                ax.set_xscale("log", base=2)
            ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=7)
    return _save(fig, path)


def query_statistics(
    records_by_config: dict[str, list[RunRecord]], order: Sequence[str], labels: dict[str, str], path: Path
) -> Path | None:
    """Box plots of per-query matches, 2D–3D correspondences and inliers (from the per-query logs)."""
    fields = [("num_matches", "matches"), ("num_correspondences", "2D–3D correspondences"), ("num_inliers", "inliers")]
    ids = [cid for cid in list(order)[:MAX_CURVES] if cid in records_by_config]
    data = {
        f: [[q.extra[f] for r in records_by_config[cid] for q in r.queries if f in q.extra] for cid in ids]
        for f, _ in fields
    }
    present = [(f, t) for f, t in fields if any(len(x) for x in data[f])]
    if not present:
        return None
    fig, axes = plt.subplots(1, len(present), figsize=(4.8 * len(present), 3.6), squeeze=False)
    for ax, (f, title) in zip(axes[0], present):
        vals = [np.asarray(x, float) if len(x) else np.array([np.nan]) for x in data[f]]
        ax.boxplot(vals, showfliers=False)
        ax.set_xticks(range(1, len(ids) + 1))
        ax.set_xticklabels([_wrap(labels.get(c, c)) for c in ids], rotation=35, ha="right", fontsize=7)
        ax.set_title(f"{title} per query", fontsize=9)
        ax.grid(alpha=0.3, axis="y")
    return _save(fig, path)


def keypoint_counts(counts: dict[str, dict[str, float]], path: Path) -> Path | None:
    """Bar chart of mean keypoints per image (total / static / dynamic) per configuration."""
    if not counts:
        return None
    names = list(counts)
    kinds = sorted({k for c in counts.values() for k in c})
    fig, ax = plt.subplots(figsize=(max(5, 1.2 * len(names)), 3.5))
    width = 0.8 / max(1, len(kinds))
    for i, kind in enumerate(kinds):
        ax.bar(np.arange(len(names)) + i * width, [counts[n].get(kind, 0) for n in names], width, label=kind)
    ax.set_xticks(np.arange(len(names)) + width * (len(kinds) - 1) / 2)
    ax.set_xticklabels([_wrap(n) for n in names], rotation=30, ha="right", fontsize=7)
    ax.set_ylabel("keypoints per image")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, path)
