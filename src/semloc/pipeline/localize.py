"""The localization stage: every query of a dataset localized with :func:`semloc.localization.localize_query`,
logged, resumable and runnable on an executor's workers.

Output folder layout::

    <output>/log.jsonl      one JSON object per query (appended as queries finish; resumable)
    <output>/inliers.jsonl  the accepted pose's inlier correspondences per query (semloc.io.inliers)
    <output>/poses.txt      visuallocalization.net submission (``name qw qx qy qz tx ty tz``, world→camera)
    <output>/summary.json   counts, fallbacks, seed, timing

Matches come from a matches file or from a *match function* ``match_fn(query, reference) -> (K, 2)``
that matches on demand (``localization.progressive``); with ``localization.cascade`` the cheap
matcher's matches come the same way (``cascade=``, a second file or function). The algorithm itself — correspondences,
clusters, PnP, the early-stop rule — is :mod:`semloc.localization.core`; this module reads its
inputs, hands queries to workers and writes what comes back.
"""

from __future__ import annotations

import json
import logging
import shutil
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
from tqdm import tqdm

from semloc.config import to_dict
from semloc.datasets.base import ImageRecord
from semloc.io.atomic import atomic_write_text
from semloc.io.h5 import read_attrs, read_entry, read_matches
from semloc.io.identity import claim_folder, make_identity
from semloc.io.inliers import INLIERS_FILE, QueryInliers, write_inliers
from semloc.io.pairs import read_pairs
from semloc.io.poses import write_submission
from semloc.localization.config import LocalizationConfig, key_fields
from semloc.localization.core import LocalizedQuery, MatchFn, PairMatches, QueryResult, localize_query
from semloc.localization.model import ReferenceModel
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


#: a query's keypoints (and keypoint weights), read by the driver
QueryFeatures = tuple[np.ndarray, np.ndarray | None]


def is_finished(output: str | Path) -> bool:
    output = Path(output)
    return (output / POSES_FILE).exists() and (output / SUMMARY_FILE).exists()


def _query_inputs(features: Path, name: str, want_weights: bool) -> QueryFeatures:
    entry = read_entry(features, name)
    weights = entry.get("weights") if want_weights else None
    return entry["keypoints"].astype(np.float64), (None if weights is None else weights.astype(np.float64))


def localize_record(
    query: ImageRecord,
    retrieved: Sequence[str],
    model: ReferenceModel,
    features: QueryFeatures,
    matches: PairMatches | MatchFn,
    conf: LocalizationConfig,
    seed: int,
    point_weights: Mapping[int, float] | None = None,
    cascade: PairMatches | MatchFn | None = None,
) -> LocalizedQuery:
    """:func:`~semloc.localization.localize_query` for a dataset's query record and its read inputs
    (``cascade``: the cheap matcher's matches, with ``conf.cascade``)."""
    keypoints, weights = features
    return localize_query(
        keypoints,
        query.camera,
        matches,
        model,
        conf,
        name=query.name,
        retrieved=retrieved,
        seed=seed,
        weights=weights,
        point_weights=point_weights,
        camera_source=query.camera_source or "given",
        cascade=cascade,
    )


def read_pair_matches(query: str, retrieved: Sequence[str], matches: Path) -> PairMatches:
    """``query``'s matches to each retrieved reference that has any in the matches file."""
    pair_matches: dict[str, np.ndarray] = {}
    for ref in dict.fromkeys(retrieved):
        try:
            pair_matches[ref] = read_matches(matches, query, ref)[0]
        except KeyError:
            continue
    return pair_matches


def read_query_inputs(
    query: str, retrieved: Sequence[str], features: Path, matches: Path, want_weights: bool
) -> tuple[QueryFeatures, PairMatches]:
    """What a worker needs from the files to localize ``query``: its keypoints (and weights) and its
    matches to each retrieved reference that has any."""
    return _query_inputs(features, query, want_weights), read_pair_matches(query, retrieved, matches)


#: the reference model for a worker: its folder (same filesystem) or its files' bytes (shipped)
ModelSource = str | dict[str, bytes]


def model_source(model: Path, shared_filesystem: bool) -> ModelSource:
    """The model folder's path, or for workers without the driver's filesystem its files' contents."""
    if shared_filesystem:
        return str(model)
    return {p.name: p.read_bytes() for p in sorted(model.iterdir()) if p.is_file()}


#: one query's inputs from the matches files: record, retrieved, features, matches, cheap matches (cascade)
FileInputs = tuple[ImageRecord, list[str], QueryFeatures, PairMatches, PairMatches | None]


class LocalizeWorker:
    """Runs on a worker: ``[FileInputs]`` in, ``[(QueryResult, QueryInliers)]`` out."""

    def __init__(self, model: ReferenceModel, conf: LocalizationConfig, seed: int, point_weights: dict[int, float]):
        self.model, self.conf, self.seed, self.point_weights = model, conf, seed, point_weights

    def __call__(self, payload: list[FileInputs]) -> list[tuple[QueryResult, QueryInliers]]:
        return [
            localize_record(q, retrieved, self.model, feats, matches, self.conf, self.seed, self.point_weights, cheap)
            for q, retrieved, feats, matches, cheap in payload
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


#: what a worker of distributed progressive localization returns per query: the result, its inliers,
#: the pairs matched by the configured matcher and by the cheap one (cascade)
ProgressiveOutput = tuple[QueryResult, QueryInliers, list[MatchRecord], list[MatchRecord]]


class ProgressiveLocalizeWorker:
    """Runs on a worker: ``[(query, retrieved, QueryFeatures, matcher inputs, cheap matcher inputs)]``
    in, ``[ProgressiveOutput]`` out — progressive localization with the worker's own matcher (and
    cheap matcher, with ``localization.cascade``), on the inputs the driver read."""

    def __init__(
        self,
        model: ReferenceModel,
        conf: LocalizationConfig,
        seed: int,
        point_weights: dict[int, float],
        matcher: WorkerMatcher,
        cheap: WorkerMatcher | None = None,
    ):
        self.model, self.conf, self.seed, self.point_weights = model, conf, seed, point_weights
        self.matcher, self.cheap = matcher, cheap

    def __call__(
        self, payload: list[tuple[ImageRecord, list[str], QueryFeatures, Any, Any]]
    ) -> list[ProgressiveOutput]:
        out = []
        for query, retrieved, feats, inputs, cheap_inputs in payload:
            fn = self.matcher.bind(inputs)
            cheap_fn = self.cheap.bind(cheap_inputs) if self.cheap is not None else None
            res, inl = localize_record(
                query, retrieved, self.model, feats, fn, self.conf, self.seed, self.point_weights, cheap_fn
            )
            cheap_records = self.cheap.take_records() if self.cheap is not None else []
            out.append((res, inl, self.matcher.take_records(), cheap_records))
        return out


#: a worker matcher's setup: a picklable function and its arguments (``DistributableMatchFn.worker_setup``)
MatcherSetup = tuple[Callable[..., WorkerMatcher], tuple[Any, ...]]


def make_progressive_localize_worker(
    source: ModelSource,
    conf: LocalizationConfig,
    seed: int,
    point_weights: dict[int, float],
    matcher_setup: MatcherSetup,
    cheap_setup: MatcherSetup | None = None,
) -> ProgressiveLocalizeWorker:
    """Worker setup of distributed progressive localization: the model (as for
    :func:`make_localize_worker`) and the worker's own matcher (and cheap matcher), built once per worker."""
    base = make_localize_worker(source, conf, seed, point_weights)
    cheap = cheap_setup[0](*cheap_setup[1]) if cheap_setup is not None else None
    return ProgressiveLocalizeWorker(base.model, conf, seed, point_weights, matcher_setup[0](*matcher_setup[1]), cheap)


def _localize_all(
    run: _Run, todo: Sequence[ImageRecord], executor: Executor
) -> Iterator[tuple[QueryResult, QueryInliers]]:
    """Every query of ``todo`` localized, in order: through ``executor`` in work units of queries
    whose inputs the driver reads (from the matches file, or a :class:`DistributableMatchFn`'s
    inputs), or here with any other on-demand ``source``."""
    source, conf = run.source, run.conf
    if _on_workers(run) and executor.kind != "local":
        yield from _localize_progressive_on(run, todo, executor)
        return
    if callable(source):
        for query in tqdm(todo, desc="localize", unit="query", disable=None):
            feats = _query_inputs(run.features, query.name, conf.weighted)
            cheap = run.cascade if callable(run.cascade) else None
            yield localize_record(
                query, run.retrieved(query), run.ref_model, feats, source, conf, run.seed, run.point_weights, cheap
            )
        return
    matches_path = Path(source)
    cascade_path = None if run.cascade is None or callable(run.cascade) else Path(run.cascade)

    def load_unit(unit: WorkUnit) -> list[FileInputs]:
        out = []
        for query in unit.items:
            retrieved = run.retrieved(query)
            feats, pair_matches = read_query_inputs(query.name, retrieved, run.features, matches_path, conf.weighted)
            cheap = read_pair_matches(query.name, retrieved, cascade_path) if cascade_path is not None else None
            out.append((query, retrieved, feats, pair_matches, cheap))
        return out

    task = Task(
        "localize",
        setup=make_localize_worker,
        setup_args=(model_source(run.model, executor.shared_filesystem), conf, run.seed, run.point_weights),
        load=load_unit,
        local_worker=LocalizeWorker(run.ref_model, conf, run.seed, run.point_weights),
    )
    units = make_units(list(todo), chunk_size(executor.conf, LOCALIZE_CHUNK), name=lambda q: q.name)
    for _, results in executor.map_units(task, units, desc="localize", unit="query"):
        yield from results


def _on_workers(run: _Run) -> bool:
    """Whether an on-demand match function (and the cascade's, if any) can localize on an executor's workers."""
    distributable = isinstance(run.source, DistributableMatchFn)
    cheap_ok = run.cascade is None or isinstance(run.cascade, DistributableMatchFn)
    return run.conf.progressive and distributable and cheap_ok


def _localize_progressive_on(
    run: _Run, todo: Sequence[ImageRecord], executor: Executor
) -> Iterator[tuple[QueryResult, QueryInliers]]:
    """Progressive localization on ``executor``'s workers: the driver reads each query's keypoints
    and the features of its retrieved references in the model, a worker matches in rank order and
    stops early as it would here, and the driver stores the pairs the worker matched."""
    source = run.source
    cheap = run.cascade
    assert isinstance(source, DistributableMatchFn)
    assert cheap is None or isinstance(cheap, DistributableMatchFn)

    def load_unit(unit: WorkUnit) -> list[tuple[ImageRecord, list[str], QueryFeatures, Any, Any]]:
        out = []
        for query in unit.items:
            retrieved = run.retrieved(query)
            feats = _query_inputs(run.features, query.name, run.conf.weighted)
            in_model = [r for r in retrieved if r in run.ref_model]
            cheap_inputs = cheap.load_inputs(query.name, in_model) if cheap is not None else None
            out.append((query, retrieved, feats, source.load_inputs(query.name, in_model), cheap_inputs))
        return out

    model = model_source(run.model, executor.shared_filesystem)
    setups = (source.worker_setup(), cheap.worker_setup() if cheap is not None else None)
    task = Task(
        "localize",
        setup=make_progressive_localize_worker,
        setup_args=(model, run.conf, run.seed, run.point_weights, *setups),
        load=load_unit,
    )
    units = make_units(list(todo), chunk_size(executor.conf, LOCALIZE_CHUNK), name=lambda q: q.name)
    for _, results in executor.map_units(task, units, desc="localize", unit="query"):
        for res, inl, records, cheap_records in results:
            source.record(records)
            if cheap is not None:
                cheap.record(cheap_records)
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


def _identity(
    conf: LocalizationConfig,
    seed: int,
    precision: str,
    matchers: tuple[str, str],
    point_weights: dict[int, float],
    files: dict[str, str | Path | None],
) -> dict[str, Any]:
    """What a localization folder is made from (config, seed, weights, how the matches and the
    cascade's come: "on demand" | "matches file" | "", a stamp of each input file)."""
    return make_identity(
        {
            "localization": key_fields(to_dict(conf)),
            "seed": int(seed),
            "precision": precision,
            "matching": matchers[0],
            **({"cascade_matching": matchers[1]} if matchers[1] else {}),
            "point_weights": sorted(point_weights.items()),
        },
        files,
    )


def _end_partial_lines(*paths: Path) -> None:
    """A killed run left half a line at the end of a log: end it (the readers skip it)."""
    for path in paths:
        if path.exists() and path.stat().st_size and not path.read_bytes().endswith(b"\n"):
            with open(path, "a") as fh:
                fh.write("\n")


def _summary(
    results: list[QueryResult], conf: LocalizationConfig, seed: int, precision: str, point_weights, seconds
) -> dict:
    fallbacks = [r.name for r in results if r.fallback]
    return {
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
        **_cascade_summary(results, conf),
        "precision": precision,
        "time_s": round(seconds, 3),
    }


def _cascade_summary(results: list[QueryResult], conf: LocalizationConfig) -> dict[str, Any]:
    """The cascade's counts: queries whose cheap pose was accepted, pairs matched by each matcher."""
    if not conf.cascade:
        return {}
    accepted = [r for r in results if r.cascade == "accepted"]
    return {
        "cascade": conf.cascade,
        "num_cascade_accepted": len(accepted),
        "num_cascade_pairs": sum(len(r.cascade_matched) for r in results),
        # pairs the configured matcher matched (an accepted query needed none)
        "num_matcher_pairs": sum(len(r.matched) for r in results if r.cascade != "accepted"),
        # localization.rerank: pairs the cheap matcher matched to re-rank (each once; the cascade's pass reuses them)
        "num_rerank_pairs": sum(len(r.reranked) for r in results),
    }


def _matcher_info(matches: str | Path | MatchFn | None, key: str) -> str:
    """``key`` of the matcher info (``semloc_matches``) of a matches file or an on-demand matcher
    (its ``info()``), or ''."""
    if matches is None:
        return ""
    if callable(matches):
        info_fn = getattr(matches, "info", None)
        info = info_fn() if callable(info_fn) else None
    elif Path(matches).exists():
        info = read_attrs(matches).get("semloc_matches")
    else:
        info = None
    return str(info.get(key, "")) if isinstance(info, dict) else ""


def _matches_precision(matches: str | Path | None) -> str:
    """The matcher's precision recorded in a matches file (``semloc_matches``), or ''."""
    return _matcher_info(matches, "precision")


def _how(source: str | Path | MatchFn | None) -> str:
    return "" if source is None else "on demand" if callable(source) else "matches file"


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
    cascade: str | Path | MatchFn | None = None,
) -> Path:
    """Localize every query; returns the poses file (``<output>/poses.txt``). Queries already in
    ``<output>/log.jsonl`` are not redone.

    ``cascade``: with ``conf.cascade``, the cheap matcher's matches of the query pairs — a matches
    file when the configured matcher's are one, an on-demand match function (e.g. an
    :class:`~semloc.matching.on_demand.OnDemandMatcher`) when ``match_fn`` is one.

    ``point_weights``: 3D point id → weight in (0, 1] for weighted RANSAC (``conf.weighted``), e.g.
    from :func:`semloc.semantics.filtering.reference_point_weights`; points not in it weigh 1.

    ``matches``: the matches file of the query pairs; with ``match_fn`` (on-demand matching, e.g.
    for ``progressive``) it may be None. ``precision``: the matcher's precision for the log (read
    from the matches file's ``semloc_matches`` attribute when not given).

    The folder records what it was made from (``inputs.json``: config, seed, weights, a stamp of
    each input file, :mod:`semloc.io.identity`): a call with other inputs recomputes instead of
    resuming or reusing."""
    output = Path(output)
    if match_fn is None and matches is None:
        raise ValueError("localize: give a matches file or a match function")
    if bool(conf.cascade) != (cascade is not None) or (
        cascade is not None and callable(cascade) != (match_fn is not None)
    ):
        raise ValueError(
            f"localize: localization.cascade={conf.cascade!r} needs the cheap matcher's matches given the way "
            "the configured matcher's are (cascade=: a matches file, or a match function with match_fn), and only then"
        )
    precision = precision or _matches_precision(matches)
    point_weights = dict(point_weights or {}) if conf.weighted else {}
    files = {"model": model, "features": features, "matches": matches if match_fn is None else None, "pairs": pairs}
    if cascade is not None and not callable(cascade):
        files["cascade_matches"] = cascade
    source: str | Path | MatchFn = match_fn if match_fn is not None else matches  # type: ignore[assignment]
    identity = _identity(conf, seed, precision, (_how(source), _how(cascade)), point_weights, files)
    if claim_folder(output, identity, (LOG_FILE, INLIERS_FILE, POSES_FILE, SUMMARY_FILE), "localization"):
        if is_finished(output):
            logger.info("localization %s exists, skipping", output)
            return output / POSES_FILE
    ref_model = ReferenceModel(model)
    if conf.weighted and not point_weights and queries:
        if _query_inputs(Path(features), queries[0].name, True)[1] is None:
            logger.warning("%s: no 'weights' in the features file; weighted RANSAC uses uniform weights", features)
    done = read_log(output / LOG_FILE)
    names = {q.name for q in queries}
    todo = [q for q in sorted(queries, key=lambda q: q.name) if q.name not in done]
    if done:
        logger.info("%d of %d queries already localized", len(names & set(done)), len(names))
    t0 = time.perf_counter()
    run = _Run(
        retrieved_by_query(pairs), ref_model, Path(model), Path(features), source, conf, seed, point_weights, cascade
    )
    for res in _run_and_log(run, todo, precision, executor, output):
        done[res.name] = res
    results = [done[n] for n in sorted(names)]
    write_submission(output / POSES_FILE, {r.name: r.pose for r in results}, name_style="full")
    summary = _summary(results, conf, seed, precision, point_weights, time.perf_counter() - t0)
    atomic_write_text(output / SUMMARY_FILE, json.dumps(summary, indent=2) + "\n")
    logger.info(
        "localized %d/%d queries (%d fallbacks)", summary["num_localized"], len(results), summary["num_fallbacks"]
    )
    return output / POSES_FILE


@dataclass
class _Run:
    """What every query of a localization run reads and is localized with."""

    retrieval: dict[str, list[str]]
    ref_model: ReferenceModel
    model: Path
    features: Path
    source: str | Path | MatchFn  # the matches file, or an on-demand match function
    conf: LocalizationConfig
    seed: int
    point_weights: dict[int, float]
    cascade: str | Path | MatchFn | None = None  # the cheap matcher's matches file or match function

    def retrieved(self, query: ImageRecord) -> list[str]:
        return self.retrieval.get(query.name, [])


def _run_and_log(
    run: _Run, todo: Sequence[ImageRecord], precision: str, executor: Executor | ExecutorConfig | None, output: Path
) -> Iterator[QueryResult]:
    """Localize ``todo`` (on the executor when the inputs allow it) and append each result to the
    log and its inliers to ``inliers.jsonl`` as it finishes."""
    log_path, inliers_path = output / LOG_FILE, output / INLIERS_FILE
    _end_partial_lines(log_path, inliers_path)
    executor_, owned = as_executor(executor, output / "ray")
    # a matches file, or an on-demand matcher whose workers build their own: both run on the executor
    distributed = not callable(run.source) or _on_workers(run)
    names = (_matcher_info(run.source, "matcher"), _matcher_info(run.cascade, "matcher"))
    cheap_precision = _matcher_info(run.cascade, "precision") or precision
    if not distributed and executor_.kind != "local":
        logger.info("on-demand matching runs in this process: localization is not distributed")
    try:
        with open(log_path, "a") as log, open(inliers_path, "a") as inl:
            results = _localize_all(run, todo, executor_ if distributed else LocalExecutor())
            for res, inliers in results:
                accepted = res.cascade == "accepted"  # the cheap matcher's matches gave the pose
                res.precision = cheap_precision if accepted else precision
                res.matcher = names[1] if accepted else names[0]
                write_inliers(inl, inliers)  # before the log line: a logged query always has its inliers
                log.write(json.dumps(asdict(res)) + "\n")
                log.flush()
                yield res
    finally:
        if owned:
            executor_.close()
