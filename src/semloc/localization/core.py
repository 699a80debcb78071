"""Localize one query in memory: 2D–3D correspondences, covisibility clusters, seeded PnP-RANSAC.

    from semloc.localization import localize_query
    result, inliers = localize_query(keypoints, camera, {"ref1.jpg": m1, "ref2.jpg": m2}, model, conf, name="q.jpg")

``matches`` maps each retrieved reference, in rank order, to its (K, 2) matches (query keypoint
index, reference keypoint index), or is a *match function* ``match_fn(query, reference) -> (K, 2)``
that matches on demand (then ``retrieved`` lists the references in rank order). With
``conf.progressive`` the references are matched in rank order, PnP runs as soon as enough
correspondences exist, and matching stops when a pose passes the early-stop rule
(:func:`passes_early_stop`); otherwise every retrieved image is used, optionally per covisibility
cluster. A query without a pose falls back to the top retrieved reference's pose (``fallback``).

With ``conf.cascade`` a second, cheap match function (``cascade=``, e.g. mutual nearest neighbours
on the same descriptors) runs that progressive pass first; its pose is accepted only when it passes
the same early-stop rule (and ``cascade_min_inliers``) and the pose checks of :func:`_finish`, so it
never rests on weaker evidence than the configured matcher's would. Otherwise the configured
matcher's progressive pass runs from scratch, exactly as without the cascade (``cascade`` in the
result: ``accepted`` or ``escalated``). With ``conf.rerank`` the cheap matcher first orders the
retrieved images by the PnP inliers of its matches to each image alone (a cheap geometric check of
the retrieval, :func:`_rerank`), and both passes go in that order.

Every RANSAC is seeded with :func:`query_seed` (from the seed and the query's name, so a query's
pose does not depend on which other queries are localized). Nothing here reads or writes a file,
logs progress or knows about executors: that is the orchestrator's (:mod:`semloc.pipeline.localize`).
"""

from __future__ import annotations

import time
import zlib
from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from semloc.errors import SemlocError
from semloc.geometry import COLMAP_PIXEL_OFFSET, Camera, Pose
from semloc.io.features import Features
from semloc.io.inliers import QueryInliers
from semloc.localization.confidence import pose_confidence
from semloc.localization.config import LocalizationConfig
from semloc.localization.model import NO_POINT, PointModel
from semloc.localization.ransac import CameraFit, PoseEstimate, estimate_pose, weighted_ransac
from semloc.localization.uncertainty import PoseUncertainty, pose_uncertainty

#: ``match_fn(query, reference) -> (K, 2)`` int matches (query keypoint index, reference keypoint index)
MatchFn = Callable[[str, str], np.ndarray]

#: a query's matches to its retrieved references: reference name → (K, 2) (query, reference) indices
PairMatches = Mapping[str, np.ndarray]

_NO_MATCHES = np.zeros((0, 2), np.int64)


class LocalizationInputError(SemlocError, ValueError):
    """Matches that do not fit the features or the model they are said to come from (one line)."""


@dataclass
class QueryResult:
    """What happened to one query (one line of a localization log)."""

    name: str
    qvec: list[float]  # world → camera, (w, x, y, z)
    tvec: list[float]
    fallback: bool
    reason: str = ""
    retrieved: list[str] = field(default_factory=list)
    num_matches: int = 0
    num_correspondences: int = 0
    num_inliers: int = 0
    num_clusters: int = 0
    cluster: int = -1
    seed: int = 0
    method: str = ""
    time_s: float = 0.0
    precision: str = ""  # precision of the matcher whose matches were used
    matched: list[str] = field(default_factory=list)  # references whose matches were used, in rank order
    stop: str = ""  # progressive: early (the early-stop rule passed) | fallback (full top-n); "" = not progressive
    stop_reason: str = ""
    num_pnp: int = 0  # PnP-RANSAC runs
    #: localization.cascade: accepted (the cheap matcher's pose) | escalated (it failed the rule: the
    #: configured matcher's, as without the cascade); "" = no cascade
    cascade: str = ""
    cascade_matched: list[str] = field(default_factory=list)  # references the cheap matcher matched
    cascade_stop_reason: str = ""  # the early-stop rule on the cheap matcher's matches
    #: localization.rerank: the references in re-ranked order and the PnP inliers of the cheap
    #: matcher's matches to each alone (empty without re-ranking)
    reranked: list[str] = field(default_factory=list)
    rerank_inliers: list[int] = field(default_factory=list)
    #: the matcher whose matches gave the pose (e.g. nn | lightglue; set by the orchestrator)
    matcher: str = ""
    #: where the camera came from (given | exif | default-fov), or refined | estimated when its focal
    #: length (and radial term) were estimated with the pose; "" = given (a dataset's intrinsics)
    camera_source: str = ""
    camera_params: list[float] = field(default_factory=list)  # the camera used (COLMAP order), refined if so
    #: 1 σ along the worst axis (see semloc.localization.uncertainty); None without a pose estimate
    position_uncertainty: float | None = None  # map units
    rotation_uncertainty_deg: float | None = None
    position_uncertainty_ratio: float | None = None  # position_uncertainty / median inlier depth
    #: calibrated probability that the estimated pose is within (0.5 m, 5°) (semloc.localization.confidence)
    confidence: float | None = None

    @property
    def pose(self) -> Pose:
        return Pose.from_qt(self.qvec, self.tvec)


class LocalizedQuery(NamedTuple):
    """The result of :func:`localize_query`: the log entry and the accepted pose's RANSAC inliers."""

    result: QueryResult
    inliers: QueryInliers


@dataclass
class Correspondences:
    """2D–3D correspondences of a query: query keypoint index, 3D point id, reference image."""

    keypoint: np.ndarray
    point3D: np.ndarray
    reference: np.ndarray  # index into the list of reference names used
    num_matches: int

    def __len__(self) -> int:
        return len(self.keypoint)


def query_seed(seed: int, name: str) -> int:
    """Per-query RANSAC seed from the stage seed and the query's name (order independent)."""
    return int((int(seed) * 1_000_003 + zlib.crc32(name.encode())) % (2**31 - 1))


def as_match_fn(matches: PairMatches | MatchFn) -> MatchFn:
    """A :data:`MatchFn` for matches given either way (a reference without matches has none)."""
    if callable(matches):
        return matches
    pair_matches = matches
    return lambda query, reference: pair_matches.get(reference, _NO_MATCHES)


def correspondences_from_matches(
    query: str, matches_by_ref: Sequence[tuple[str, np.ndarray]], model: PointModel
) -> Correspondences:
    """2D–3D correspondences from (reference, matches) lists; ``reference`` indexes that list and
    a (keypoint, 3D point) pair seen through several references is kept once (first reference)."""
    kps, pts, refs = [], [], []
    num_matches = 0
    for r_idx, (ref, m) in enumerate(matches_by_ref):
        num_matches += len(m)
        if not len(m):
            continue
        ids = model.point_ids(ref)
        if m[:, 1].max() >= len(ids):
            raise LocalizationInputError(
                f"matches of ({query}, {ref}) index keypoint {m[:, 1].max()} but the model image has "
                f"{len(ids)}: the reference features differ from those the model was built with"
            )
        p3d = ids[m[:, 1]]
        ok = p3d != NO_POINT
        kps.append(m[ok, 0])
        pts.append(p3d[ok])
        refs.append(np.full(int(ok.sum()), r_idx))
    if not kps:
        empty = np.zeros(0, np.int64)
        return Correspondences(empty, empty, empty, num_matches)
    kp, pt, rf = np.concatenate(kps), np.concatenate(pts), np.concatenate(refs)
    _, first = np.unique(np.stack([kp, pt], 1), axis=0, return_index=True)
    first = np.sort(first)
    return Correspondences(kp[first], pt[first], rf[first], num_matches)


def gather_correspondences(
    query: str, references: Sequence[str], model: PointModel, matches: PairMatches | MatchFn
) -> Correspondences:
    """Query keypoint → 3D point pairs through the matches to each reference image (a pair seen
    through several references is kept once)."""
    match_fn = as_match_fn(matches)
    return correspondences_from_matches(query, [(ref, match_fn(query, ref)) for ref in references], model)


def covisibility_clusters(references: Sequence[str], model: PointModel) -> list[list[str]]:
    """Connected components of the references through shared 3D points, largest first (ties: by
    the rank of their best retrieved image)."""
    sets = [set(model.point_ids(r)[model.point_ids(r) != NO_POINT].tolist()) for r in references]
    parent = list(range(len(references)))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in range(len(references)):
        for j in range(i + 1, len(references)):
            if sets[i] & sets[j]:
                parent[root(j)] = root(i)
    groups: dict[int, list[int]] = defaultdict(list)
    for i in range(len(references)):
        groups[root(i)].append(i)
    ordered = sorted(groups.values(), key=lambda g: (-len(g), g[0]))
    return [[references[i] for i in g] for g in ordered]


def passes_early_stop(
    est: PoseEstimate | None, num_correspondences: int, conf: LocalizationConfig, min_inliers: int = 0
) -> bool:
    """The progressive confidence rule: enough inliers (``early_stop_inliers`` and ``min_inliers`` of
    the config, and the caller's ``min_inliers``) and a high enough inlier ratio."""
    if est is None or num_correspondences == 0:
        return False
    return (
        est.num_inliers >= max(conf.early_stop_inliers, conf.min_inliers, min_inliers)
        and est.num_inliers / num_correspondences >= conf.early_stop_inlier_ratio
    )


@dataclass
class _Query:
    """One query's fixed inputs for the solver."""

    name: str
    keypoints: np.ndarray  # (N, 2) float64
    weights: np.ndarray | None
    camera: object  # pycolmap camera
    seed: int
    point_weights: Mapping[int, float] | None
    fit: CameraFit = field(default_factory=CameraFit)
    camera_source: str = "given"


#: camera sources of a query camera that was not given (``camera_source`` of :func:`localize_query`)
UNGIVEN_SOURCES = ("exif", "default-fov")


def camera_fit(camera_source: str, conf: LocalizationConfig) -> tuple[CameraFit, str]:
    """(what to estimate of the camera, the source the result reports) for a query camera from
    ``camera_source`` (given | exif | default-fov) under ``conf.camera_mode``. Given intrinsics are
    kept (unless ``refine_focal_length``); an EXIF focal length is refined (refine, estimate); the
    default field of view is refined (refine) or only the start of a focal-length RANSAC (estimate)."""
    mode = conf.camera_mode
    if camera_source not in UNGIVEN_SOURCES or mode == "fixed":
        return CameraFit(), camera_source or "given"
    radial = CameraFit(refine_focal=True, refine_radial=True, radial_min_inliers=conf.radial_min_inliers)
    if camera_source == "exif":
        return radial, "refined"
    if mode == "refine":
        return radial, "estimated"
    return CameraFit(True, True, True, conf.radial_min_inliers), "estimated"


def _solve(q: _Query, corr: Correspondences, model: PointModel, conf: LocalizationConfig) -> PoseEstimate | None:
    if len(corr) == 0:
        return None
    if corr.keypoint.max() >= len(q.keypoints):
        raise LocalizationInputError(
            f"{q.name}: matches index query keypoint {corr.keypoint.max()} but the query has {len(q.keypoints)}"
        )
    p2d = q.keypoints[corr.keypoint] + COLMAP_PIXEL_OFFSET
    p3d = model.xyz(corr.point3D)
    if q.weights is not None:
        w = q.weights[corr.keypoint]
        if q.point_weights:  # reference-side weight mode: 3D points seen on dynamic objects
            w = w * np.array([q.point_weights.get(int(p), 1.0) for p in corr.point3D])
        return weighted_ransac(p2d, p3d, w, q.camera, conf, q.seed, fit=q.fit)
    return estimate_pose(p2d, p3d, q.camera, conf, q.seed, fit=q.fit)


def _uncertainty(q: _Query, est: PoseEstimate, corr: Correspondences, model: PointModel) -> PoseUncertainty:
    mask = est.inlier_mask
    p2d = q.keypoints[corr.keypoint[mask]] + COLMAP_PIXEL_OFFSET
    camera = est.camera if est.camera is not None else q.camera
    return pose_uncertainty(est.pose, camera, p2d, model.xyz(corr.point3D[mask]), est.camera_params)


def _finite(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


def _rule_failure(result: QueryResult, unc: PoseUncertainty, focal: float, longest: int, conf) -> str:
    """Why an estimate with enough inliers is still no pose ("" when it passes the rule)."""
    if result.camera_source == "estimated":
        lo, hi = conf.focal_range
        if not lo <= focal / longest <= hi:
            return f"estimated focal length {focal:.0f} px is {focal / longest:.2f} x the longest side, outside focal_range {conf.focal_range}"
    if not unc.rotation_deg <= conf.max_rotation_uncertainty_deg:
        return f"rotation uncertainty {unc.rotation_deg:.3g} deg > max_rotation_uncertainty_deg={conf.max_rotation_uncertainty_deg}"
    if not unc.position_ratio <= conf.max_position_uncertainty_ratio:
        return (
            f"position uncertainty {unc.position_ratio:.3g} of the scene depth > "
            f"max_position_uncertainty_ratio={conf.max_position_uncertainty_ratio}"
        )
    return ""


def _inliers(query: str, references: Sequence[str], corr: Correspondences, mask: np.ndarray) -> QueryInliers:
    used = sorted(set(corr.reference[mask].tolist()))
    remap = {old: new for new, old in enumerate(used)}
    return QueryInliers(
        query,
        [references[i] for i in used],
        corr.keypoint[mask],
        corr.point3D[mask],
        np.array([remap[int(i)] for i in corr.reference[mask]], np.int64),
    )


#: the best estimate so far: (estimate, cluster index, its correspondences, the references they come through)
_Best = tuple[PoseEstimate, int, Correspondences, list[str]]


def _fallback_reason(result: QueryResult, best: _Best | None, retrieved: Sequence[str], refs: list[str], conf) -> str:
    if not retrieved:
        return "no retrieved reference images"
    if not refs:
        return "no retrieved image is in the reference model"
    if result.num_correspondences == 0:
        return "no 2D-3D correspondences"
    if best is None:
        return "RANSAC found no pose"
    return f"{result.num_inliers} inliers < min_inliers={conf.min_inliers}"


def _finish(
    q: _Query,
    result: QueryResult,
    best: _Best | None,
    refs: list[str],
    retrieved: Sequence[str],
    model: PointModel,
    conf: LocalizationConfig,
    t0: float,
) -> LocalizedQuery:
    """Accept the best estimate — enough inliers, and it passes the rule on its uncertainty and (if
    estimated) focal length — or fall back to the top retrieved image's pose; the inliers."""
    inliers = QueryInliers(result.name)
    camera: Any = q.camera  # a pycolmap camera
    failure = ""
    if best is not None and best[0].num_inliers >= conf.min_inliers:
        est = best[0]
        if est.camera is not None:
            camera = est.camera
        unc = _uncertainty(q, est, best[2], model)
        result.position_uncertainty = _finite(unc.position)
        result.rotation_uncertainty_deg = _finite(unc.rotation_deg)
        result.position_uncertainty_ratio = _finite(unc.position_ratio)
        ratio = est.num_inliers / max(len(best[2]), 1)  # of the correspondences the pose was solved from
        result.confidence = pose_confidence(est.num_inliers, ratio, unc.rotation_deg, unc.position_ratio)
        if conf.uncertainty_rule:
            failure = _rule_failure(result, unc, float(camera.params[0]), max(camera.width, camera.height), conf)
    result.camera_params = [float(v) for v in np.asarray(camera.params)]
    if best is not None and best[0].num_inliers >= conf.min_inliers and not failure:
        est, c_idx, corr, names = best
        result.num_inliers, result.cluster = est.num_inliers, c_idx
        pose = est.pose
        inliers = _inliers(result.name, names, corr, est.inlier_mask)
    elif failure:
        assert best is not None
        result.fallback, result.reason = True, failure
        result.num_inliers = best[0].num_inliers
        pose = model.pose(refs[0]) if refs else Pose.identity()
    else:
        result.fallback = True
        result.num_inliers = best[0].num_inliers if best is not None else 0
        result.reason = _fallback_reason(result, best, retrieved, refs, conf)
        pose = model.pose(refs[0]) if refs else Pose.identity()
    result.qvec, result.tvec = [float(v) for v in pose.qvec], [float(v) for v in pose.t]
    result.time_s = round(time.perf_counter() - t0, 4)
    return LocalizedQuery(result, inliers)


def _pending(
    q: _Query, retrieved: Sequence[str], corr_stats: tuple[int, int, int], matched: Sequence[str], num_pnp: int
) -> QueryResult:
    """A query's log entry before :func:`_finish` fills in the pose (or the fallback)."""
    num_matches, num_correspondences, num_clusters = corr_stats
    return QueryResult(
        camera_source=q.camera_source,
        name=q.name,
        qvec=[],
        tvec=[],
        fallback=False,
        retrieved=list(retrieved),
        num_matches=int(num_matches),
        num_correspondences=int(num_correspondences),
        num_clusters=int(num_clusters),
        seed=q.seed,
        method="weighted-ransac" if q.weights is not None else "pycolmap-lo-ransac",
        matched=list(matched),
        num_pnp=int(num_pnp),
    )


@dataclass
class _Pass:
    """One progressive pass over the retrieved references with one match function."""

    est: PoseEstimate | None
    corr: Correspondences
    matched: list[str]
    num_pnp: int
    stop: str  # early | fallback
    stop_reason: str


def _progressive_pass(
    q: _Query,
    refs: Sequence[str],
    model: PointModel,
    match_fn: MatchFn,
    conf: LocalizationConfig,
    min_inliers: int = 0,
) -> _Pass:
    """Match ``refs`` one at a time, in rank order; after each, once at least
    ``progressive_min_correspondences`` correspondences exist, PnP-RANSAC runs on all of them and
    matching stops as soon as the estimate passes :func:`passes_early_stop` (``stop`` = ``early``).
    Otherwise every reference is matched (``stop`` = ``fallback``) and the last estimate — on all
    correspondences — is the answer."""
    matched: list[tuple[str, np.ndarray]] = []
    est: PoseEstimate | None = None
    corr = correspondences_from_matches(q.name, [], model)
    solved_at = -1  # number of references the current estimate was computed with
    num_pnp = 0
    for ref in refs:
        matched.append((ref, np.asarray(match_fn(q.name, ref)).reshape(-1, 2)))
        corr = correspondences_from_matches(q.name, matched, model)
        if len(corr) < conf.progressive_min_correspondences:
            continue
        est = _solve(q, corr, model, conf)
        num_pnp, solved_at = num_pnp + 1, len(matched)
        if est is not None and passes_early_stop(est, len(corr), conf, min_inliers):
            ratio = est.num_inliers / len(corr)
            reason = (
                f"{est.num_inliers} inliers ({ratio:.2f} of {len(corr)}) after {len(matched)} of {len(refs)} references"
            )
            return _Pass(est, corr, [r for r, _ in matched], num_pnp, "early", reason)
    if 0 < len(corr) and solved_at != len(matched):  # the last references added too few to solve before
        est = _solve(q, corr, model, conf)
        num_pnp += 1
    got = f"{est.num_inliers} inliers of {len(corr)}" if est is not None else f"no pose from {len(corr)}"
    need = max(conf.early_stop_inliers, min_inliers)
    reason = (
        f"all {len(refs)} references matched; {got} (rule: >= {need} inliers, ratio >= {conf.early_stop_inlier_ratio})"
    )
    return _Pass(est, corr, [r for r, _ in matched], num_pnp, "fallback", reason)


def _progressive(
    q: _Query,
    retrieved: Sequence[str],
    model: PointModel,
    match_fn: MatchFn,
    conf: LocalizationConfig,
    cascade: MatchFn | None = None,
) -> LocalizedQuery:
    """Progressive localization (:func:`_progressive_pass`), after the cheap ``cascade`` pass when
    one is given: its pose is kept when it stopped early and :func:`_finish` accepts it; otherwise
    the configured matcher's pass runs from scratch (the same seed: the result is that of a run
    without the cascade, but for the ``cascade*`` fields and the time). With ``conf.rerank`` the
    cheap matcher first orders the references (:func:`_rerank`; the first ``rerank_keep`` kept) and
    both passes go in that order; ``cascade_accept: false`` skips the cheap pass."""
    t0 = time.perf_counter()
    refs = [r for r in retrieved if r in model]
    cheap: _Pass | None = None
    ranked: tuple[list[str], list[int]] | None = None
    if cascade is not None and conf.rerank:
        cascade = _memoized(cascade)
        ranked = _rerank(q, refs, model, cascade, conf)
        refs = ranked[0][: conf.rerank_keep] if conf.rerank_keep else ranked[0]
    if cascade is not None and conf.cascade_accept:
        cheap = _progressive_pass(q, refs, model, cascade, conf, conf.cascade_min_inliers)
        if cheap.stop == "early":
            located = _finish_pass(q, cheap, refs, retrieved, model, conf, t0)
            if not located.result.fallback:
                located.result.cascade = "accepted"
                located.result.cascade_matched = list(cheap.matched)
                located.result.cascade_stop_reason = cheap.stop_reason
                _record_rerank(located.result, ranked)
                return located
            cheap.stop_reason += f"; rejected: {located.result.reason}"
    located = _finish_pass(q, _progressive_pass(q, refs, model, match_fn, conf), refs, retrieved, model, conf, t0)
    if cheap is not None:
        located.result.cascade = "escalated"
        located.result.cascade_matched = list(cheap.matched)
        located.result.cascade_stop_reason = cheap.stop_reason
    _record_rerank(located.result, ranked)
    return located


def _memoized(match_fn: MatchFn) -> MatchFn:
    """``match_fn`` that matches each (query, reference) once (re-ranking, then the cascade's pass)."""
    done: dict[tuple[str, str], np.ndarray] = {}

    def match(query: str, reference: str) -> np.ndarray:
        if (query, reference) not in done:
            done[query, reference] = np.asarray(match_fn(query, reference)).reshape(-1, 2)
        return done[query, reference]

    return match


def _rerank(
    q: _Query, refs: Sequence[str], model: PointModel, match_fn: MatchFn, conf: LocalizationConfig
) -> tuple[list[str], list[int]]:
    """``refs`` ordered by the inliers of a PnP-RANSAC on ``match_fn``'s matches to each reference alone
    (a cheap geometric check of the retrieval; fewer than ``progressive_min_correspondences``
    correspondences count as 0), most first, ties in retrieval order; and those inlier counts."""
    inliers = []
    for ref in refs:
        corr = correspondences_from_matches(q.name, [(ref, np.asarray(match_fn(q.name, ref)).reshape(-1, 2))], model)
        est = _solve(q, corr, model, conf) if len(corr) >= conf.progressive_min_correspondences else None
        inliers.append(est.num_inliers if est is not None else 0)
    order = sorted(range(len(refs)), key=lambda i: (-inliers[i], i))
    return [refs[i] for i in order], [inliers[i] for i in order]


def _record_rerank(result: QueryResult, ranked: tuple[list[str], list[int]] | None) -> None:
    if ranked is not None:
        result.reranked, result.rerank_inliers = list(ranked[0]), [int(n) for n in ranked[1]]


def _finish_pass(
    q: _Query,
    done: _Pass,
    refs: list[str],
    retrieved: Sequence[str],
    model: PointModel,
    conf: LocalizationConfig,
    t0: float,
) -> LocalizedQuery:
    """The log entry and inliers of a progressive pass (:func:`_finish` on its last estimate)."""
    result = _pending(q, retrieved, (done.corr.num_matches, len(done.corr), 1), done.matched, done.num_pnp)
    result.stop, result.stop_reason = done.stop, done.stop_reason
    best = (done.est, 0, done.corr, list(done.matched)) if done.est is not None else None
    return _finish(q, result, best, refs, retrieved, model, conf, t0)


def _all_at_once(
    q: _Query, retrieved: Sequence[str], model: PointModel, match_fn: MatchFn, conf: LocalizationConfig
) -> LocalizedQuery:
    """Every retrieved reference (per covisibility cluster when enabled; the cluster with the most
    inliers wins)."""
    t0 = time.perf_counter()
    refs = [r for r in retrieved if r in model]
    clusters = covisibility_clusters(refs, model) if (conf.covisibility_clustering and refs) else [refs]
    best: _Best | None = None
    num_matches = num_corr = num_pnp = 0
    for c_idx, cluster in enumerate(clusters):
        corr = gather_correspondences(q.name, cluster, model, match_fn)
        num_matches += corr.num_matches
        num_corr += len(corr)
        est = _solve(q, corr, model, conf)
        num_pnp += int(len(corr) > 0)
        if est is not None and (best is None or est.num_inliers > best[0].num_inliers):
            best = (est, c_idx, corr, list(cluster))
    result = _pending(q, retrieved, (num_matches, num_corr, len(clusters)), refs, num_pnp)
    return _finish(q, result, best, refs, retrieved, model, conf, t0)


def localize_query(
    keypoints: Features | np.ndarray,
    camera: Camera,
    matches: PairMatches | MatchFn,
    model: PointModel,
    conf: LocalizationConfig,
    *,
    name: str = "query",
    retrieved: Sequence[str] | None = None,
    seed: int = 0,
    weights: np.ndarray | None = None,
    point_weights: Mapping[int, float] | None = None,
    camera_source: str = "given",
    cascade: PairMatches | MatchFn | None = None,
) -> LocalizedQuery:
    """Localize one query against its retrieved reference images, in memory.

    ``keypoints``: the query's features (or its (N, 2) keypoints, original-image pixels, pixel
    centres at integer coordinates). ``matches``: reference → (K, 2) matches in rank order, or a
    :data:`MatchFn` with ``retrieved`` in rank order. ``weights``: per-keypoint weights for weighted
    RANSAC (``conf.weighted``; uniform when not given), ``point_weights``: 3D point id → weight.
    ``name`` keys the RANSAC seed (:func:`query_seed`). ``camera_source``: where ``camera`` came from
    (given | exif | default-fov); with ``conf.camera_mode`` it says what of the camera is estimated
    with the pose (:func:`camera_fit`), and the result's ``camera_params`` are the camera used.
    ``cascade``: the cheap matcher's matches (or match function), tried first when
    ``conf.cascade`` is set (see the module docstring). Returns the log entry and the inliers of the
    accepted pose; never raises for a hard query (no matches, a degenerate configuration): that is
    a fallback."""
    kp = keypoints.keypoints if isinstance(keypoints, Features) else keypoints
    if retrieved is None:
        if callable(matches):
            raise TypeError("localize_query: a match function needs the retrieved references (retrieved=...)")
        retrieved = list(matches)
    if conf.weighted:
        weights = np.ones(len(kp)) if weights is None else np.asarray(weights, np.float64)
    else:
        weights, point_weights = None, None
    if camera_source not in ("given", "", *UNGIVEN_SOURCES):
        raise ValueError(f"localize_query: camera_source {camera_source!r} is not given, exif or default-fov")
    fit, source = camera_fit(camera_source, conf)
    q = _Query(
        name,
        np.asarray(kp, np.float64),
        weights,
        camera.to_pycolmap(),
        query_seed(seed, name),
        point_weights,
        fit,
        source,
    )
    if conf.cascade and cascade is None:
        raise ValueError(f"localize_query: cascade={conf.cascade!r} needs the cheap matcher's matches (cascade=...)")
    if conf.progressive:
        cheap = as_match_fn(cascade) if cascade is not None and conf.cascade else None
        return _progressive(q, retrieved, model, as_match_fn(matches), conf, cheap)
    return _all_at_once(q, retrieved, model, as_match_fn(matches), conf)
