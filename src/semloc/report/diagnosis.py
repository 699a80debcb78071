"""The report's "Failure diagnosis" section: the class table of :mod:`semloc.evaluation.diagnose`
and a gallery of the failed queries, each drawn beside its first good reference (the first good
one retrieved, else the map's nearest good one) and its top retrieved image, with the matches
and PnP inliers of every retrieved image below it."""

from __future__ import annotations

import html
import logging
from pathlib import Path

import numpy as np

from semloc.errors import SemlocError
from semloc.evaluation.diagnose import (
    CLASSES,
    FAILED,
    Diagnosis,
    QueryDiagnosis,
    RetrievedImage,
    format_error,
)
from semloc.viz import new_figure, plot_keypoints, save_figure

logger = logging.getLogger(__name__)

#: order of the failed queries in the gallery: the classes as in the table
_CLASS_ORDER = {c: i for i, c in enumerate(FAILED)}


def _e(x: object) -> str:
    return html.escape(str(x))


def class_table(diagnosis: Diagnosis) -> str:
    head = "".join(f"<th>{_e(t)}</th>" for t in CLASSES.values())
    rows = "".join(
        f"<tr><td>{_e(group)}</td>" + "".join(f"<td>{counts[c]}</td>" for c in CLASSES) + "</tr>"
        for group, counts in diagnosis.counts().items()
    )
    return f"<table><tr><th>{_e(diagnosis.config.by)}</th>{head}</tr>{rows}</table>"


def _where(image: RetrievedImage) -> str:
    return "no pose" if image.distance_m is None else f"{image.distance_m:.1f} m, {image.angle_deg:.0f}°"


def retrieved_table(q: QueryDiagnosis) -> str:
    if not q.retrieved:
        return "<p>Nothing was retrieved.</p>"
    rows = []
    for r in q.retrieved:
        matches = "not matched" if r.num_matches is None else str(r.num_matches)
        inliers = "—" if r.num_inliers is None else str(r.num_inliers)
        good = "good" if r.good else ""
        rows.append(
            f"<tr><td>{r.rank}</td><td>{_e(r.name)}</td><td>{good}</td><td>{_e(_where(r))}</td>"
            f"<td>{matches}</td><td>{inliers}</td></tr>"
        )
    return (
        "<table><tr><th>rank</th><th>retrieved</th><th></th><th>from the true query camera</th><th>matches</th>"
        "<th>PnP inliers</th></tr>" + "".join(rows) + "</table>"
    )


def _panels(q: QueryDiagnosis) -> list[tuple[str, str]]:
    """(image name, title) of the pictures of one failed query: query, first good, top retrieved."""
    panels = [(q.name, f"query, error {format_error(q)}")]
    top = q.retrieved[0] if q.retrieved else None
    if q.first_good_rank is not None:
        good = q.retrieved[q.first_good_rank - 1]
        what = "top retrieved = first good" if q.first_good_rank == 1 else f"first good, rank {good.rank}"
        panels.append((good.name, f"{what} ({_where(good)})"))
    elif q.nearest_good is not None:
        panels.append((q.nearest_good, "nearest good reference (not retrieved)"))
    elif q.nearest_reference is not None:
        panels.append(
            (
                q.nearest_reference,
                f"nearest reference, not good ({q.nearest_distance_m:.1f} m, {q.nearest_angle_deg:.0f}°)",
            )
        )
    if top is not None and q.first_good_rank != 1:
        panels.append((top.name, f"top retrieved ({_where(top)})"))
    return panels


def draw_failure(q: QueryDiagnosis, image_dir: Path, path: Path, max_side: int = 360) -> Path:
    """The query beside its first good (or nearest) reference and its top retrieved image."""
    panels = _panels(q)
    fig = new_figure(3.6 * len(panels), 3.0, dpi=90)
    for i, (name, title) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1)
        label = f"{name}\n{title}"
        plot_keypoints(image_dir / name, np.zeros((0, 2)), title=label, max_side=max_side, ax=ax)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=0.85, wspace=0.04)
    return save_figure(fig, path)


def failed_order(diagnosis: Diagnosis) -> list[QueryDiagnosis]:
    return sorted(diagnosis.failures(), key=lambda q: (_CLASS_ORDER[q.category], q.group, q.name))


def diagnosis_section(diagnosis: Diagnosis, fig_dir: Path, root: Path, n_gallery: int = 12) -> str:
    """HTML of the section (table, then the gallery of at most ``n_gallery`` failed queries)."""
    conf = diagnosis.config
    th = conf.threshold
    degrees = "" if th.degrees is None else f", {th.degrees:g}°"
    parts = [
        f"<p>Every query at ({th.metres:g} m{degrees}). A <b>good</b> reference has its camera centre within "
        f"{conf.good_distance_m:g} m of the query's true centre and its optical axis within {conf.good_angle_deg:g}° "
        "of the query's; <i>retrieval missed</i>: the map has a good reference but retrieval did not return it "
        "(<code>semloc diagnose</code>, docs/evaluation.md).</p>",
        class_table(diagnosis),
    ]
    failed = failed_order(diagnosis)
    if not failed:
        return "".join(parts) + "<p>No query failed.</p>"
    note = (
        " A progressive run matches only some retrieved images: the others say <i>not matched</i>."
        if diagnosis.progressive
        else ""
    )
    shown = failed[:n_gallery]
    parts.append(
        f"<h3>Failed queries</h3><p>{len(shown)} of {len(failed)} failed queries: the query, its first good "
        f"reference (else the nearest) and its top retrieved image; PnP inliers are those of the accepted pose "
        f"(— when no pose was accepted).{note}</p>"
    )
    image_dir = Path(str(diagnosis.meta.get("image_dir", "")))
    for i, q in enumerate(shown):
        rank = "none" if q.first_good_rank is None else str(q.first_good_rank)
        why = q.reason or ("fallback pose" if q.fallback else "pose estimated but inaccurate")
        try:
            img = draw_failure(q, image_dir, fig_dir / f"failed_{i:02d}.png")
            picture = f"<br><img src='{_e(img.relative_to(root).as_posix())}' alt='{_e(q.name)}'>"
        except (SemlocError, OSError) as err:  # images moved since the run: the numbers still help
            logger.warning("diagnosis gallery: %s not drawn (%s)", q.name, err)
            picture = f"<p>(not drawn: {_e(err)})</p>"
        parts.append(
            f"<div class='q'><b>{_e(q.name)}</b> ({_e(q.group or 'all')}): <b>{_e(CLASSES[q.category])}</b> — "
            f"error {_e(format_error(q))}, {_e(why)}, {q.num_inliers} inliers, first good reference at rank "
            f"{rank} ({q.num_good_references} good in the map){picture}{retrieved_table(q)}</div>"
        )
    return "".join(parts)
