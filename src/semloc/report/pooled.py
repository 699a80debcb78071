"""The multi-city report: the thesis's claims tested across every city (``pooled.json`` of
``semloc experiment cities``), per-city and per-condition rows, the dynamic share of each city, the
study's timings, and a failure gallery of the queries that filtering wins and loses.

Gallery pictures are the query image with its dynamic pixels (human + vehicle labels, when the
dataset has label images) tinted magenta, captioned with the query's position error with and
without filtering.
"""

from __future__ import annotations

import datetime as _dt
import html
import json
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from semloc.experiments.pooled import effect_cell
from semloc.io.atomic import atomic_path, atomic_write_text
from semloc.report.html import CSS
from semloc.viz import DYNAMIC

logger = logging.getLogger(__name__)

VERDICT_CLASS = {"holds": "sig", "does not hold": "bad", "inconclusive": "ns", "no data": "ns"}
EXTRA_CSS = ".bad{color:#b42318;font-weight:600}.thumbs{display:flex;flex-wrap:wrap;gap:10px}" + (
    ".thumb{width:250px;font-size:0.85em}.thumb img{width:250px}"
)
THUMB_WIDTH = 320


def _e(x: Any) -> str:
    return html.escape(str(x))


def _verdict(v: str) -> str:
    return f"<span class='{VERDICT_CLASS.get(v, 'ns')}'>{_e(v)}</span>"


def _trip(values: list[float], signed: bool = False) -> str:
    return " / ".join(f"{v:+.1f}" if signed else f"{v:.1f}" for v in values)


def _pvals(stats: Mapping[str, Any], alpha: float) -> str:
    cells = []
    for m in stats["mcnemar"]:
        p = m.get("p_holm", m["p"])
        cells.append(f"<span class='{'sig' if p < alpha else 'ns'}'>{p:.2g}</span> ({m['a_only']}/{m['b_only']})")
    return " / ".join(cells)


def claims_html(pooled: Mapping[str, Any]) -> str:
    """The table thesis claim → semloc's finding."""
    alpha = pooled["alpha"]
    thr = " / ".join(pooled["threshold_labels"])
    rows = []
    for claim in pooled["claims"]:
        n = len(claim["rows"])
        for i, row in enumerate(claim["rows"]):
            head = (
                f"<td rowspan='{n}'><b>{_e(claim['text'])}</b><br><small>{_e(claim['source'])}</small>"
                f"<span class='ci'>{_e(claim['thesis_numbers'])}</span></td>"
                if i == 0
                else ""
            )
            s = row["pooled"]
            if not s.get("n_queries"):
                rows.append(
                    f"<tr>{head}<td>{_e(row['name'])}</td><td colspan='5'>—</td><td>{_verdict('no data')}</td></tr>"
                )
                continue
            w = s["wilcoxon"]
            rows.append(
                f"<tr>{head}<td>{_e(row['name'])}<span class='ci'>{_e(row['thesis_text'])}</span></td>"
                f"<td>{s['n_queries']} × {s['runs']}</td>"
                f"<td>{_trip(s['recall'])}<span class='ci'>baseline {_trip(s['baseline_recall'])}</span></td>"
                f"<td>{_e(effect_cell(s))}</td><td>{_pvals(s, alpha)}</td>"
                f"<td>{w.get('p_holm', w['p']):.2g}<span class='ci'>median Δ {w['median_diff_m']:+.3g} m</span></td>"
                f"<td>{_verdict(s['verdict'])}</td></tr>"
            )
    return (
        "<table><tr><th>thesis claim</th><th>compared (thesis's difference)</th><th>queries × runs</th>"
        f"<th>recall [%]<br><small>{_e(thr)}</small></th><th>effect [pp] (CI)</th>"
        "<th>McNemar p, Holm<br><small>(condition only / baseline only)</small></th><th>Wilcoxon p, Holm</th>"
        "<th>finding</th></tr>" + "".join(rows) + "</table>"
    )


def breakdown_html(pooled: Mapping[str, Any], key: str) -> str:
    """One row per claim row, one column per city (``key='cities'``) or query condition."""
    columns = sorted({c for claim in pooled["claims"] for row in claim["rows"] for c in row[key]})
    if not columns:
        return "<p>No data.</p>"
    rows = []
    for claim in pooled["claims"]:
        for row in claim["rows"]:
            cells = []
            for c in columns:
                s = row[key].get(c, {})
                if not s.get("n_queries"):
                    cells.append("<td>—</td>")
                    continue
                p = min(m.get("p_holm", m["p"]) for m in s["mcnemar"])
                cells.append(
                    f"<td>{_trip(s['effect'], signed=True)}<span class='ci'>p {p:.2g}, n {s['n_queries']}</span>"
                    f"{_verdict(s['verdict'])}</td>"
                )
            rows.append(f"<tr><td>{_e(claim['id'])}: {_e(row['name'])}</td>{''.join(cells)}</tr>")
    head = "".join(f"<th>{_e(c)}</th>" for c in columns)
    return f"<table><tr><th>compared</th>{head}</tr>{''.join(rows)}</table>"


def shares_html(pooled: Mapping[str, Any]) -> str:
    rows = []
    for name, info in pooled.get("city_info", {}).items():
        share = info.get("dynamic_share")
        pct = "—" if not share else f"{100 * share['dynamic'] / max(1, share['total']):.2f} %"
        total = "—" if not share else f"{share['dynamic']:,} of {share['total']:,}"
        rows.append(
            f"<tr><td>{_e(name)}</td><td><code>{_e(info.get('dataset', ''))}</code></td><td>{total}</td><td>{pct}</td></tr>"
        )
    return (
        "<table><tr><th>city</th><th>dataset</th><th>query keypoints on dynamic objects</th><th>share</th></tr>"
        + "".join(rows)
        + "</table>"
    )


def timings_html(pooled: Mapping[str, Any]) -> str:
    timings = pooled.get("timings", {})
    stages = sorted({s for by in timings.values() for t in by.values() for s in t["stages_s"]})
    rows = []
    for city, by_study in timings.items():
        for study, t in by_study.items():
            cells = "".join(f"<td>{t['stages_s'].get(s, 0.0):.0f}</td>" for s in stages)
            rows.append(
                f"<tr><td>{_e(city)}</td><td>{_e(study)}</td><td>{t['runs']}</td><td>{t['total_s']:.0f}</td>{cells}</tr>"
            )
    head = "".join(f"<th>{_e(s)}</th>" for s in stages)
    return (
        "<p>Compute seconds as each run recorded them when it was computed (a stage another study had "
        "already computed counts where it ran first).</p>"
        f"<table><tr><th>city</th><th>study</th><th>runs</th><th>compute [s]</th>{head}</tr>{''.join(rows)}</table>"
    )


def thumbnail(image: Path, labels: Path | None, out: Path) -> Path | None:
    """The query image, dynamic pixels tinted, ``THUMB_WIDTH`` wide, as JPEG."""
    img = cv2.imread(str(image), cv2.IMREAD_COLOR)
    if img is None:
        return None
    if labels is not None and labels.exists():
        from semloc.semantics.cityscapes import group_mask

        lab = cv2.imread(str(labels), cv2.IMREAD_UNCHANGED)
        if lab is not None and lab.shape[:2] == img.shape[:2]:
            lab = lab[..., 0] if lab.ndim == 3 else lab
            dyn = group_mask(lab, "human") | group_mask(lab, "vehicle")
            tint = np.array(DYNAMIC[::-1], np.float32)  # BGR
            img[dyn] = (0.5 * img[dyn] + 0.5 * tint).astype(np.uint8)
    scale = THUMB_WIDTH / img.shape[1]
    img = cv2.resize(img, (THUMB_WIDTH, max(1, round(img.shape[0] * scale))), interpolation=cv2.INTER_AREA)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out, suffix=".jpg") as tmp:
        cv2.imwrite(str(tmp), img, [cv2.IMWRITE_JPEG_QUALITY, 85])
    return out


def _err(e: float, cap: float) -> str:
    return "not localized" if e >= cap else f"{e:.3g} m"


def gallery_html(pooled: Mapping[str, Any], out_dir: Path) -> str:
    """Per filtering row: the queries filtering wins and loses at the strictest threshold."""
    th = pooled["thresholds"]
    strictest = pooled["threshold_labels"][min(range(len(th)), key=lambda i: (th[i][0], th[i][1]))]
    cap = pooled["error_cap"]
    parts = []
    for claim in pooled["claims"]:
        for row in claim["rows"]:
            if "discordant" not in row:
                continue
            for kind, verb in (("wins", "localizes"), ("losses", "loses")):
                entries = row["discordant"][kind]
                parts.append(
                    f"<h3>{_e(row['name'])}: {kind} ({len(entries)} shown)</h3>"
                    f"<p>Queries that {_e(row['condition'])} {verb} at {_e(strictest)} against {_e(row['baseline'])} "
                    "(first run; dynamic pixels tinted).</p>"
                )
                parts.append(
                    "<div class='thumbs'>" + "".join(_thumb(pooled, row, e, out_dir, cap) for e in entries) + "</div>"
                )
    return "".join(parts) or "<p>No filtering rows.</p>"


def _thumb(pooled: Mapping[str, Any], row: Mapping[str, Any], e: Mapping[str, Any], out_dir: Path, cap: float) -> str:
    arts = pooled.get("city_info", {}).get(e["city"], {}).get("artifacts", {})
    pic = None
    if arts.get("image_dir"):
        labels = Path(arts["label_dir"]) / Path(e["query"]).with_suffix(".png") if arts.get("label_dir") else None
        safe = f"{e['city']}_{e['query']}".replace("/", "_")
        pic = thumbnail(Path(arts["image_dir"]) / e["query"], labels, out_dir / "gallery" / f"{safe}.jpg")
    img = f"<img src='gallery/{_e(pic.name)}' alt='{_e(e['query'])}'>" if pic is not None else "(image not found)"
    return (
        f"<div class='thumb'>{img}<br><b>{_e(e['city'])}</b> {_e(e['query'])} ({_e(e['condition'])})<br>"
        f"{_e(row['condition'])}: {_e(_err(e['error'], cap))}; {_e(row['baseline'])}: {_e(_err(e['baseline_error'], cap))}</div>"
    )


def render_pooled(pooled: Mapping[str, Any], out_dir: Path, source: str) -> Path:
    """``out_dir/index.html`` for a multi-city study."""
    out_dir.mkdir(parents=True, exist_ok=True)
    b = pooled["bootstrap"]
    body = [
        f"<h1>{_e(pooled.get('name', 'cities'))}: the thesis's claims across {len(pooled['cities'])} cities</h1>",
        f"<p class='sub'>{_e(source)} — generated {_dt.datetime.now(_dt.UTC):%Y-%m-%d %H:%M} UTC</p>",
        "<h2>Thesis claim → semloc's finding</h2>",
        claims_html(pooled),
        f"<p>Effect: condition − baseline recall [percentage points], mean over runs; CI {b['level']:.0%} "
        f"bootstrap over the pooled queries ({b['n_resamples']} resamples, seed {b['seed']}).</p>",
        f"<p class='glance'>{_e(pooled['rule'])}</p>",
        "<h2>Per city</h2>",
        breakdown_html(pooled, "cities"),
        "<h2>Per query condition (pooled over the cities)</h2>",
        breakdown_html(pooled, "conditions"),
        "<h2>Dynamic share per city</h2>",
        shares_html(pooled),
        "<h2>Failure gallery: queries filtering wins and loses</h2>",
        gallery_html(pooled, out_dir),
        "<h2>Timings</h2>",
        timings_html(pooled),
    ]
    page = (
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
        f"<title>{_e(pooled.get('name', 'cities'))}</title><style>{CSS}{EXTRA_CSS}</style></head><body>"
        + "\n".join(body)
        + "</body></html>\n"
    )
    return atomic_write_text(out_dir / "index.html", page)


def write_cities_report(folder: str | Path, output: str | Path | None = None) -> Path:
    """Report of a ``semloc experiment cities`` output folder (its ``pooled.json``)."""
    folder = Path(folder)
    path = folder / "pooled.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: not a cities study folder (semloc experiment cities)")
    pooled = json.loads(path.read_text())
    return render_pooled(pooled, Path(output) if output else folder / "report", str(folder.resolve()))
