"""``semloc report``: one static, offline HTML page (inline CSS, local PNG figures, no scripts).

The page answers, top to bottom: which configuration wins and where (ranked tables with bootstrap
confidence intervals and significance against the winner), how accuracy grows with the error
threshold (recall curves per condition), how each swept parameter matters (sweep plots), what the
matcher and RANSAC saw (per-query match/inlier statistics) and why queries fail (failure reasons
and a gallery of the worst queries with their retrieved images and inlier matches).
"""

from __future__ import annotations

import datetime as _dt
import html
import json
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from semloc import viz
from semloc.experiments.analysis import COMBINED_LABEL, COMBINED_NOTE, analyze, fmt_triplet, ranked_rows
from semloc.experiments.records import RunRecord
from semloc.io.atomic import atomic_write_text
from semloc.report import figures, gallery
from semloc.report.diagnosis import diagnosis_section

if TYPE_CHECKING:
    from semloc.evaluation.diagnose import Diagnosis

logger = logging.getLogger(__name__)

CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',Roboto,sans-serif;margin:24px auto;max-width:1200px;color:#222;
line-height:1.4;padding:0 16px}
h1{font-size:1.6em;margin-bottom:0}h2{border-bottom:2px solid #ddd;padding-bottom:4px;margin-top:2em}
.sub{color:#666;margin-top:4px}
.glance{background:#f3f7ff;border:1px solid #c9d8f5;border-radius:6px;padding:12px 18px}
.glance li{margin:3px 0}
table{border-collapse:collapse;margin:10px 0;font-size:0.9em}
th,td{border:1px solid #ddd;padding:4px 8px;text-align:left;vertical-align:top}
th{background:#f5f5f5}tr.win td{background:#eaf7ea}tr.comb td{background:#fff7e0;font-style:italic}
.ci{color:#777;font-size:0.85em;display:block}
.sig{color:#1a7f37;font-weight:600}.ns{color:#999}
img{max-width:100%;border:1px solid #eee}
.q{margin:18px 0;padding:10px;border:1px solid #eee;border-radius:6px}
.legend span{display:inline-block;margin-right:14px}
.sw{display:inline-block;width:12px;height:12px;margin-right:4px;vertical-align:middle}
code{background:#f5f5f5;padding:1px 4px;border-radius:3px}
"""


def _e(x: Any) -> str:
    return html.escape(str(x))


def _pct_cell(values: list[float], cis: list[dict] | None) -> str:
    text = _e(fmt_triplet(values))
    if cis:
        ci = " / ".join(f"{c['low']:.1f}–{c['high']:.1f}" for c in cis)
        text += f"<span class='ci'>CI {ci}</span>"
    return text


def _p(p: float | None, alpha: float) -> str:
    if p is None:
        return "—"
    cls = "sig" if p < alpha else "ns"
    return f"<span class='{cls}'>{p:.3g}</span>"


def ranking_table(analysis: Mapping[str, Any]) -> str:
    conds = analysis["conditions"]
    alpha = analysis["alpha"]
    head = "".join(
        f"<th>{_e(c)} [%]<br><small>{_e(' / '.join(analysis['threshold_labels']))}</small></th>" for c in conds
    )
    rows = []
    for r in ranked_rows(analysis):
        cls = "comb" if r["combined"] else ("win" if r["is_reference"] else "")
        cells = "".join(f"<td>{_pct_cell(r['recall'].get(c, []), r['ci'].get(c))}</td>" for c in conds)
        if r["is_reference"]:
            sig = "<td>reference</td><td>reference</td>"
        elif r["combined"]:
            sig = "<td>—</td><td>—</td>"
        else:
            m = r["mcnemar_significant"]
            sig = (
                f"<td>{_p(r['wilcoxon_p'], alpha)}</td><td>"
                + ("<span class='sig'>#1 better</span>" if m else "<span class='ns'>n.s.</span>")
                + "</td>"
            )
        label = _e(r["label"]) + (" †" if r["combined"] else "")
        rows.append(f"<tr class='{cls}'><td>{r['rank']}</td><td>{label}</td>{cells}{sig}</tr>")
    table = (
        "<table><tr><th>Rank</th><th>Method</th>" + head + "<th>Wilcoxon p<br><small>#1 &gt; this</small></th>"
        "<th>per-query McNemar<br><small>Holm, any threshold</small></th></tr>" + "".join(rows) + "</table>"
    )
    if analysis.get("combined"):
        src = ", ".join(
            f"{_e(c)}: {_e(analysis['configs'][cid]['label'])}"
            for c, cid in analysis["combined"]["combined_from"].items()
        )
        table += f"<p>† <b>{_e(COMBINED_LABEL)}</b> — {src}. {_e(COMBINED_NOTE)}.</p>"
    return table


def per_condition_tables(analysis: Mapping[str, Any]) -> str:
    out = []
    for cond, ranking in analysis["ranking_by_condition"].items():
        rows = []
        for cid in ranking["order"]:
            s = analysis["configs"][cid]
            rec = s["recall"].get(cond)
            if rec is None:
                continue
            rows.append(
                f"<tr><td>{ranking['ranks'][cid]}</td><td>{_e(s['label'])}</td>"
                f"<td>{_pct_cell(rec['mean'], rec['ci'])}</td><td>{rec['n_queries']}</td>"
                f"<td>{_e(' / '.join(f'{v:.1f}' for v in rec['std']))}</td></tr>"
            )
        out.append(
            f"<h3>{_e(cond)}</h3><table><tr><th>Rank</th><th>Method</th><th>Recall [%]</th><th>queries</th>"
            f"<th>std over runs</th></tr>{''.join(rows)}</table>"
        )
    return "".join(out)


def significance_table(analysis: Mapping[str, Any]) -> str:
    sig = analysis["significance"]
    alpha = analysis["alpha"]
    ref = analysis["configs"][sig["reference"]]["label"]
    rows = []
    for comp in sig["comparisons"]:
        mc = "; ".join(
            f"{_e(m['condition'])} {_e(m['threshold'])}: {m['a_only']}/{m['b_only']} p={_p(m['p_greater_holm'], alpha)}"
            for m in comp["mcnemar"]
        )
        w = comp.get("wilcoxon", {})
        f = comp.get("friedman", {})
        rows.append(
            f"<tr><td>{_e(comp['other_label'])}</td><td>{_p(w.get('pvalue'), alpha)} (n={w.get('n', 0)})</td>"
            f"<td>{_p(f.get('pvalue'), alpha)}</td><td>{mc}</td></tr>"
        )
    fa = sig.get("friedman_all")
    extra = ""
    if fa:
        extra = (
            f"<p>Friedman over all {len(fa['configs'])} configurations: χ² = {fa['statistic']:.2f}, "
            f"p = {_p(fa['pvalue'], alpha)} ({fa['n']} blocks of condition × threshold × run).</p>"
        )
    return (
        f"<p>Reference: <b>{_e(ref)}</b> (Schulze rank 1). α = {alpha}. Wilcoxon: one-sided signed-rank over the "
        "paired (condition, threshold, run) percentages (H0: #1 is not better). Friedman: same blocks, two "
        "treatments. McNemar: exact binomial on the discordant queries (#1 only / other only), the largest p over "
        "the runs, Holm-adjusted over conditions × thresholds.</p>"
        "<table><tr><th>vs</th><th>Wilcoxon p</th><th>Friedman p</th><th>McNemar (#1 only / other only, Holm p)</th></tr>"
        + "".join(rows)
        + "</table>"
        + extra
    )


def _strictest_label(analysis: Mapping[str, Any]) -> str:
    k = min(range(len(analysis["thresholds"])), key=lambda i: analysis["thresholds"][i][0])
    return analysis["threshold_labels"][k]


def at_a_glance(analysis: Mapping[str, Any], reasons: dict[str, dict[str, int]]) -> str:
    configs = analysis["configs"]
    order = analysis["ranking"]["order"]
    win = configs[order[0]]
    items = [
        f"<li><b>Winner: {_e(win['label'])}</b> — Schulze rank 1 over {len(analysis['conditions'])} condition(s) × "
        f"{len(analysis['threshold_labels'])} thresholds, among {len(order)} configuration(s).</li>"
    ]
    comps = analysis["significance"]["comparisons"]
    if comps:
        n_sig = sum(c["significant_any_threshold"] for c in comps)
        n_w = sum(bool(c.get("significant_wilcoxon")) for c in comps)
        items.append(
            f"<li>Significantly better (per-query McNemar, Holm) than {n_sig} of {len(comps)} other configurations; "
            f"Wilcoxon over threshold percentages: {n_w} of {len(comps)}.</li>"
        )
    chosen = (analysis.get("combined") or {}).get("combined_from", {})
    for cond, ranking in analysis["ranking_by_condition"].items():
        best = configs[chosen.get(cond, ranking["order"][0])]
        tied = sum(1 for r in ranking["ranks"].values() if r == 1)
        rec = best["recall"].get(cond)
        if rec:
            note = f" (tied with {tied - 1} other{'s' if tied > 2 else ''})" if tied > 1 else ""
            items.append(
                f"<li>{_e(cond)}: best is <b>{_e(best['label'])}</b>{note} with {_e(fmt_triplet(rec['mean']))} %.</li>"
            )
    for cond, rs in reasons.items():
        total = sum(rs.values())
        top = ", ".join(f"{_e(k)} ({v})" for k, v in sorted(rs.items(), key=lambda kv: -kv[1])[:3])
        items.append(
            f"<li>{_e(cond)}: {total} {'query' if total == 1 else 'queries'} of the winner miss the strictest threshold "
            f"({_e(_strictest_label(analysis))}) — {top}.</li>"
        )
    return "<div class='glance'><ul>" + "".join(items) + "</ul></div>"


def _rel(path: Path, root: Path) -> str:
    return path.relative_to(root).as_posix()


def gallery_html(entries: list[gallery.GalleryEntry], out_dir: Path, root: Path) -> str:
    if not entries:
        return "<p>No gallery: the runs have no per-query localization logs with features and matches.</p>"

    def swatch(color: tuple[int, int, int], text: str) -> str:
        rgb = ",".join(str(c) for c in color)
        return f"<span><i class='sw' style='background:rgb({rgb})'></i>{text}</span>"

    dynamic = (
        swatch(viz.DYNAMIC, "query keypoint on a dynamic object (human / vehicle)")
        if any(e.dynamic_kp is not None for e in entries)
        else "<span>(no label images: dynamic keypoints not marked)</span>"
    )
    parts = [
        "<p class='legend'>"
        + swatch(viz.INLIER, "inlier match")
        + swatch(viz.OUTLIER, "other match")
        + swatch(viz.UNKNOWN, "match, inlier status unknown")
        + dynamic
        + "</p>"
    ]
    for i, e in enumerate(entries):
        img = gallery.draw_entry(e, out_dir / f"query_{i:02d}.png")
        why = e.reason or ("fallback pose" if e.fallback else "pose estimated")
        dyn = "" if e.dynamic_kp is None else f", {len(e.dynamic_kp)} query keypoints on dynamic objects"
        if e.retrieval_known:
            dyn += (
                ", no retrieved image near the true place"
                if e.retrieval_hit is None
                else f", retrieved image #{e.retrieval_hit} is near the true place"
            )
        parts.append(
            f"<div class='q'><b>{_e(e.query)}</b> ({_e(e.condition or 'all')}): error {e.t_err:.3g} m / "
            f"{e.r_err:.3g}° — {_e(why)}, {e.num_inliers} inliers{_e(dyn)}"
            f"<br><img src='{_e(_rel(img, root))}' alt='matches of {_e(e.query)}'></div>"
        )
    return "".join(parts)


def _reasons_table(reasons: dict[str, dict[str, int]]) -> str:
    if not reasons:
        return "<p>Every query of the winner is localized within the strictest threshold.</p>"
    rows = "".join(
        f"<tr><td>{_e(c)}</td><td>{_e(k)}</td><td>{v}</td></tr>"
        for c, rs in reasons.items()
        for k, v in sorted(rs.items(), key=lambda kv: -kv[1])
    )
    return f"<table><tr><th>condition</th><th>why it misses the strictest threshold (localization log)</th><th>queries</th></tr>{rows}</table>"


def _configs_table(analysis: Mapping[str, Any]) -> str:
    rows = []
    for cid, s in analysis["configs"].items():
        params = ", ".join(f"<code>{_e(k)}={_e(json.dumps(v))}</code>" for k, v in s["params"].items()) or "base"
        t = s.get("timings", {}).get("total")
        rows.append(
            f"<tr><td>{_e(s['label'])}</td><td>{params}</td><td><code>{_e(cid)}</code></td>"
            f"<td>{'' if t is None else f'{t:.1f}'}</td></tr>"
        )
    return (
        "<table><tr><th>label</th><th>set over the base</th><th>id</th><th>mean time per run [s]</th></tr>"
        + "".join(rows)
        + "</table>"
    )


def _img(path: Path | None, root: Path, alt: str) -> str:
    return "" if path is None else f"<img src='{_e(_rel(path, root))}' alt='{_e(alt)}'>"


def render(
    analysis: Mapping[str, Any],
    records: list[RunRecord],
    out_dir: Path,
    title: str,
    source: str,
    n_gallery: int = 6,
    top_k: int = 3,
    diagnosis: Diagnosis | None = None,
) -> Path:
    """Write ``out_dir/index.html`` and its figures; returns the page's path (with ``diagnosis``:
    also the "Failure diagnosis" section, :mod:`semloc.report.diagnosis`)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    fig_dir = out_dir / "figures"
    by_config: dict[str, list[RunRecord]] = {}
    for r in records:
        by_config.setdefault(r.config_id, []).append(r)
    order = analysis["ranking"]["order"]
    labels = {cid: s["label"] for cid, s in analysis["configs"].items()}
    thresholds = [(t, r) for t, r in analysis["thresholds"]]
    curves = figures.recall_curves(
        by_config, order, labels, analysis["conditions"], thresholds, fig_dir / "recall_curves.png"
    )
    sweep = figures.sweep_plots(analysis, fig_dir / "sweep.png")
    qstats = figures.query_statistics(by_config, order, labels, fig_dir / "query_stats.png")
    winner_runs = sorted(by_config.get(order[0], []), key=lambda r: r.seed)
    winner = winner_runs[0] if winner_runs else None
    reasons = gallery.failure_reasons(winner) if winner else {}
    reasons = {c: r for c, r in reasons.items() if c in analysis["conditions"]}
    entries = gallery.collect_entries(winner, n_gallery, top_k) if winner else []
    body = [
        f"<h1>{_e(title)}</h1><p class='sub'>{_e(source)} — generated {_dt.datetime.now(_dt.UTC):%Y-%m-%d %H:%M} UTC</p>",
        "<h2>At a glance</h2>",
        at_a_glance(analysis, reasons),
        "<h2>Results and ranking</h2>",
        "<p>Mean recall over runs; CI = bootstrap confidence interval over queries "
        f"({analysis['bootstrap']['level']:.0%}, {analysis['bootstrap']['n_resamples']} resamples, seed "
        f"{analysis['bootstrap']['seed']}). Ranked by the Schulze method over all (condition, threshold) figures; "
        "equal ranks are ties.</p>",
        ranking_table(analysis),
        "<h2>Ranking per condition</h2>",
        per_condition_tables(analysis),
        "<h2>Significance</h2>",
        significance_table(analysis),
        "<h2>Recall vs error threshold</h2>",
        _img(curves, out_dir, "recall curves"),
    ]
    if sweep is not None:
        body += [
            "<h2>Parameter sweeps</h2><p>Recall at each threshold vs each varied key (mean ± std over the "
            "other keys' values and the runs).</p>",
            _img(sweep, out_dir, "sweep plots"),
        ]
    if qstats is not None:
        body += ["<h2>Matches and inliers per query</h2>", _img(qstats, out_dir, "per-query statistics")]
    kp = _keypoint_stats(records)
    if kp:
        kp_fig = figures.keypoint_counts(kp, fig_dir / "keypoints.png")
        body += ["<h2>Keypoint statistics</h2>", _img(kp_fig, out_dir, "keypoints per image")]
    body += [
        "<h2>Why queries fail</h2>",
        _reasons_table(reasons),
    ]
    if diagnosis is not None:
        body += ["<h2>Failure diagnosis</h2>", diagnosis_section(diagnosis, fig_dir / "diagnosis", out_dir)]
    body += [
        "<h2>Failure gallery</h2>",
        f"<p>Worst queries of the winner ({_e(labels.get(order[0], ''))}, seed {winner.seed if winner else '-'}): "
        f"the query and its top {top_k} retrieved reference images.</p>",
        gallery_html(entries, fig_dir / "gallery", out_dir),
        "<h2>Configurations</h2>",
        _configs_table(analysis),
    ]
    page = (
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
        f"<title>{_e(title)}</title><style>{CSS}</style></head><body>" + "\n".join(body) + "</body></html>\n"
    )
    return atomic_write_text(out_dir / "index.html", page)


def _keypoint_stats(records: list[RunRecord]) -> dict[str, dict[str, float]]:
    """Mean keypoints per image by configuration, from each run's ``artifacts['keypoint_stats']`` JSON."""
    out: dict[str, dict[str, float]] = {}
    for r in records:
        path = r.artifacts.get("keypoint_stats")
        if not path or not Path(path).exists() or r.label in out:
            continue
        data = json.loads(Path(path).read_text())
        out[r.label] = {k: float(v) for k, v in data.items() if isinstance(v, (int, float))}
    return out


def write_report(
    folder: str | Path,
    output: str | Path | None = None,
    n_gallery: int = 6,
    dataset: str | None = None,
    diagnosis: str | Path | None = None,
) -> Path:
    """Report for an experiment folder (``plan.json``) or a single pipeline run folder.

    ``dataset`` (single runs only) supplies the query cameras and label images the failure gallery
    needs to mark inliers and dynamic keypoints; experiment runs record them themselves. A single
    run's report has a "Failure diagnosis" section: from ``diagnosis`` (a ``diagnosis.json``), else
    from ``FOLDER/diagnosis.json`` when it is of this run, else diagnosed here at the default
    thresholds when the dataset is known (see :func:`run_diagnosis`).
    """
    folder = Path(folder)
    out_dir = Path(output) if output else folder / "report"
    if (folder / "plan.json").exists():
        from semloc.experiments.sweep import collect_records, load_experiment

        exp = load_experiment(folder / "experiment.yaml") if (folder / "experiment.yaml").exists() else None
        _, records = collect_records(folder)
        if not records:
            raise FileNotFoundError(f"{folder} has no finished runs (configs/*/run-*/result.json)")
        analysis_path = folder / "analysis.json"
        if analysis_path.exists():
            analysis = json.loads(analysis_path.read_text())
        else:
            analysis = analyze(
                records,
                conditions=exp.conditions if exp else None,
                thresholds=exp.thresholds if exp else None,
                alpha=exp.alpha if exp else 0.05,
                ranking=exp.ranking if exp else "schulze-pr",
            )
        title = f"Experiment {exp.name}" if exp else f"Experiment {folder.name}"
    else:
        from semloc.experiments.runner import record_from_run_dir

        record = record_from_run_dir(folder, dataset)
        records = [record]
        analysis = analyze(records, n_resamples=2000)
        title = f"Run {folder.name}"
        diag = run_diagnosis(folder, dataset, diagnosis)
        return render(analysis, records, out_dir, title, str(folder.resolve()), n_gallery, diagnosis=diag)
    return render(analysis, records, out_dir, title, str(folder.resolve()), n_gallery)


def run_diagnosis(folder: Path, dataset: str | None, path: str | Path | None = None) -> Diagnosis | None:
    """The failure diagnosis of a run folder for its report: the file ``path``, else the run's own
    ``diagnosis.json`` when it belongs to the run's configuration, else one made now (None when
    the run cannot be diagnosed: no dataset known, no ground truth, no retrieval)."""
    from semloc.errors import SemlocError
    from semloc.evaluation.diagnose import DIAGNOSIS_FILE, Diagnosis
    from semloc.pipeline.diagnose import RunFolder, diagnose_run

    if path is not None:
        return Diagnosis.load(path)
    try:
        run = RunFolder(folder)
        saved = folder / DIAGNOSIS_FILE
        if saved.is_file():
            diag = Diagnosis.load(saved)
            if diag.meta.get("config_hash") == run.config_hash:
                return diag
            logger.info("%s is of another configuration than %s/result.json: diagnosing again", saved, folder)
        return diagnose_run(folder, dataset)
    except (SemlocError, OSError) as err:  # no dataset, GT or retrieval: the rest still reports
        logger.info("no failure diagnosis in the report: %s", err)
        return None
