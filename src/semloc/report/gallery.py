"""Failure gallery: the worst queries, their top retrieved images and the matches drawn on them.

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

logger = logging.getLogger(__name__)

INLIER = (40, 200, 60)
OUTLIER = (220, 50, 50)
DYNAMIC = (230, 0, 230)
UNKNOWN = (60, 120, 230)  # a match whose inlier status is unknown (no query camera or model)
DYNAMIC_GROUPS = ("human", "vehicle")
MAX_OUTLIER_LINES = 150
MAX_INLIER_LINES = 150


def _thin(idx: np.ndarray, limit: int) -> np.ndarray:
    """At most ``limit`` evenly spaced entries (deterministic, keeps the picture readable)."""
    if len(idx) <= limit:
        return idx
    return idx[np.linspace(0, len(idx) - 1, limit).astype(int)]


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


def _read_rgb(path: Path, max_side: int = 480) -> tuple[np.ndarray, float]:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"cannot read image {path}")
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    scale = min(1.0, max_side / max(img.shape[:2]))
    if scale < 1.0:
        img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return img, scale


def _pt(p: np.ndarray, scale: float, dx: int = 0) -> tuple[int, int]:
    return int(round(p[0] * scale)) + dx, int(round(p[1] * scale))


def draw_view(entry: GalleryEntry, view: RetrievedView, max_side: int = 480) -> np.ndarray:
    """Query and reference side by side with inliers (green), outliers (red) and dynamic keypoints."""
    q, sq = _read_rgb(entry.image_path, max_side)
    r, sr = _read_rgb(view.image_path, max_side)
    h = max(q.shape[0], r.shape[0])
    canvas = np.full((h, q.shape[1] + r.shape[1], 3), 255, np.uint8)
    canvas[: q.shape[0], : q.shape[1]] = q
    canvas[: r.shape[0], q.shape[1] :] = r
    dx = q.shape[1]
    known = view.inlier is not None
    inl = view.inlier if view.inlier is not None else np.zeros(len(view.kp_query), bool)
    for i in _thin(np.flatnonzero(~inl), MAX_OUTLIER_LINES):
        color = OUTLIER if known else UNKNOWN
        cv2.line(canvas, _pt(view.kp_query[i], sq), _pt(view.kp_ref[i], sr, dx), color, 1, cv2.LINE_AA)
    for i in np.flatnonzero(inl):
        cv2.circle(canvas, _pt(view.kp_query[i], sq), 2, INLIER, -1, cv2.LINE_AA)
        cv2.circle(canvas, _pt(view.kp_ref[i], sr, dx), 2, INLIER, -1, cv2.LINE_AA)
    for i in _thin(np.flatnonzero(inl), MAX_INLIER_LINES):
        cv2.line(canvas, _pt(view.kp_query[i], sq), _pt(view.kp_ref[i], sr, dx), INLIER, 1, cv2.LINE_AA)
    if entry.dynamic_kp is not None:
        for p in entry.dynamic_kp:
            cv2.circle(canvas, _pt(p, sq), 3, DYNAMIC, 1, cv2.LINE_AA)
    return canvas


def draw_entry(entry: GalleryEntry, path: Path, max_side: int = 420) -> Path:
    """All retrieved views of a query stacked vertically, with a caption strip per view."""
    rows = []
    for view in entry.views:
        img = draw_view(entry, view, max_side)
        if view.inlier is not None:
            caption = f"{view.name}: {len(view.kp_query)} matches, {int(view.inlier.sum())} inliers"
        elif entry.fallback:
            caption = f"{view.name}: {len(view.kp_query)} matches (fallback pose: RANSAC's inliers are not logged)"
        else:
            caption = f"{view.name}: {len(view.kp_query)} matches (inliers unknown: no query camera)"
        strip = np.full((22, img.shape[1], 3), 255, np.uint8)
        cv2.putText(strip, caption[:110], (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        rows.append(np.vstack([strip, img]))
    if not rows:
        img, _ = _read_rgb(entry.image_path, max_side)
        strip = np.full((22, img.shape[1], 3), 255, np.uint8)
        cv2.putText(strip, "no retrieved images", (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        rows.append(np.vstack([strip, img]))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(np.vstack(rows), cv2.COLOR_RGB2BGR)):
        raise OSError(f"cannot write {path}")
    return path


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
