"""Failure gallery: the worst queries, their top retrieved images and the matches drawn on them
(by :func:`semloc.viz.plot_matches`, the same picture as ``semloc.viz`` draws for a user).

For each shown query, every retrieved reference image is drawn next to the query with its matches:
inliers of the final pose in green, other matches in red (blue when the inlier status is unknown
because the query camera is not available), and query keypoints that fall on
dynamic objects (Cityscapes human/vehicle groups, when label images exist) ringed in magenta.

Inliers are recomputed from the logged pose: a match is an inlier when its reference keypoint has a
3D point whose reprojection into the query (logged pose, query camera) lies within the run's RANSAC
threshold of the query keypoint — the same criterion RANSAC scored the pose with.

The run record's ``artifacts`` provide the inputs: ``image_dir``, ``label_dir`` (optional),
``features_query``, ``features_ref``, ``matches``, ``model``, ``log`` (the localization log.jsonl)
and ``cameras`` (JSON: query name → ``{model, width, height, params}``).
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from semloc.experiments.records import QueryOutcome, RunRecord
from semloc.viz import DYNAMIC, new_figure, plot_keypoints, plot_matches, save_figure

logger = logging.getLogger(__name__)

DYNAMIC_GROUPS = ("human", "vehicle")
#: at most this many match lines of each colour per view
MAX_LINES = 150


@dataclass
class RetrievedView:
    name: str
    image_path: Path
    kp_query: np.ndarray  # (M, 2) matched query keypoints
    kp_ref: np.ndarray  # (M, 2) matched reference keypoints
    inlier: np.ndarray | None = None  # (M,) bool, None when unknown
    has_point: np.ndarray | None = None  # (M,) bool: the reference keypoint has a 3D point


@dataclass
class GalleryEntry:
    query: str
    condition: str
    image_path: Path
    t_err: float
    r_err: float
    fallback: bool
    reason: str
    num_inliers: int
    views: list[RetrievedView] = field(default_factory=list)
    dynamic_kp: np.ndarray | None = None  # (K, 2) query keypoints on dynamic objects
    retrieval_hit: int | None = None  # rank of the first retrieved image near the true place
    retrieval_known: bool = False


def _caption(entry: GalleryEntry, view: RetrievedView) -> str:
    if view.inlier is not None:
        return f"{view.name}: {len(view.kp_query)} matches, {int(view.inlier.sum())} inliers"
    if entry.fallback:
        return f"{view.name}: {len(view.kp_query)} matches (fallback pose: RANSAC's inliers are not logged)"
    return f"{view.name}: {len(view.kp_query)} matches (inliers unknown: no query camera)"


def draw_entry(entry: GalleryEntry, path: Path, max_side: int = 420) -> Path:
    """All retrieved views of a query stacked vertically (:func:`semloc.viz.plot_matches` each,
    captioned with its match and inlier counts); the query alone when nothing was retrieved."""
    rows = max(1, len(entry.views))
    fig = new_figure(8.4, 4.2 * rows, dpi=90)
    for i, view in enumerate(entry.views):
        ax = fig.add_subplot(rows, 1, i + 1)
        plot_matches(
            entry.image_path,
            view.image_path,
            view.kp_query,
            view.kp_ref,
            inliers=view.inlier,
            highlight0=entry.dynamic_kp,
            title=_caption(entry, view),
            max_lines=MAX_LINES,
            max_side=max_side,
            ax=ax,
        )
    if not entry.views:
        ax = fig.add_subplot(1, 1, 1)
        kp = entry.dynamic_kp if entry.dynamic_kp is not None else np.zeros((0, 2))
        plot_keypoints(entry.image_path, kp, color=DYNAMIC, title="no retrieved images", max_side=max_side, ax=ax)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=0.95, hspace=0.12)
    return save_figure(fig, path)


def worst_queries(record: RunRecord, n: int) -> list[QueryOutcome]:
    """Queries failing the loosest threshold first (largest errors first), then the least accurate."""
    loosest = [max(record.thresholds, key=lambda t: t[0])]

    def key(q: QueryOutcome) -> tuple:
        t = q.t_err if math.isfinite(q.t_err) else 1e18
        return (q.succeeds(loosest)[0], -t, q.name)

    return sorted(record.queries, key=key)[:n]


def _dynamic_keypoints(label_dir: Path | None, name: str, kpts: np.ndarray, size: tuple[int, int]) -> np.ndarray | None:
    if label_dir is None:
        return None
    path = Path(label_dir) / Path(name).with_suffix(".png")
    if not path.exists():
        return None
    from semloc.semantics.cityscapes import group_mask
    from semloc.semantics.filtering import label_keypoints

    labels = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if labels is None:
        return None
    if labels.ndim == 3:
        labels = labels[..., 0]
    mask = np.zeros(labels.shape, bool)
    for g in DYNAMIC_GROUPS:
        mask |= group_mask(labels, g)
    return kpts[label_keypoints(kpts, mask, 0, size)]


def _load_cameras(path: str | None) -> dict:
    if not path or not Path(path).exists():
        return {}
    from semloc.geometry import Camera

    raw = json.loads(Path(path).read_text())
    return {
        n: Camera(c["model"], int(c["width"]), int(c["height"]), np.asarray(c["params"], float)) for n, c in raw.items()
    }


def _ransac_threshold(record: RunRecord) -> float:
    loc = record.pipeline_config.get("localization", {}) if isinstance(record.pipeline_config, dict) else {}
    return float(loc.get("ransac_max_error", 12.0))


def collect_entries(record: RunRecord, n_worst: int = 6, top_k: int = 3) -> list[GalleryEntry]:
    """Gallery entries for the worst queries of ``record`` (empty when artifacts are missing)."""
    art = record.artifacts
    needed = ("image_dir", "features_query", "features_ref", "matches", "log")
    missing = [k for k in needed if not art.get(k) or not Path(art[k]).exists()]
    if missing:
        logger.info("failure gallery skipped for %s: missing %s", record.label, ", ".join(missing))
        return []
    from semloc.features.extract import read_features
    from semloc.geometry import Pose, project
    from semloc.io.h5 import read_matches
    from semloc.pipeline.localize import read_log

    log = read_log(art["log"])
    cameras = _load_cameras(art.get("cameras"))
    model = None
    if art.get("model") and Path(art["model"]).exists():
        from semloc.localization.model import ReferenceModel

        model = ReferenceModel(art["model"])
    thr = _ransac_threshold(record)
    image_dir = Path(art["image_dir"])
    label_dir = Path(art["label_dir"]) if art.get("label_dir") else None
    entries = []
    for q in worst_queries(record, n_worst):
        res = log.get(q.name)
        try:
            fq = read_features(art["features_query"], q.name)
        except KeyError:
            logger.warning("gallery: %s has no features in %s; left out", q.name, art["features_query"])
            continue
        entry = GalleryEntry(
            q.name,
            q.condition,
            image_dir / q.name,
            q.t_err,
            q.r_err,
            q.fallback,
            res.reason if res else "",
            res.num_inliers if res else 0,
            dynamic_kp=_dynamic_keypoints(label_dir, q.name, fq.keypoints, fq.image_size),
        )
        entry.retrieval_known = "retrieval_hit" in q.extra
        entry.retrieval_hit = q.extra.get("retrieval_hit")
        pose = Pose.from_qt(res.qvec, res.tvec) if res else None
        for ref in (res.retrieved if res else [])[:top_k]:
            try:
                m, _ = read_matches(art["matches"], q.name, ref)
            except KeyError:
                m = np.zeros((0, 2), np.int64)
            try:
                fr = read_features(art["features_ref"], ref)
            except KeyError:
                continue
            view = RetrievedView(ref, image_dir / ref, fq.keypoints[m[:, 0]], fr.keypoints[m[:, 1]])
            if model is not None and ref in model and len(m):
                ids = model.point_ids(ref)[m[:, 1]]
                view.has_point = ids >= 0
                cam = cameras.get(q.name)
                # a fallback pose is the top reference's, not RANSAC's: its "inliers" would mislead
                if cam is not None and pose is not None and not (res and res.fallback):
                    xyz = np.zeros((len(ids), 3))
                    xyz[view.has_point] = model.xyz(ids[view.has_point])
                    uv, depth = project(cam, pose, xyz)
                    err = np.linalg.norm(uv - view.kp_query, axis=1)
                    view.inlier = view.has_point & (depth > 0) & (err <= thr)
            entry.views.append(view)
        entries.append(entry)
    return entries


def failure_reasons(record: RunRecord) -> dict[str, dict[str, int]]:
    """condition → {reason: count} over the queries that fail the strictest threshold.

    A query none of whose retrieved images is near its true place (``extra['retrieval_hit']`` is
    None, see :mod:`semloc.experiments.runner`) is a retrieval failure; otherwise the reason is the
    localization log's (e.g. ``"8 inliers < min_inliers=12"``: a fallback pose) or, for a pose that
    was estimated, "pose estimated but inaccurate".
    """
    from semloc.experiments.runner import RETRIEVAL_HIT_DEG, RETRIEVAL_HIT_M

    wrong_place = f"retrieval: no retrieved image within {RETRIEVAL_HIT_M:g} m / {RETRIEVAL_HIT_DEG:g}°"
    strictest = [min(record.thresholds, key=lambda t: t[0])]
    reasons: dict[str, str] = {}
    log_path = record.artifacts.get("log")
    if log_path and Path(log_path).exists():
        from semloc.pipeline.localize import read_log

        reasons = {n: (r.reason or ("fallback" if r.fallback else "")) for n, r in read_log(log_path).items()}
    out: dict[str, dict[str, int]] = {}
    for q in record.queries:
        if q.succeeds(strictest)[0]:
            continue
        if "retrieval_hit" in q.extra and q.extra["retrieval_hit"] is None:
            why = wrong_place
        else:
            why = (
                reasons.get(q.name)
                or q.extra.get("reason")
                or ("fallback pose" if q.fallback else "pose estimated but inaccurate")
            )
        out.setdefault(q.condition or "all", {})
        out[q.condition or "all"][why] = out[q.condition or "all"].get(why, 0) + 1
    return out
