"""The localization stage: for each query, 2D–3D correspondences through the matched reference
keypoints' 3D points, then seeded PnP-RANSAC; a failure falls back to the top retrieved image's pose.

Output folder layout::

    <output>/log.jsonl      one JSON object per query (appended as queries finish; resumable)
    <output>/inliers.jsonl  the accepted pose's inlier correspondences per query (semloc.io.inliers)
    <output>/poses.txt      visuallocalization.net submission (``name qw qx qy qz tx ty tz``, world→camera)
    <output>/summary.json   counts, fallbacks, seed, timing

Matches come from a matches file or from a *match function* ``match_fn(query, reference) -> (K, 2)``
(query keypoint, reference keypoint) that matches on demand. With ``progressive`` on, the retrieved
references are matched in rank order, PnP runs as soon as enough correspondences exist, and matching
stops when a pose passes the early-stop rule (``early_stop_inliers`` and ``early_stop_inlier_ratio``);
otherwise every retrieved image is matched (the fallback). The log records which references were
matched (``matched``) and why matching stopped (``stop``: ``early`` | ``fallback``; empty when not
progressive).

Every RANSAC is seeded with :func:`query_seed` (from the stage seed and the query name, so a query's
pose does not depend on which other queries are localized); the seed is in the log.
"""

from __future__ import annotations

import json
import logging
import shutil
import tempfile
import time
import zlib
from collections import defaultdict
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol, TypeGuard, runtime_checkable

import numpy as np
from tqdm import tqdm

from semloc.config import to_dict
from semloc.datasets.base import ImageRecord
from semloc.geometry import Pose
from semloc.io.atomic import atomic_write_text
from semloc.io.h5 import read_attrs, read_entry, read_matches
from semloc.io.identity import claim_folder, make_identity
from semloc.io.inliers import INLIERS_FILE, QueryInliers, write_inliers
from semloc.io.pairs import read_pairs
from semloc.io.poses import write_submission
from semloc.localization.config import LocalizationConfig
from semloc.localization.model import NO_POINT, ReferenceModel
from semloc.localization.ransac import PoseEstimate, estimate_pose, weighted_ransac
from semloc.reconstruction.database import COLMAP_PIXEL_OFFSET
from semloc.runtime.executor import (
    Executor,
    ExecutorConfig,
    LocalExecutor,
    Task,
    WorkUnit,
    as_executor,
    chunk_size,
    make_units,
)

logger = logging.getLogger(__name__)

LOG_FILE = "log.jsonl"
POSES_FILE = "poses.txt"
SUMMARY_FILE = "summary.json"

#: ``match_fn(query, reference) -> (K, 2)`` int matches (query keypoint index, reference keypoint index)
MatchFn = Callable[[str, str], np.ndarray]

#: queries per work unit when the executor config does not say
LOCALIZE_CHUNK = 4

#: what a worker's on-demand matcher stored for the driver: (query, reference, matches0, matching_scores0)
MatchRecord = tuple[str, str, np.ndarray, np.ndarray]


class WorkerMatcher(Protocol):
    """The worker side of a :class:`DistributableMatchFn`: bound to one query's inputs (read by
    the driver), it is that query's :data:`MatchFn`; ``take_records`` hands over what it matched."""

    def bind(self, inputs: Any) -> MatchFn: ...

    def take_records(self) -> list[MatchRecord]: ...


@runtime_checkable
class DistributableMatchFn(Protocol):
    """An on-demand :data:`MatchFn` that progressive localization can run on an executor's workers:
    the driver reads what one query's matching needs (``load_inputs``, picklable), each worker
    builds its own matcher once (``worker_setup()``: a picklable function and its arguments that
    return a :class:`WorkerMatcher`), and the driver stores the pairs the workers matched
    (``record``) as it would have its own."""

    def __call__(self, query: str, reference: str) -> np.ndarray: ...

    def load_inputs(self, query: str, references: Sequence[str]) -> Any: ...

    def worker_setup(self) -> tuple[Callable[..., WorkerMatcher], tuple[Any, ...]]: ...

    def record(self, records: Sequence[MatchRecord]) -> None: ...


#: a query's matches to its retrieved references, read by the driver: reference name → M×2 (query, ref) indices
PairMatches = dict[str, np.ndarray]


@dataclass
class QueryResult:
    """What happened to one query (one line of ``log.jsonl``)."""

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

    @property
    def pose(self) -> Pose:
        return Pose.from_qt(self.qvec, self.tvec)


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


def is_finished(output: str | Path) -> bool:
    output = Path(output)
    return (output / POSES_FILE).exists() and (output / SUMMARY_FILE).exists()


def matches_file_reader(matches: str | Path) -> MatchFn:
    """A :data:`MatchFn` reading a matches file; a pair that is not in it has no matches."""

    def read(query: str, reference: str) -> np.ndarray:
        try:
            m, _ = read_matches(matches, query, reference)
        except KeyError:
            return np.zeros((0, 2), np.int64)
        return m

    return read


def _to_match_fn(matches: str | Path | MatchFn | PairMatches) -> MatchFn:
    if isinstance(matches, dict):  # already read by the driver (a worker's input)
        pair_matches = matches
        return lambda query, reference: pair_matches.get(reference, np.zeros((0, 2), np.int64))
    return matches if callable(matches) else matches_file_reader(matches)


def correspondences_from_matches(
    query: str, matches_by_ref: Sequence[tuple[str, np.ndarray]], model: ReferenceModel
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
            raise ValueError(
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
    query: str, references: Sequence[str], model: ReferenceModel, matches: str | Path | MatchFn
) -> Correspondences:
    """Query keypoint → 3D point pairs through the matches to each reference image (a pair seen
    through several references is kept once). ``matches``: a matches file or a :data:`MatchFn`."""
    match_fn = _to_match_fn(matches)
    return correspondences_from_matches(query, [(ref, match_fn(query, ref)) for ref in references], model)


def covisibility_clusters(references: Sequence[str], model: ReferenceModel) -> list[list[str]]:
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


#: a query's keypoints (and keypoint weights), read by the driver
QueryFeatures = tuple[np.ndarray, np.ndarray | None]


def _query_inputs(features: Path | QueryFeatures, name: str, want_weights: bool) -> QueryFeatures:
    if isinstance(features, tuple):
        return features
    entry = read_entry(features, name)
    weights = entry.get("weights") if want_weights else None
    return entry["keypoints"].astype(np.float64), (None if weights is None else weights.astype(np.float64))


def _solve(
    corr: Correspondences,
    keypoints: np.ndarray,
    weights: np.ndarray | None,
    model: ReferenceModel,
    camera,
    conf: LocalizationConfig,
    seed: int,
    point_weights: dict[int, float] | None = None,
) -> PoseEstimate | None:
    if len(corr) == 0:
        return None
    if corr.keypoint.max() >= len(keypoints):
        raise ValueError(f"matches index query keypoint {corr.keypoint.max()} of {len(keypoints)}")
    p2d = keypoints[corr.keypoint] + COLMAP_PIXEL_OFFSET
    p3d = model.xyz(corr.point3D)
    if weights is not None:
        w = weights[corr.keypoint]
        if point_weights:  # reference-side weight mode: 3D points seen on dynamic objects
            w = w * np.array([point_weights.get(int(p), 1.0) for p in corr.point3D])
        return weighted_ransac(p2d, p3d, w, camera, conf, seed)
    return estimate_pose(p2d, p3d, camera, conf, seed)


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


def _finish(
    result: QueryResult,
    best: tuple[PoseEstimate, int, Correspondences, list[str]] | None,
    refs: list[str],
    retrieved: Sequence[str],
    model: ReferenceModel,
    conf: LocalizationConfig,
    t0: float,
) -> tuple[QueryResult, QueryInliers]:
    """Accept the best estimate or fall back to the top retrieved image's pose; the inliers."""
    inliers = QueryInliers(result.name)
    if best is not None and best[0].num_inliers >= conf.min_inliers:
        est, c_idx, corr, names = best
        result.num_inliers, result.cluster = est.num_inliers, c_idx
        pose = est.pose
        inliers = _inliers(result.name, names, corr, est.inlier_mask)
    else:
        result.fallback = True
        result.num_inliers = best[0].num_inliers if best is not None else 0
        if not retrieved:
            result.reason = "no retrieved reference images"
        elif not refs:
            result.reason = "no retrieved image is in the reference model"
        elif result.num_correspondences == 0:
            result.reason = "no 2D-3D correspondences"
        elif best is None:
            result.reason = "RANSAC found no pose"
        else:
            result.reason = f"{result.num_inliers} inliers < min_inliers={conf.min_inliers}"
        pose = model.pose(refs[0]) if refs else Pose.identity()
    result.qvec, result.tvec = [float(v) for v in pose.qvec], [float(v) for v in pose.t]
    result.time_s = round(time.perf_counter() - t0, 4)
    return result, inliers


def _prepare(
    query: ImageRecord,
    model: ReferenceModel,
    features: str | Path | QueryFeatures,
    conf: LocalizationConfig,
    point_weights: dict[int, float] | None,
) -> tuple[np.ndarray, np.ndarray | None]:
    keypoints, weights = _query_inputs(
        features if isinstance(features, tuple) else Path(features), query.name, conf.weighted
    )
    if conf.weighted and weights is None:
        if not point_weights:
            logger.warning("%s: no 'weights' in the features file; weighted RANSAC uses uniform weights", query.name)
        weights = np.ones(len(keypoints))
    return keypoints, weights


def _pending_result(
    name: str,
    retrieved: Sequence[str],
    num_matches: int,
    num_correspondences: int,
    num_clusters: int,
    seed: int,
    weights: np.ndarray | None,
    matched: Sequence[str],
    num_pnp: int,
) -> QueryResult:
    """A query's log entry before :func:`_finish` fills in the pose (or the fallback)."""
    return QueryResult(
        name=name,
        qvec=[],
        tvec=[],
        fallback=False,
        retrieved=list(retrieved),
        num_matches=int(num_matches),
        num_correspondences=int(num_correspondences),
        num_clusters=int(num_clusters),
        seed=seed,
        method="weighted-ransac" if weights is not None else "pycolmap-lo-ransac",
        matched=list(matched),
        num_pnp=int(num_pnp),
    )


def passes_early_stop(est: PoseEstimate | None, num_correspondences: int, conf: LocalizationConfig) -> bool:
    """The progressive confidence rule: enough inliers and a high enough inlier ratio."""
    if est is None or num_correspondences == 0:
        return False
    return (
        est.num_inliers >= max(conf.early_stop_inliers, conf.min_inliers)
        and est.num_inliers / num_correspondences >= conf.early_stop_inlier_ratio
    )


def localize_query_progressive(
    query: ImageRecord,
    retrieved: Sequence[str],
    model: ReferenceModel,
    keypoints: np.ndarray,
    match_fn: MatchFn,
    conf: LocalizationConfig,
    seed: int,
    weights: np.ndarray | None = None,
    point_weights: dict[int, float] | None = None,
) -> tuple[QueryResult, QueryInliers]:
    """Localize one query matching its retrieved references one at a time, in rank order.

    ``match_fn(query, reference)`` is called only for the references that are needed (the caller
    keeps the query's features loaded across calls). After each reference, once at least
    ``progressive_min_correspondences`` 2D–3D correspondences exist, PnP-RANSAC runs on all of
    them; matching stops as soon as the estimate passes :func:`passes_early_stop` (``stop`` =
    ``early``). Otherwise every retrieved reference is matched (``stop`` = ``fallback``) and the
    last estimate — on all correspondences — is the answer. Never raises for a hard query."""
    t0 = time.perf_counter()
    qseed = query_seed(seed, query.name)
    refs = [r for r in retrieved if r in model]
    camera = query.camera.to_pycolmap()
    matched: list[tuple[str, np.ndarray]] = []
    est: PoseEstimate | None = None
    corr = correspondences_from_matches(query.name, [], model)
    solved_at = -1  # number of references the current estimate was computed with
    num_pnp = 0
    stop, stop_reason = "fallback", ""
    for ref in refs:
        matched.append((ref, np.asarray(match_fn(query.name, ref)).reshape(-1, 2)))
        corr = correspondences_from_matches(query.name, matched, model)
        if len(corr) < conf.progressive_min_correspondences:
            continue
        est = _solve(corr, keypoints, weights, model, camera, conf, qseed, point_weights)
        num_pnp, solved_at = num_pnp + 1, len(matched)
        if est is not None and passes_early_stop(est, len(corr), conf):
            stop = "early"
            stop_reason = (
                f"{est.num_inliers} inliers ({est.num_inliers / len(corr):.2f} of {len(corr)}) after "
                f"{len(matched)} of {len(refs)} references"
            )
            break
    if stop == "fallback":
        if 0 < len(corr) and solved_at != len(matched):  # the last references added too few to solve before
            est = _solve(corr, keypoints, weights, model, camera, conf, qseed, point_weights)
            num_pnp += 1
        got = f"{est.num_inliers} inliers of {len(corr)}" if est is not None else f"no pose from {len(corr)}"
        stop_reason = (
            f"all {len(refs)} references matched; {got} (rule: >= {conf.early_stop_inliers} inliers, "
            f"ratio >= {conf.early_stop_inlier_ratio})"
        )
    result = _pending_result(
        query.name, retrieved, corr.num_matches, len(corr), 1, qseed, weights, [r for r, _ in matched], num_pnp
    )
    result.stop, result.stop_reason = stop, stop_reason
    best = (est, 0, corr, [r for r, _ in matched]) if est is not None else None
    return _finish(result, best, refs, retrieved, model, conf, t0)


def _localize_query(
    query: ImageRecord,
    retrieved: Sequence[str],
    model: ReferenceModel,
    features: str | Path | QueryFeatures,
    matches: str | Path | MatchFn | PairMatches,
    conf: LocalizationConfig,
    seed: int,
    point_weights: dict[int, float] | None = None,
) -> tuple[QueryResult, QueryInliers]:
    keypoints, weights = _prepare(query, model, features, conf, point_weights)
    match_fn = _to_match_fn(matches)
    if conf.progressive:
        return localize_query_progressive(
            query, retrieved, model, keypoints, match_fn, conf, seed, weights, point_weights
        )
    t0 = time.perf_counter()
    qseed = query_seed(seed, query.name)
    refs = [r for r in retrieved if r in model]
    camera = query.camera.to_pycolmap()
    clusters = covisibility_clusters(refs, model) if (conf.covisibility_clustering and refs) else [refs]
    best: tuple[PoseEstimate, int, Correspondences, list[str]] | None = None
    num_matches = num_corr = num_pnp = 0
    for c_idx, cluster in enumerate(clusters):
        corr = gather_correspondences(query.name, cluster, model, match_fn)
        num_matches += corr.num_matches
        num_corr += len(corr)
        est = _solve(corr, keypoints, weights, model, camera, conf, qseed, point_weights)
        num_pnp += int(len(corr) > 0)
        if est is not None and (best is None or est.num_inliers > best[0].num_inliers):
            best = (est, c_idx, corr, list(cluster))
    result = _pending_result(query.name, retrieved, num_matches, num_corr, len(clusters), qseed, weights, refs, num_pnp)
    return _finish(result, best, refs, retrieved, model, conf, t0)


def localize_query(
    query: ImageRecord,
    retrieved: Sequence[str],
    model: ReferenceModel,
    features: str | Path | QueryFeatures,
    matches: str | Path | MatchFn | PairMatches,
    conf: LocalizationConfig,
    seed: int,
    point_weights: dict[int, float] | None = None,
) -> QueryResult:
    """Localize one query against its retrieved reference images (all of them, or progressively
    with ``conf.progressive``); never raises for a query without matches or with a degenerate
    (e.g. planar) configuration — that is a fallback. ``matches``: a matches file or a :data:`MatchFn`."""
    return _localize_query(query, retrieved, model, features, matches, conf, seed, point_weights)[0]


def read_query_inputs(
    query: str, retrieved: Sequence[str], features: Path, matches: Path, want_weights: bool
) -> tuple[QueryFeatures, PairMatches]:
    """What a worker needs from the files to localize ``query``: its keypoints (and weights) and its
    matches to each retrieved reference that has any."""
    pair_matches: PairMatches = {}
    for ref in dict.fromkeys(retrieved):
        try:
            pair_matches[ref] = read_matches(matches, query, ref)[0]
        except KeyError:
            continue
    return _query_inputs(features, query, want_weights), pair_matches


#: the reference model for a worker: its folder (same filesystem) or its files' bytes (shipped)
ModelSource = str | dict[str, bytes]


def model_source(model: Path, shared_filesystem: bool) -> ModelSource:
    """The model folder's path, or for workers without the driver's filesystem its files' contents."""
    if shared_filesystem:
        return str(model)
    return {p.name: p.read_bytes() for p in sorted(model.iterdir()) if p.is_file()}


class LocalizeWorker:
    """Runs on a worker: ``[(query, retrieved, QueryFeatures, PairMatches)]`` in, ``[(QueryResult,
    QueryInliers)]`` out."""

    def __init__(self, model: ReferenceModel, conf: LocalizationConfig, seed: int, point_weights: dict[int, float]):
        self.model, self.conf, self.seed, self.point_weights = model, conf, seed, point_weights

    def __call__(
        self, payload: list[tuple[ImageRecord, list[str], QueryFeatures, PairMatches]]
    ) -> list[tuple[QueryResult, QueryInliers]]:
        return [
            _localize_query(q, retrieved, self.model, feats, matches, self.conf, self.seed, self.point_weights)
            for q, retrieved, feats, matches in payload
        ]


def make_localize_worker(
    source: ModelSource, conf: LocalizationConfig, seed: int, point_weights: dict[int, float]
) -> LocalizeWorker:
    """Worker setup: the reference model is opened once per worker (from its shipped files when
    the worker has no access to the driver's filesystem)."""
    if isinstance(source, dict):
        folder = Path(tempfile.mkdtemp(prefix="semloc-model-"))
        try:
            for name, data in source.items():
                (folder / name).write_bytes(data)
            model = ReferenceModel(folder)  # read into memory: the copy is not needed afterwards
        finally:
            shutil.rmtree(folder, ignore_errors=True)
        return LocalizeWorker(model, conf, seed, point_weights)
    return LocalizeWorker(ReferenceModel(source), conf, seed, point_weights)


class ProgressiveLocalizeWorker:
    """Runs on a worker: ``[(query, retrieved, QueryFeatures, matcher inputs)]`` in,
    ``[(QueryResult, QueryInliers, [MatchRecord])]`` out — progressive localization with the
    worker's own matcher, on the inputs the driver read."""

    def __init__(
        self,
        model: ReferenceModel,
        conf: LocalizationConfig,
        seed: int,
        point_weights: dict[int, float],
        matcher: WorkerMatcher,
    ):
        self.model, self.conf, self.seed, self.point_weights = model, conf, seed, point_weights
        self.matcher = matcher

    def __call__(
        self, payload: list[tuple[ImageRecord, list[str], QueryFeatures, Any]]
    ) -> list[tuple[QueryResult, QueryInliers, list[MatchRecord]]]:
        out = []
        for query, retrieved, feats, inputs in payload:
            fn = self.matcher.bind(inputs)
            res, inl = _localize_query(
                query, retrieved, self.model, feats, fn, self.conf, self.seed, self.point_weights
            )
            out.append((res, inl, self.matcher.take_records()))
        return out


def make_progressive_localize_worker(
    source: ModelSource,
    conf: LocalizationConfig,
    seed: int,
    point_weights: dict[int, float],
    matcher_setup: Callable[..., WorkerMatcher],
    matcher_args: tuple[Any, ...],
) -> ProgressiveLocalizeWorker:
    """Worker setup of distributed progressive localization: the model (as for
    :func:`make_localize_worker`) and the worker's own matcher, both built once per worker."""
    base = make_localize_worker(source, conf, seed, point_weights)
    return ProgressiveLocalizeWorker(base.model, conf, seed, point_weights, matcher_setup(*matcher_args))


def _localize_all(
    todo: Sequence[ImageRecord],
    retrieval: dict[str, list[str]],
    ref_model: ReferenceModel,
    model: Path,
    features: Path,
    matches: str | Path | None,
    source: str | Path | MatchFn,
    conf: LocalizationConfig,
    seed: int,
    point_weights: dict[int, float],
    executor: Executor,
) -> Iterator[tuple[QueryResult, QueryInliers]]:
    """Every query of ``todo`` localized, in order: through ``executor`` in work units of queries
    whose inputs the driver reads (from the matches file, or a :class:`DistributableMatchFn`'s
    inputs), or here with any other on-demand ``source``."""
    if _on_workers(source, conf) and executor.kind != "local":
        yield from _localize_progressive_on(
            executor, todo, retrieval, ref_model, model, features, source, conf, seed, point_weights
        )
        return
    if callable(source) or matches is None:
        for query in tqdm(todo, desc="localize", unit="query", disable=None):
            yield _localize_query(
                query, retrieval.get(query.name, []), ref_model, features, source, conf, seed, point_weights
            )
        return
    matches_path = Path(matches)

    def load_unit(unit: WorkUnit) -> list[tuple[ImageRecord, list[str], QueryFeatures, PairMatches]]:
        out = []
        for query in unit.items:
            retrieved = retrieval.get(query.name, [])
            feats, pair_matches = read_query_inputs(query.name, retrieved, features, matches_path, conf.weighted)
            out.append((query, retrieved, feats, pair_matches))
        return out

    task = Task(
        "localize",
        setup=make_localize_worker,
        setup_args=(model_source(model, executor.shared_filesystem), conf, seed, point_weights),
        load=load_unit,
        local_worker=LocalizeWorker(ref_model, conf, seed, point_weights),
    )
    units = make_units(list(todo), chunk_size(executor.conf, LOCALIZE_CHUNK), name=lambda q: q.name)
    for _, results in executor.map_units(task, units, desc="localize", unit="query"):
        yield from results


def _on_workers(source: object, conf: LocalizationConfig) -> TypeGuard[DistributableMatchFn]:
    """Whether an on-demand match function can localize on an executor's workers."""
    return conf.progressive and isinstance(source, DistributableMatchFn)


def _localize_progressive_on(
    executor: Executor,
    todo: Sequence[ImageRecord],
    retrieval: dict[str, list[str]],
    ref_model: ReferenceModel,
    model: Path,
    features: Path,
    source: DistributableMatchFn,
    conf: LocalizationConfig,
    seed: int,
    point_weights: dict[int, float],
) -> Iterator[tuple[QueryResult, QueryInliers]]:
    """Progressive localization on ``executor``'s workers: the driver reads each query's keypoints
    and the features of its retrieved references in the model, a worker matches in rank order and
    stops early as it would here, and the driver stores the pairs the worker matched."""

    def load_unit(unit: WorkUnit) -> list[tuple[ImageRecord, list[str], QueryFeatures, Any]]:
        out = []
        for query in unit.items:
            retrieved = retrieval.get(query.name, [])
            feats = _query_inputs(features, query.name, conf.weighted)
            out.append(
                (query, retrieved, feats, source.load_inputs(query.name, [r for r in retrieved if r in ref_model]))
            )
        return out

    matcher_setup, matcher_args = source.worker_setup()
    task = Task(
        "localize",
        setup=make_progressive_localize_worker,
        setup_args=(
            model_source(model, executor.shared_filesystem),
            conf,
            seed,
            point_weights,
            matcher_setup,
            matcher_args,
        ),
        load=load_unit,
    )
    units = make_units(list(todo), chunk_size(executor.conf, LOCALIZE_CHUNK), name=lambda q: q.name)
    for _, results in executor.map_units(task, units, desc="localize", unit="query"):
        for res, inl, records in results:
            source.record(records)
            yield res, inl


def read_log(path: str | Path) -> dict[str, QueryResult]:
    """Entries of a localization log; a truncated last line (killed run) is ignored."""
    path = Path(path)
    out: dict[str, QueryResult] = {}
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        try:
            entry = QueryResult(**json.loads(line))
        except (json.JSONDecodeError, TypeError):
            logger.warning("%s: ignoring an incomplete line", path)
            continue
        out[entry.name] = entry
    return out


def retrieved_by_query(pairs: str | Path) -> dict[str, list[str]]:
    """Query → reference names in pairs-file order (the retrieval rank)."""
    out: dict[str, list[str]] = defaultdict(list)
    for q, r in read_pairs(pairs):
        if r not in out[q]:
            out[q].append(r)
    return out


def localize(
    queries: Sequence[ImageRecord],
    model: str | Path,
    features: str | Path,
    matches: str | Path | None,
    pairs: str | Path,
    conf: LocalizationConfig,
    output: str | Path,
    seed: int = 0,
    match_fn: MatchFn | None = None,
    precision: str = "",
    executor: Executor | ExecutorConfig | None = None,
    point_weights: Mapping[int, float] | None = None,
) -> Path:
    """Localize every query; returns the poses file (``<output>/poses.txt``). Queries already in
    ``<output>/log.jsonl`` are not redone.

    ``point_weights``: 3D point id → weight in (0, 1] for weighted RANSAC (``conf.weighted``), e.g.
    from :func:`semloc.semantics.filtering.reference_point_weights`; points not in it weigh 1.

    ``matches``: the matches file of the query pairs; with ``match_fn`` (on-demand matching, e.g.
    for ``progressive``) it may be None. ``precision``: the matcher's precision for the log (read
    from the matches file's ``semloc_matches`` attribute when not given).

    The folder records what it was made from (``inputs.json``: config, seed, weights, a stamp of
    each input file, :mod:`semloc.io.identity`): a call with other inputs recomputes instead of
    resuming or reusing."""
    output = Path(output)
    poses_path = output / POSES_FILE
    if match_fn is None and matches is None:
        raise ValueError("localize: give a matches file or a match function")
    if not precision and matches is not None and Path(matches).exists():
        info = read_attrs(matches).get("semloc_matches")
        precision = str(info.get("precision", "")) if isinstance(info, dict) else ""
    point_weights = dict(point_weights or {}) if conf.weighted else {}
    identity = make_identity(
        {
            "localization": to_dict(conf),
            "seed": int(seed),
            "precision": precision,
            "matching": "on demand" if match_fn is not None else "matches file",
            "point_weights": sorted(point_weights.items()),
        },
        {"model": model, "features": features, "matches": matches if match_fn is None else None, "pairs": pairs},
    )
    made = (LOG_FILE, INLIERS_FILE, POSES_FILE, SUMMARY_FILE)
    if claim_folder(output, identity, made, "localization") and is_finished(output):
        logger.info("localization %s exists, skipping", output)
        return poses_path
    ref_model = ReferenceModel(model)
    retrieval = retrieved_by_query(pairs)
    source: str | Path | MatchFn = match_fn if match_fn is not None else matches  # type: ignore[assignment]
    log_path = output / LOG_FILE
    inliers_path = output / INLIERS_FILE
    done = read_log(log_path)
    names = {q.name for q in queries}
    todo = [q for q in sorted(queries, key=lambda q: q.name) if q.name not in done]
    if done:
        logger.info("%d of %d queries already localized", len(names & set(done)), len(names))
    t0 = time.perf_counter()
    for path in (log_path, inliers_path):
        if path.exists() and path.stat().st_size and not path.read_bytes().endswith(b"\n"):
            with open(path, "a") as fh:  # a killed run left half a line: end it, the readers skip it
                fh.write("\n")
    executor_, owned = as_executor(executor, output / "ray")
    distributed = match_fn is None or _on_workers(match_fn, conf)
    if not distributed and executor_.kind != "local":
        logger.info("on-demand matching runs in this process: localization is not distributed")
    try:
        with open(log_path, "a") as log, open(inliers_path, "a") as inl:
            for res, inliers in _localize_all(
                todo,
                retrieval,
                ref_model,
                Path(model),
                Path(features),
                matches,
                source,
                conf,
                seed,
                point_weights,
                executor_ if distributed else LocalExecutor(),
            ):
                res.precision = precision
                write_inliers(inl, inliers)  # before the log line: a logged query always has its inliers
                log.write(json.dumps(asdict(res)) + "\n")
                log.flush()
                done[res.name] = res
    finally:
        if owned:
            executor_.close()
    results = [done[n] for n in sorted(names)]
    write_submission(poses_path, {r.name: r.pose for r in results}, name_style="full")
    fallbacks = [r.name for r in results if r.fallback]
    summary = {
        "num_queries": len(results),
        "num_localized": len(results) - len(fallbacks),
        "num_fallbacks": len(fallbacks),
        "fallbacks": fallbacks,
        "mean_inliers": float(np.mean([r.num_inliers for r in results])) if results else 0.0,
        "seed": int(seed),
        "weighted": conf.weighted,
        # reference-side weight mode: 3D points down-weighted because they were seen on dynamic objects
        "num_weighted_points": sum(1 for w in point_weights.values() if w < 1.0),
        "covisibility_clustering": conf.covisibility_clustering,
        "progressive": conf.progressive,
        "num_early_stops": sum(1 for r in results if r.stop == "early"),
        "mean_matched": float(np.mean([len(r.matched) for r in results])) if results else 0.0,
        "precision": precision,
        "time_s": round(time.perf_counter() - t0, 3),
    }
    atomic_write_text(output / SUMMARY_FILE, json.dumps(summary, indent=2) + "\n")
    logger.info("localized %d/%d queries (%d fallbacks)", summary["num_localized"], len(results), len(fallbacks))
    return poses_path
