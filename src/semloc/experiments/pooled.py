"""Pooled statistics: every thesis claim tested per query across all cities.

For a claim row (a condition of a study against its baseline, :mod:`semloc.experiments.claims`)
the queries of every city are paired by (city, query name) and by run seed, then:

* **effect** — recall of the condition minus recall of the baseline, in percentage points, at each
  threshold (mean over the runs), with a seeded percentile **bootstrap CI** over the pooled queries
  (each query's success difference averaged over the runs, queries resampled with replacement);
* **exact McNemar** on success at each threshold (binomial on the discordant queries), run per
  seed; the reported p is the largest over the seeds (every run must agree), the counts are summed;
* **Wilcoxon signed-rank** (two-sided) on the per-query position errors (metres, mean over the
  runs; a query without a pose, or farther off than ``error_cap``, counts as ``error_cap``);
* **Holm** across the claim's rows × thresholds (McNemar) and across its rows (Wilcoxon);
* the same per city and per query condition (each with its own Holm family).

Verdict (:func:`verdict`; ``alpha``, ``margin`` from :class:`ClaimsConfig`), per row, on the
Holm-adjusted McNemar p-values:

* direction ``+`` / ``-``: **holds** if some threshold is significant with the effect in the thesis's
  direction and none is significant the other way; **does not hold** if some threshold is
  significant the other way, or if, at every threshold where the thesis reports an effect in its
  direction, the CI lies entirely short of the thesis's effect; else **inconclusive**;
* direction ``>=`` (at least as good): **holds** if no threshold is significant the other way and
  every CI's lower bound is at least ``-margin``; **does not hold** if some threshold is significantly
  worse; else **inconclusive**;
* every CI is first widened to at least ±300/n points (n paired queries; :func:`resolution`): the
  bootstrap interval of queries that never disagree is [0, 0], and a rate below 3/n is never ruled
  out by n queries (the "rule of three");
* **no data** when the cities have no paired queries for the row.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats as sps

from semloc.evaluation.thresholds import Threshold
from semloc.experiments.cities_config import ClaimsConfig
from semloc.experiments.claims import Claim, ClaimRow
from semloc.experiments.records import RunRecord
from semloc.experiments.stats import bootstrap_ci, holm, mcnemar_exact
from semloc.io.atomic import atomic_write_text

logger = logging.getLogger(__name__)

HOLDS, FAILS, INCONCLUSIVE, NO_DATA = "holds", "does not hold", "inconclusive", "no data"

VERDICT_RULE = (
    "Verdict per row, on the exact McNemar p-values Holm-adjusted across the claim's rows × thresholds "
    "(α = {alpha}): a claim that the condition is better (or worse) **holds** if at least one threshold is "
    "significant with the recall difference in the thesis's direction and none is significant the other "
    "way; it **does not hold** if a threshold is significant the other way, or if the bootstrap CI of the "
    "difference lies entirely short of the thesis's own difference at every threshold where the thesis "
    "reports one in its direction; otherwise it is **inconclusive**. An 'at least as good' claim holds if "
    "no threshold is significantly worse and every CI's lower bound is above −{margin} points, and does "
    "not hold if a threshold is significantly worse. Each CI is first widened to at least ±300/n points "
    "(n paired queries: the 'rule of three' — n queries never rule out a rate of disagreement below 3/n, "
    "while the bootstrap interval of queries that never disagree is [0, 0]). The Wilcoxon test on position errors is reported "
    "beside it, not used for the verdict."
)

#: records of one study: city -> label -> the runs (one record per seed)
StudyRecords = Mapping[str, Mapping[str, Sequence[RunRecord]]]


@dataclass
class Paired:
    """Paired per-query outcomes of a condition (a) and its baseline (b), pooled over cities."""

    cities: list[str]  # per query
    names: list[str]  # per query
    conditions: list[str]  # per query (the query condition: day, night, ...)
    success_a: np.ndarray  # (queries, runs, thresholds) bool
    success_b: np.ndarray
    error_a: np.ndarray  # (queries, runs) metres, capped
    error_b: np.ndarray
    seeds: list[list[int]]  # per query: the seeds of its runs

    def subset(self, keep: np.ndarray) -> Paired:
        idx = np.flatnonzero(keep)
        return Paired(
            [self.cities[i] for i in idx],
            [self.names[i] for i in idx],
            [self.conditions[i] for i in idx],
            self.success_a[idx],
            self.success_b[idx],
            self.error_a[idx],
            self.error_b[idx],
            [self.seeds[i] for i in idx],
        )

    @property
    def n(self) -> int:
        return len(self.names)


def _by_seed(records: Sequence[RunRecord]) -> dict[int, RunRecord]:
    return {r.seed: r for r in sorted(records, key=lambda r: r.seed)}


def _city_pairs(
    city: str, a: Sequence[RunRecord], b: Sequence[RunRecord], thresholds: Sequence[Threshold], cap: float
) -> Paired | None:
    """One city's paired outcomes over the seeds both have (None: no common seed or query)."""
    ra, rb = _by_seed(a), _by_seed(b)
    seeds = sorted(set(ra) & set(rb))
    if not seeds:
        return None
    maps = [({q.name: q for q in ra[s].queries}, {q.name: q for q in rb[s].queries}) for s in seeds]
    names = sorted(set.intersection(*(set(qa) & set(qb) for qa, qb in maps)))
    if not names:
        return None
    k = len(thresholds)
    sa = np.zeros((len(names), len(seeds), k), bool)
    sb = np.zeros_like(sa)
    ea = np.zeros((len(names), len(seeds)))
    eb = np.zeros_like(ea)
    for j, (qa, qb) in enumerate(maps):
        for i, n in enumerate(names):
            sa[i, j], sb[i, j] = qa[n].succeeds(thresholds), qb[n].succeeds(thresholds)
            ea[i, j], eb[i, j] = _capped(qa[n].t_err, cap), _capped(qb[n].t_err, cap)
    conds = [maps[0][0][n].condition or "all" for n in names]
    return Paired([city] * len(names), names, conds, sa, sb, ea, eb, [seeds] * len(names))


def _capped(err: float, cap: float) -> float:
    return cap if not math.isfinite(err) else min(float(err), cap)


def pair(records: StudyRecords, row: ClaimRow, thresholds: Sequence[Threshold], cap: float = 100.0) -> Paired | None:
    """The row's paired outcomes over every city that ran both labels (runs: as many as every such
    city has; a city with more seeds contributes its lowest ones)."""
    parts = []
    for city, got in records.items():
        if row.condition in got and row.baseline in got:
            p = _city_pairs(city, got[row.condition], got[row.baseline], thresholds, cap)
            if p is not None:
                parts.append(p)
    if not parts:
        return None
    runs = min(p.success_a.shape[1] for p in parts)
    return Paired(
        [c for p in parts for c in p.cities],
        [n for p in parts for n in p.names],
        [c for p in parts for c in p.conditions],
        np.concatenate([p.success_a[:, :runs] for p in parts]),
        np.concatenate([p.success_b[:, :runs] for p in parts]),
        np.concatenate([p.error_a[:, :runs] for p in parts]),
        np.concatenate([p.error_b[:, :runs] for p in parts]),
        [s[:runs] for p in parts for s in p.seeds],
    )


def _wilcoxon(error_a: np.ndarray, error_b: np.ndarray) -> dict[str, Any]:
    diff = error_a.mean(axis=1) - error_b.mean(axis=1)
    diff = np.where(np.abs(diff) < 1e-9, 0.0, diff)
    n = int(np.count_nonzero(diff))
    median = float(np.median(diff)) if len(diff) else 0.0
    if n == 0:
        return {"p": 1.0, "n": 0, "median_diff_m": median}
    res = sps.wilcoxon(diff[diff != 0], zero_method="wilcox", alternative="two-sided")
    return {"p": float(res.pvalue), "n": n, "statistic": float(res.statistic), "median_diff_m": median}


def _mcnemar(sa: np.ndarray, sb: np.ndarray) -> dict[str, Any]:
    """Exact McNemar at one threshold, per run (columns); the largest p, counts summed."""
    tests = [mcnemar_exact(sa[:, r], sb[:, r]) for r in range(sa.shape[1])]
    return {
        "a_only": int(sum(t.extra["a_only"] for t in tests)),
        "b_only": int(sum(t.extra["b_only"] for t in tests)),
        "p": float(max(t.pvalue for t in tests)),
    }


def row_stats(p: Paired | None, boot: Mapping[str, Any]) -> dict[str, Any]:
    """Effects, CIs and the unadjusted tests of one paired row (``p_holm`` filled in later)."""
    if p is None or p.n == 0:
        return {"n_queries": 0, "runs": 0}
    k = p.success_a.shape[2]
    diff = (p.success_a.astype(float) - p.success_b.astype(float)).mean(axis=1)  # (queries, thresholds)
    cis = bootstrap_ci(diff, level=boot["level"], n_resamples=boot["n_resamples"], seed=boot["seed"])
    assert isinstance(cis, list)
    return {
        "n_queries": p.n,
        "runs": int(p.success_a.shape[1]),
        "cities": sorted(set(p.cities)),
        "recall": (100.0 * p.success_a.mean(axis=(0, 1))).tolist(),
        "baseline_recall": (100.0 * p.success_b.mean(axis=(0, 1))).tolist(),
        "effect": (100.0 * diff.mean(axis=0)).tolist(),
        "ci": [[c.low, c.high] for c in cis],
        "mcnemar": [_mcnemar(p.success_a[:, :, t], p.success_b[:, :, t]) for t in range(k)],
        "wilcoxon": _wilcoxon(p.error_a, p.error_b),
    }


def adjust(family: Sequence[dict[str, Any]]) -> None:
    """Holm across the rows × thresholds (McNemar) and across the rows (Wilcoxon) of one family."""
    cells = [m for s in family if s["n_queries"] for m in s["mcnemar"]]
    for m, padj in zip(cells, holm([m["p"] for m in cells])):
        m["p_holm"] = padj
    rows = [s for s in family if s["n_queries"]]
    for s, padj in zip(rows, holm([s["wilcoxon"]["p"] for s in rows])):
        s["wilcoxon"]["p_holm"] = padj


def resolution(n_queries: int) -> float:
    """The smallest difference [pp] ``n_queries`` paired queries can rule out: 300 / n, the 95 % "rule of
    three" bound on the rate of an event never observed in n trials (a bootstrap interval over
    queries that never disagree is [0, 0] and would claim more)."""
    return 300.0 / max(1, n_queries)


def verdict(stats: Mapping[str, Any], row: ClaimRow, alpha: float, margin: float) -> str:
    """The row's verdict (module docstring) from its Holm-adjusted statistics."""
    if not stats.get("n_queries"):
        return NO_DATA
    sign = -1.0 if row.direction == "-" else 1.0
    effects = [sign * e for e in stats["effect"]]
    sig = [m["p_holm"] < alpha for m in stats["mcnemar"]]
    res = resolution(stats["n_queries"])
    # each CI in the thesis's direction (low, high), widened to at least the resolution on both sides
    directed = [(min(sign * lo, sign * hi), max(sign * lo, sign * hi)) for lo, hi in stats["ci"]]
    cis = [(min(lo, -res), max(hi, res)) for lo, hi in directed]
    if any(s and e < 0 for s, e in zip(sig, effects)):
        return FAILS
    if row.direction == ">=":
        return HOLDS if all(lo >= -margin for lo, _ in cis) else INCONCLUSIVE
    if any(s and e > 0 for s, e in zip(sig, effects)):
        return HOLDS
    thesis = row.thesis_effect if row.thesis_effect and len(row.thesis_effect) == len(effects) else None
    if thesis is not None:
        claimed = [k for k, t in enumerate(thesis) if sign * t > 0]
        if claimed and all(cis[k][1] < sign * thesis[k] for k in claimed):
            return FAILS
    return INCONCLUSIVE


def _scope(claim: Claim, rows: list[Paired | None], boot: Mapping[str, Any], conf: ClaimsConfig) -> list[dict]:
    """Statistics, Holm adjustment and verdicts of the claim's rows within one scope."""
    family = [row_stats(r, boot) for r in rows]
    adjust(family)
    for s, row in zip(family, claim.rows):
        s["verdict"] = verdict(s, row, conf.alpha, conf.margin)
    return family


def _split(paired: list[Paired | None], key: str) -> dict[str, list[Paired | None]]:
    """Per value of ``key`` (cities / conditions): each row's paired queries of that value."""
    values = sorted({v for p in paired if p is not None for v in getattr(p, key)})
    out: dict[str, list[Paired | None]] = {}
    for v in values:
        out[v] = [None if p is None else p.subset(np.array([x == v for x in getattr(p, key)])) for p in paired]
    return out


def discordant(p: Paired | None, limit: int, strictest: int) -> dict[str, list[dict[str, Any]]]:
    """Queries the condition wins (localized at the strictest threshold, the baseline not) and loses,
    in the first run; the largest error of the losing side first."""
    out: dict[str, list[dict[str, Any]]] = {"wins": [], "losses": []}
    if p is None or p.n == 0 or limit <= 0:
        return out
    sa, sb = p.success_a[:, 0, strictest], p.success_b[:, 0, strictest]
    for kind, mask, err in (("wins", sa & ~sb, p.error_b[:, 0]), ("losses", ~sa & sb, p.error_a[:, 0])):
        idx = sorted(np.flatnonzero(mask), key=lambda i: (-err[i], p.cities[i], p.names[i]))[:limit]
        out[kind] = [
            {
                "city": p.cities[i],
                "query": p.names[i],
                "condition": p.conditions[i],
                "seed": p.seeds[i][0],
                "error": float(p.error_a[i, 0]),
                "baseline_error": float(p.error_b[i, 0]),
            }
            for i in idx
        ]
    return out


def claim_result(
    claim: Claim, records: StudyRecords, thresholds: Sequence[Threshold], conf: ClaimsConfig
) -> dict[str, Any]:
    """One claim: pooled, per-city and per-condition statistics and verdicts of each row."""
    boot = {"n_resamples": conf.bootstrap.n_resamples, "level": conf.bootstrap.level, "seed": conf.bootstrap.seed}
    paired = [pair(records, row, thresholds, conf.error_cap) for row in claim.rows]
    pooled = _scope(claim, paired, boot, conf)
    cities = {c: _scope(claim, ps, boot, conf) for c, ps in _split(paired, "cities").items()}
    conds = {c: _scope(claim, ps, boot, conf) for c, ps in _split(paired, "conditions").items()}
    strictest = min(range(len(thresholds)), key=lambda k: (thresholds[k].metres, thresholds[k].degrees or 0))
    rows = []
    for i, row in enumerate(claim.rows):
        entry = {
            "condition": row.condition,
            "baseline": row.baseline,
            "name": row.name,
            "direction": row.direction,
            "thesis_effect": row.thesis_effect,
            "thesis_text": row.thesis_text,
            "pooled": pooled[i],
            "cities": {c: s[i] for c, s in cities.items()},
            "conditions": {c: s[i] for c, s in conds.items()},
        }
        if claim.study in ("filtering", "noise"):
            entry["discordant"] = discordant(paired[i], conf.gallery, strictest)
        rows.append(entry)
    return {
        "id": claim.id,
        "study": claim.study,
        "text": claim.text,
        "source": claim.source,
        "thesis_numbers": claim.thesis_numbers,
        "rows": rows,
    }


def common_thresholds(records: Mapping[str, StudyRecords]) -> list[Threshold]:
    """The thresholds every record was evaluated at (one error naming the odd record otherwise)."""
    found: list[Threshold] | None = None
    for study, by_city in records.items():
        for city, labels in by_city.items():
            for label, runs in labels.items():
                for r in runs:
                    if found is None:
                        found = list(r.thresholds)
                    elif list(r.thresholds) != found:
                        raise ValueError(
                            f"{city}/{study}/{label} seed {r.seed}: thresholds {r.thresholds} differ from {found}; "
                            "set 'thresholds' in the cities file"
                        )
    if found is None:
        raise ValueError("no finished runs to pool")
    return found


def pooled_claims(claims: Sequence[Claim], records: Mapping[str, StudyRecords], conf: ClaimsConfig) -> dict[str, Any]:
    """Every claim's result (``records``: study -> city -> label -> runs) as one JSON-able dict."""
    thresholds = common_thresholds(records)
    results = [claim_result(c, records.get(c.study, {}), thresholds, conf) for c in claims]
    return {
        "thresholds": [t.as_list() for t in thresholds],
        "threshold_labels": [t.label for t in thresholds],
        "alpha": conf.alpha,
        "margin": conf.margin,
        "error_cap": conf.error_cap,
        "bootstrap": {
            "n_resamples": conf.bootstrap.n_resamples,
            "level": conf.bootstrap.level,
            "seed": conf.bootstrap.seed,
        },
        "rule": VERDICT_RULE.format(alpha=conf.alpha, margin=f"{conf.margin:g}"),
        "cities": sorted({c for by_city in records.values() for c in by_city}),
        "claims": results,
    }


# -- Markdown ------------------------------------------------------------------------------------


def _triplet(values: Sequence[float], fmt: str = "{:.1f}") -> str:
    return " / ".join(fmt.format(v) for v in values)


def _signed(values: Sequence[float]) -> str:
    return " / ".join(f"{v:+.1f}" for v in values)


def _pvals(stats: Mapping[str, Any]) -> str:
    return " / ".join(f"{m.get('p_holm', m['p']):.2g}" for m in stats["mcnemar"])


def effect_cell(stats: Mapping[str, Any]) -> str:
    """``+1.0 [−0.5, 2.6] / …`` per threshold."""
    return " / ".join(f"{e:+.1f} [{lo:+.1f}, {hi:+.1f}]" for e, (lo, hi) in zip(stats["effect"], stats["ci"]))


def short_cell(stats: Mapping[str, Any]) -> str:
    """Compact per-city / per-condition cell: effect triplet, smallest Holm p, verdict."""
    if not stats.get("n_queries"):
        return "no data"
    p = min(m.get("p_holm", m["p"]) for m in stats["mcnemar"])
    return f"{_signed(stats['effect'])} (p {p:.2g}, n {stats['n_queries']}): {stats['verdict']}"


def claims_table(pooled: Mapping[str, Any]) -> str:
    """The table "thesis claim → semloc's finding" (Markdown)."""
    thr = " / ".join(pooled["threshold_labels"])
    lines = [
        f"| thesis claim (source) | thesis's numbers | compared | semloc: recall [%] ({thr}), condition / baseline | "
        "effect [pp] (95 % CI) | McNemar p (Holm) | Wilcoxon p (Holm), median Δ error | finding |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for claim in pooled["claims"]:
        for i, row in enumerate(claim["rows"]):
            head = f"{claim['text']} ({claim['source']})" if i == 0 else ""
            s = row["pooled"]
            if not s.get("n_queries"):
                lines.append(f"| {head} | {row['thesis_text']} | {row['name']} | — | — | — | — | no data |")
                continue
            w = s["wilcoxon"]
            lines.append(
                f"| {head} | {row['thesis_text']} | {row['name']} ({s['n_queries']} queries × {s['runs']} runs) | "
                f"{_triplet(s['recall'])} vs {_triplet(s['baseline_recall'])} | {effect_cell(s)} | {_pvals(s)} | "
                f"{w.get('p_holm', w['p']):.2g}, {w['median_diff_m']:+.3g} m | **{s['verdict']}** |"
            )
    return "\n".join(lines) + "\n"


def breakdown_table(pooled: Mapping[str, Any], key: str) -> str:
    """Per city (``key='cities'``) or per query condition (``'conditions'``): one column each."""
    columns = sorted({c for claim in pooled["claims"] for row in claim["rows"] for c in row[key]})
    if not columns:
        return ""
    lines = ["| compared | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]
    for claim in pooled["claims"]:
        for row in claim["rows"]:
            cells = [short_cell(row[key].get(c, {})) for c in columns]
            lines.append(f"| {claim['id']}: {row['name']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def claims_markdown(pooled: Mapping[str, Any], extra: str = "") -> str:
    thr = " / ".join(pooled["threshold_labels"])
    b = pooled["bootstrap"]
    parts = [
        f"Pooled over {len(pooled['cities'])} cities ({', '.join(pooled['cities'])}); thresholds {thr}.",
        "",
        claims_table(pooled),
        f"Effects: condition − baseline recall in percentage points, mean over the runs; CI: {b['level']:.0%} "
        f"percentile bootstrap over the pooled queries ({b['n_resamples']} resamples, seed {b['seed']}). McNemar: "
        "exact, per threshold, the largest p over the runs. Wilcoxon: two-sided signed-rank on the per-query "
        f"position errors (not localized = {pooled['error_cap']:g} m); median Δ error < 0: the condition is closer.",
        "",
        pooled["rule"],
        "",
        "Per city (effect per threshold [pp], smallest Holm p, queries, verdict):",
        "",
        breakdown_table(pooled, "cities"),
        "Per query condition, pooled over the cities:",
        "",
        breakdown_table(pooled, "conditions"),
    ]
    if extra:
        parts += [extra]
    return "\n".join(parts).rstrip() + "\n"


def write_pooled(folder: str | Path, pooled: Mapping[str, Any], extra_md: str = "") -> tuple[Path, Path]:
    folder = Path(folder)
    js = atomic_write_text(folder / "pooled.json", json.dumps(dict(pooled), indent=1))
    md = atomic_write_text(folder / "claims.md", claims_markdown(pooled, extra_md))
    return js, md
