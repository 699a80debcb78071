"""Turn finished run records into ranked tables with confidence intervals and significance.

* Recall per configuration, condition and threshold: the mean over seeded runs, its spread, and a
  bootstrap CI over queries (each query's success averaged over the runs, queries resampled).
* Schulze ranking over all (condition, threshold) mean percentages, and per condition.
* Significance of the winner against every other configuration: one-sided Wilcoxon and Friedman over
  the paired (condition, threshold, run) percentages (thesis §10.7), and per-query exact McNemar at
  each condition and threshold (the largest p over the runs, Holm-adjusted over the thresholds).
* "Combined": the best configuration of each condition merged into one submission (thesis Table 7.6,
  *Combined tuned HLoc*). It is chosen on the very queries it is scored on, so it is an optimistic
  figure, marked as such everywhere it appears.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from semloc.evaluation.thresholds import Threshold
from semloc.experiments.records import RunRecord, normalize_thresholds, threshold_label
from semloc.experiments.stats import (
    Interval,
    SchulzeResult,
    bootstrap_ci,
    friedman,
    holm,
    mcnemar_exact,
    rank_methods,
    wilcoxon_greater,
)
from semloc.geometry import Pose
from semloc.io.atomic import atomic_write_text
from semloc.io.poses import read_submission, write_submission
from semloc.io.records import JsonRecord, omit_none

logger = logging.getLogger(__name__)

COMBINED_ID = "combined"
COMBINED_LABEL = "Combined (best per condition)"
ALL = "all"


@dataclass
class ConditionStats:
    names: list[str]
    seeds: list[int]
    success: np.ndarray  # (queries, runs, thresholds) bool
    ci: list[Interval]

    @property
    def recall_runs(self) -> np.ndarray:  # (runs, thresholds) percent
        return 100.0 * self.success.mean(axis=0)

    @property
    def mean(self) -> np.ndarray:
        return self.recall_runs.mean(axis=0)

    @property
    def std(self) -> np.ndarray:
        r = self.recall_runs
        return r.std(axis=0, ddof=1) if len(r) > 1 else np.zeros(r.shape[1])

    def as_dict(self) -> dict:
        return {
            "n_queries": len(self.names),
            "seeds": self.seeds,
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
            "runs": self.recall_runs.tolist(),
            "ci": [i.as_dict() for i in self.ci],
        }


@dataclass
class ConfigStats:
    config_id: str
    label: str
    params: dict[str, Any]
    conditions: dict[str, ConditionStats]
    combined_from: dict[str, str] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    values: dict[str, Any] = field(default_factory=dict)  # every varied key's value in this config

    def percentages(self, conditions: Sequence[str], thresholds: Sequence[str]) -> dict[str, float]:
        out = {}
        for c in conditions:
            if c in self.conditions:
                for t, v in zip(thresholds, self.conditions[c].mean):
                    out[f"{c}@{t}"] = float(v)
        return out


def _condition_of(record: RunRecord, wanted: list[str]) -> dict[str, str]:
    """query name → analysis condition (unlabelled queries go to 'all')."""
    return {q.name: (q.condition or ALL) for q in record.queries if not wanted or (q.condition or ALL) in wanted}


def config_stats(
    records: list[RunRecord],
    thresholds: list[Threshold],
    conditions: list[str],
    n_resamples: int,
    level: float,
    seed: int,
) -> ConfigStats:
    """Per-condition successes of one configuration's runs, aligned by query name."""
    records = sorted(records, key=lambda r: r.seed)
    first = records[0]
    per_cond: dict[str, ConditionStats] = {}
    cond_names: dict[str, set[str]] = {}
    for r in records:
        for name, cond in _condition_of(r, conditions).items():
            cond_names.setdefault(cond, set()).add(name)
    for cond in sorted(cond_names):
        names = sorted(cond_names[cond])
        index = {n: i for i, n in enumerate(names)}
        success = np.zeros((len(names), len(records), len(thresholds)), dtype=bool)
        for j, r in enumerate(records):
            present = 0
            for q in r.queries:
                if q.name in index and (q.condition or ALL) == cond:
                    success[index[q.name], j] = q.succeeds(thresholds)
                    present += 1
            if present < len(names):
                logger.warning(
                    "%s seed %d lacks %d %s queries; they count as not localized",
                    r.label,
                    r.seed,
                    len(names) - present,
                    cond,
                )
        ci = bootstrap_ci(success.mean(axis=1), level=level, n_resamples=n_resamples, seed=seed)
        if not isinstance(ci, list):  # a (queries, thresholds) array gives one interval per threshold
            raise TypeError(f"expected one bootstrap interval per threshold, got {ci!r}")
        per_cond[cond] = ConditionStats(names, [r.seed for r in records], success, list(ci))
    timings = {}
    for key in sorted({k for r in records for k in r.timings}):
        vals = [r.timings[key] for r in records if key in r.timings]
        timings[key] = float(np.mean(vals))
    return ConfigStats(first.config_id, first.label, first.params, per_cond, timings=timings)


def _paired_percentages(a: ConfigStats, b: ConfigStats, conditions: list[str]) -> tuple[list[float], list[float], int]:
    """Paired (condition, threshold, run) percentages over the runs with common seeds."""
    xa, xb = [], []
    n_blocks = 0
    for c in conditions:
        if c not in a.conditions or c not in b.conditions:
            continue
        sa, sb = a.conditions[c], b.conditions[c]
        for seed in sorted(set(sa.seeds) & set(sb.seeds)):
            ra = sa.recall_runs[sa.seeds.index(seed)]
            rb = sb.recall_runs[sb.seeds.index(seed)]
            xa.extend(ra.tolist())
            xb.extend(rb.tolist())
            n_blocks += len(ra)
    return xa, xb, n_blocks


def _mcnemar(a: ConditionStats, b: ConditionStats, k: int) -> dict:
    """Exact McNemar at threshold ``k`` for each common seed; the largest p (every run must agree)."""
    common = sorted(set(a.names) & set(b.names))
    ia = [a.names.index(n) for n in common]
    ib = [b.names.index(n) for n in common]
    per_seed = []
    for seed in sorted(set(a.seeds) & set(b.seeds)):
        sa = a.success[ia, a.seeds.index(seed), k]
        sb = b.success[ib, b.seeds.index(seed), k]
        per_seed.append(mcnemar_exact(sa, sb))
    if not per_seed:
        return {"pvalue": 1.0, "p_greater": 1.0, "a_only": 0, "b_only": 0, "runs": 0}
    worst = max(per_seed, key=lambda t: t.extra["p_greater"])
    return {
        "pvalue": max(t.pvalue for t in per_seed),
        "p_greater": worst.extra["p_greater"],
        "a_only": int(sum(t.extra["a_only"] for t in per_seed)),
        "b_only": int(sum(t.extra["b_only"] for t in per_seed)),
        "runs": len(per_seed),
    }


def compare(best: ConfigStats, other: ConfigStats, conditions: list[str], thresholds: list[str], alpha: float) -> dict:
    """Is ``best`` significantly better than ``other``? All tests, in one JSON-able dict."""
    xa, xb, _ = _paired_percentages(best, other, conditions)
    out: dict[str, Any] = {"best": best.config_id, "other": other.config_id, "other_label": other.label}
    if xa:
        out["wilcoxon"] = wilcoxon_greater(xa, xb).as_dict()
        out["friedman"] = friedman(np.column_stack([xa, xb])).as_dict()
    per_query = []
    for c in conditions:
        if c not in best.conditions or c not in other.conditions:
            continue
        for k, t in enumerate(thresholds):
            m = _mcnemar(best.conditions[c], other.conditions[c], k)
            per_query.append({"condition": c, "threshold": t, **m})
    adjusted = holm([m["p_greater"] for m in per_query]) if per_query else []
    for m, p_adj in zip(per_query, adjusted):
        m["p_greater_holm"] = p_adj
        m["significant"] = bool(p_adj < alpha)
    out["mcnemar"] = per_query
    out["significant_wilcoxon"] = bool(xa) and out["wilcoxon"]["pvalue"] < alpha
    out["significant_any_threshold"] = any(m["significant"] for m in per_query)
    return out


def combined_stats(
    stats: dict[str, ConfigStats], by_condition: dict[str, SchulzeResult], overall: SchulzeResult
) -> ConfigStats:
    """Best configuration of each condition; among tied first places, the best overall one."""
    conds: dict[str, ConditionStats] = {}
    sources: dict[str, str] = {}
    for c, res in by_condition.items():
        tied = [cid for cid in res.order if res.ranks[cid] == 1]
        best = min(tied, key=overall.order.index)
        sources[c] = best
        conds[c] = stats[best].conditions[c]
    return ConfigStats(COMBINED_ID, COMBINED_LABEL, {}, conds, combined_from=sources)


def analyze(
    records: list[RunRecord],
    conditions: list[str] | None = None,
    thresholds: list[list[float]] | None = None,
    alpha: float = 0.05,
    n_resamples: int = 2000,
    level: float = 0.95,
    bootstrap_seed: int = 0,
    labels: dict[str, str] | None = None,
    ranking: str = "schulze-pr",
) -> Analysis:
    """Rankings, CIs, significance and the combined entry for ``records`` (:class:`Analysis`).
    ``ranking``: ``schulze-pr`` (Schulze proportional ranking, the benchmark's) or ``schulze``
    (beatpath order); see :func:`semloc.experiments.stats.rank_methods`."""
    if not records:
        raise ValueError("no finished runs to analyse")
    if thresholds:
        thr = normalize_thresholds(thresholds)
    else:
        thr = records[0].thresholds
        for r in records:
            if list(r.thresholds) != list(thr):
                raise ValueError(
                    f"runs use different thresholds ({r.label} seed {r.seed}: {r.thresholds} vs {thr}); "
                    "set 'thresholds' in the experiment file"
                )
    thr_labels = [threshold_label(t, r) for t, r in thr]
    by_config: dict[str, list[RunRecord]] = {}
    for r in records:
        by_config.setdefault(r.config_id, []).append(r)
    wanted = list(conditions or [])
    stats = {cid: config_stats(rs, thr, wanted, n_resamples, level, bootstrap_seed) for cid, rs in by_config.items()}
    if labels:
        for cid, s in stats.items():
            s.label = labels.get(cid, s.label)
    varied = list(dict.fromkeys(k for r in records for k in r.params))
    for cid, s in stats.items():  # the base (and any config not setting a key) has its value too
        s.values = {k: _dotted(by_config[cid][0].pipeline_config, k) for k in varied}
    conds = wanted or sorted({c for s in stats.values() for c in s.conditions})
    overall = rank_methods({cid: s.percentages(conds, thr_labels) for cid, s in stats.items()}, ranking)
    per_condition = {
        c: rank_methods({cid: s.percentages([c], thr_labels) for cid, s in stats.items()}, ranking) for c in conds
    }
    combined = combined_stats(stats, per_condition, overall) if len(conds) > 1 and len(stats) > 1 else None
    with_combined = None
    if combined is not None:
        pool = {cid: s.percentages(conds, thr_labels) for cid, s in stats.items()}
        pool[COMBINED_ID] = combined.percentages(conds, thr_labels)
        with_combined = rank_methods(pool, ranking)
    winner = stats[overall.order[0]]
    comparisons = [compare(winner, stats[cid], conds, thr_labels, alpha) for cid in overall.order[1:]]
    friedman_all = _friedman_all(stats, conds)
    return Analysis(
        thresholds=[[t, r] for t, r in thr],
        threshold_labels=thr_labels,
        conditions=conds,
        alpha=alpha,
        # as run: schulze-pr falls back to beatpath beyond its candidate limit
        ranking_method="schulze-pr" if hasattr(overall, "places") else "schulze",
        bootstrap={"n_resamples": n_resamples, "level": level, "seed": bootstrap_seed},
        configs={cid: _stats_dict(s) for cid, s in stats.items()},
        ranking=overall.as_dict(),
        ranking_by_condition={c: r.as_dict() for c, r in per_condition.items()},
        combined=None if combined is None else {**_stats_dict(combined), "note": COMBINED_NOTE},
        ranking_with_combined=None if with_combined is None else with_combined.as_dict(),
        significance={"reference": winner.config_id, "comparisons": comparisons, "friedman_all": friedman_all},
    )


@dataclass(eq=False)  # equality as a mapping: an Analysis equals the dict of its analysis.json
class Analysis(JsonRecord):
    """What ``semloc experiment analyze`` finds, saved as ``analysis.json``: per configuration the
    recall with confidence intervals (``configs``), the Schulze rankings overall and per condition,
    the combined entry, and the significance tests against the winner."""

    thresholds: list[list[float | None]]  # [metres, degrees]; degrees None = translation only
    threshold_labels: list[str]
    conditions: list[str]
    alpha: float
    ranking_method: str
    bootstrap: dict[str, Any]
    configs: dict[str, dict[str, Any]]
    ranking: dict[str, Any]
    ranking_by_condition: dict[str, dict[str, Any]]
    combined: dict[str, Any] | None
    ranking_with_combined: dict[str, Any] | None
    significance: dict[str, Any]
    experiment: str | None = omit_none()  # the experiment's name, when analysed from one

    @property
    def winner(self) -> str:
        """The config id ranked first overall."""
        return str(self.significance["reference"])

    def threshold_list(self) -> list[Threshold]:
        return normalize_thresholds(self.thresholds)


COMBINED_NOTE = (
    "best configuration of each condition merged into one submission (as the thesis's Combined tuned "
    "HLoc); selected on the same queries it is scored on, so it is optimistic"
)


def _dotted(config: dict, key: str) -> Any:
    """``config['a']['b']`` for ``'a.b'``; None where the config has no such key."""
    node: Any = config
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def _stats_dict(s: ConfigStats) -> dict:
    return {
        "config_id": s.config_id,
        "label": s.label,
        "params": s.params,
        "values": s.values,
        "recall": {c: cs.as_dict() for c, cs in s.conditions.items()},
        "combined_from": s.combined_from,
        "timings": s.timings,
    }


def _friedman_all(stats: dict[str, ConfigStats], conds: list[str]) -> dict | None:
    """Friedman over all configurations; blocks = (condition, threshold, seed) every one has."""
    if len(stats) < 2:
        return None
    ids = list(stats)
    blocks: list[list[float]] = []
    for c in conds:
        if not all(c in stats[i].conditions for i in ids):
            continue
        seeds = set.intersection(*(set(stats[i].conditions[c].seeds) for i in ids))
        for seed in sorted(seeds):
            rows = [stats[i].conditions[c].recall_runs[stats[i].conditions[c].seeds.index(seed)] for i in ids]
            blocks.extend(np.column_stack(rows).tolist())
    if not blocks:
        return None
    return {**friedman(np.array(blocks)).as_dict(), "configs": ids}


# ----------------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------------


def fmt_triplet(values: Sequence[float]) -> str:
    return " / ".join(f"{v:.1f}" for v in values)


def ranked_rows(analysis: Mapping[str, Any], ranking_key: str = "ranking_with_combined") -> list[dict]:
    """Rows for a ranked table: rank, label, per-condition recalls, significance vs the winner."""
    ranking = analysis.get(ranking_key) or analysis["ranking"]
    configs = dict(analysis["configs"])
    if analysis.get("combined"):
        configs[COMBINED_ID] = analysis["combined"]
    sig = {c["other"]: c for c in analysis["significance"]["comparisons"]}
    rows = []
    for cid in ranking["order"]:
        s = configs[cid]
        comp = sig.get(cid)
        rows.append(
            {
                "rank": ranking["ranks"][cid],
                "config_id": cid,
                "label": s["label"],
                "combined": cid == COMBINED_ID,
                "recall": {c: s["recall"][c]["mean"] for c in analysis["conditions"] if c in s["recall"]},
                "ci": {c: s["recall"][c]["ci"] for c in analysis["conditions"] if c in s["recall"]},
                "wilcoxon_p": None if comp is None or "wilcoxon" not in comp else comp["wilcoxon"]["pvalue"],
                "mcnemar_significant": None if comp is None else comp["significant_any_threshold"],
                "is_reference": cid == analysis["significance"]["reference"],
            }
        )
    return rows


def summary_markdown(analysis: Mapping[str, Any], title: str = "") -> str:
    conds = analysis["conditions"]
    thr = " / ".join(analysis["threshold_labels"])
    lines = []
    if title:
        lines += [f"## {title}", ""]
    method = {"schulze": "the Schulze (beatpath) method"}.get(
        analysis.get("ranking_method", "schulze"), "Schulze proportional ranking"
    )
    lines.append(f"Recall [%] at {thr}, mean over runs; ranked by {method} over all thresholds.")
    lines.append("")
    head = "| Rank | Method | " + " | ".join(f"{c} [%]" for c in conds) + " | Wilcoxon p vs #1 | per-query (McNemar) |"
    lines += [head, "|" + "---|" * (4 + len(conds))]
    for row in ranked_rows(analysis):
        label = f"**{row['label']}** †" if row["combined"] else row["label"]
        cells = [fmt_triplet(row["recall"].get(c, [])) for c in conds]
        if row["is_reference"]:
            w, m = "reference", "reference"
        elif row["combined"]:
            w, m = "—", "—"
        else:
            w = "—" if row["wilcoxon_p"] is None else f"{row['wilcoxon_p']:.3f}"
            m = "significant" if row["mcnemar_significant"] else "n.s."
        lines.append(f"| {row['rank']} | {label} | " + " | ".join(cells) + f" | {w} | {m} |")
    if analysis.get("combined"):
        src = ", ".join(
            f"{c}: {analysis['configs'][cid]['label']}" for c, cid in analysis["combined"]["combined_from"].items()
        )
        lines += ["", f"† {COMBINED_LABEL}: {src} — {COMBINED_NOTE}."]
    for cond, ranking in analysis["ranking_by_condition"].items():
        lines += ["", f"### {cond}", "", f"| Rank | Method | {cond} [%] | CI (bootstrap) |", "|---|---|---|---|"]
        for cid in ranking["order"]:
            rec = analysis["configs"][cid]["recall"].get(cond)
            if rec is not None:
                ci = " / ".join(f"{c['low']:.1f}–{c['high']:.1f}" for c in rec["ci"])
                lines.append(
                    f"| {ranking['ranks'][cid]} | {analysis['configs'][cid]['label']} | {fmt_triplet(rec['mean'])} | {ci} |"
                )
    fa = analysis["significance"].get("friedman_all")
    if fa:
        lines += [
            "",
            f"Friedman over all {len(fa['configs'])} configurations: chi2 = {fa['statistic']:.2f}, "
            f"p = {fa['pvalue']:.3g} ({fa['n']} blocks of condition × threshold × run).",
        ]
    lines += [
        "",
        f"Significance at alpha = {analysis['alpha']}: Wilcoxon = one-sided signed-rank over paired "
        "(condition, threshold, run) percentages; McNemar = exact binomial on discordant queries, the largest "
        "p over runs, Holm-adjusted over conditions × thresholds; 'significant' = #1 is better at one threshold at least.",
    ]
    return "\n".join(lines) + "\n"


def write_analysis(exp_dir: str | Path, analysis: Mapping[str, Any], title: str = "") -> tuple[Path, Path]:
    exp_dir = Path(exp_dir)
    a = atomic_write_text(exp_dir / "analysis.json", json.dumps(dict(analysis), indent=1))
    s = atomic_write_text(exp_dir / "summary.md", summary_markdown(analysis, title))
    return a, s


def _names_by_condition(records: list[RunRecord]) -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for r in records:
        for q in r.queries:
            out.setdefault(q.condition or ALL, set()).add(q.name)
    return out


def write_combined_submission(
    exp_dir: str | Path, analysis: Mapping[str, Any], records: list[RunRecord]
) -> Path | None:
    """Merge the best configuration of each condition into ``combined/poses.txt``.

    Uses each source configuration's lowest-seed run and its ``artifacts['poses']`` submission file
    (lines ``name qw qx qy qz tx ty tz``; names matched in full or by basename). Writes
    ``combined/sources.json`` saying where every condition came from. Returns None when the
    analysis has no combined entry or a source has no poses file.
    """
    combined = analysis.get("combined")
    if not combined:
        return None
    merged: dict[str, Pose] = {}
    sources = {}
    for cond, cid in combined["combined_from"].items():
        runs = sorted((r for r in records if r.config_id == cid), key=lambda r: r.seed)
        if not runs or not runs[0].artifacts.get("poses"):
            logger.warning("combined submission skipped: %s has no poses file", cid)
            return None
        run = runs[0]
        poses = Path(run.artifacts["poses"])
        wanted = _names_by_condition([run]).get(cond, set())
        keys = wanted | {Path(n).name for n in wanted}
        picked = {name: pose for name, pose in read_submission(poses).items() if name in keys}
        merged.update(picked)
        sources[cond] = {
            "config_id": cid,
            "label": analysis["configs"][cid]["label"],
            "seed": run.seed,
            "poses": str(poses),
            "queries": len(picked),
        }
    out = Path(exp_dir) / "combined"
    atomic_write_text(out / "sources.json", json.dumps({"note": COMBINED_NOTE, "sources": sources}, indent=1))
    return write_submission(out / "poses.txt", merged, name_style="full")
