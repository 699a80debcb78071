"""The pipeline as one declarative table of stages, and the one cache policy that goes with it.

Each row of :data:`STAGES` (a :class:`StageSpec`) says: the stage's name, the function that computes
it into a folder, the config it reads (the resolved config of the one plug-in in use), the upstream
outputs it takes, the parts of the dataset it reads, what it writes, and a version number. Planning
(:func:`plan_stages`), cache keys, wiring (:func:`semloc.pipeline.run.run_pipeline`), ``semloc run
--help`` and the studies all derive from the table; a study is the table with a row inserted or
replaced (:func:`replace_stage`, :func:`insert_stage`), so it shares the cache.

On disk::

    <output_dir>/<stage>/<hash>/...          outputs of one stage
    <output_dir>/<stage>/<hash>/stage.json   written when the stage finished: its key, outputs, time

The key of a stage (its ``<hash>``) is the hash of: the stage's resolved config, its upstream stages'
keys, the stage version, the semloc version, and the fingerprint of the dataset parts it reads
(:class:`DatasetFingerprint`: cameras, poses and names of references and queries, image and label
file sizes + modification times). A benchmark regenerated into the same folder, an edited pose or a
fixed bug (a bumped stage version) therefore gets new folders: nothing stale is ever reused. A stage
whose marker exists is skipped; inside a stage, the stores resume half-done work only when it was
made by the same producer (see :class:`semloc.io.h5.H5Store`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from semloc import __version__
from semloc.config import config_hash, from_dict, to_dict
from semloc.datasets.base import ImageRecord, LocalizationDataset
from semloc.errors import SemlocError
from semloc.features.base import extractor_key
from semloc.features.extract import extract
from semloc.features.normalize import NormalizeImages
from semloc.io.atomic import atomic_write_text
from semloc.io.h5 import H5Store, StoreError, check_store, read_attrs, read_entry
from semloc.io.identity import file_stamp as stamp_of
from semloc.io.inliers import INLIERS_FILE
from semloc.io.locks import folder_lock
from semloc.localization.config import LocalizationConfig, key_fields
from semloc.localization.model import ReferenceModel
from semloc.matching.base import MATCHERS, matcher_key
from semloc.matching.guided import pose_geometry
from semloc.matching.match import match
from semloc.matching.on_demand import OnDemandMatcher
from semloc.pairs import make_pairs, pairs_exhaustive, query_pairs_from_poses
from semloc.pipeline.config import PipelineConfig, cascade_matcher_config
from semloc.pipeline.localize import localize
from semloc.reconstruction import build_model
from semloc.retrieval import RetrievalConfig, retrieve
from semloc.runtime.executor import Executor
from semloc.semantics.filtering import filter_features, reference_point_weights
from semloc.semantics.image_masking import MaskImages
from semloc.semantics.masks import write_masks
from semloc.semantics.providers import build_segmenter

logger = logging.getLogger(__name__)

MARKER = "stage.json"
#: the pairs the cheap matcher of ``localization.cascade`` matched, in the localization folder
CASCADE_MATCHES = "cascade-matches.h5"
#: beside a finished features stage's file: the image file (path, size, mtime) each entry was made from
SOURCES = "sources.json"
#: SfM (no poses) matches every reference pair up to this many photos, beyond it retrieved neighbours
SFM_EXHAUSTIVE_MAX = 60


class StageTableError(SemlocError, ValueError):
    """A stage table that cannot be planned (an input from a stage that does not run before it)."""


# -- the dataset fingerprint --------------------------------------------------------------------------


def _sha(obj: Any) -> str:
    return hashlib.sha1(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _camera(rec: ImageRecord) -> list[Any]:
    cam = rec.camera
    return [cam.model, cam.width, cam.height, [float(v) for v in cam.params]]


def _pose(rec: ImageRecord) -> list[float] | None:
    if rec.pose is None:
        return None
    return [round(float(v), 12) for v in (*np.asarray(rec.pose.R).ravel(), *np.asarray(rec.pose.t).ravel())]


def file_stamp(path: str | Path | None) -> list[Any] | None:
    """``[path, size, mtime_ns]`` of a file named in a config (None when unset or missing)."""
    stamp = stamp_of(path)
    return None if stamp is None else [str(path), *stamp]


class DatasetFingerprint:
    """Content identity of the parts of a dataset a stage reads, each computed once per run.

    Parts: ``references`` (names, cameras, poses), ``queries`` (names, cameras), ``query_poses``
    (ground-truth query poses: only the oracle pairs read them), ``images`` (size and mtime of every
    reference and query image), ``labels`` (the same for label maps), ``meta`` (the reader's own
    identity, e.g. the benchmark's seed).
    """

    PARTS = ("references", "queries", "query_poses", "images", "labels", "meta")

    def __init__(self, dataset: LocalizationDataset):
        self.dataset = dataset
        self._cache: dict[str, str] = {}

    def part(self, name: str) -> str:
        if name not in self.PARTS:
            raise StageTableError(f"unknown dataset part {name!r}; parts: {', '.join(self.PARTS)}")
        if name not in self._cache:
            self._cache[name] = _sha(self._compute(name))
        return self._cache[name]

    def parts(self, names: Sequence[str]) -> dict[str, str]:
        return {n: self.part(n) for n in sorted(set(names))}

    def _compute(self, name: str) -> Any:
        ds = self.dataset
        if name == "references":
            return [[r.name, _camera(r), _pose(r)] for r in sorted(ds.references, key=lambda r: r.name)]
        if name == "queries":
            return [[q.name, _camera(q)] for q in sorted(ds.queries, key=lambda q: q.name)]
        if name == "query_poses":
            return [[q.name, _pose(q)] for q in sorted(ds.queries, key=lambda q: q.name)]
        if name == "images":
            names = sorted({r.name for r in ds.references + ds.queries})
            return [[n, *(stamp_of(Path(ds.image_dir) / n) or [])] for n in names]
        if name == "labels":
            if ds.label_dir is None:
                return None
            names = sorted({r.name for r in ds.references + ds.queries})
            return [[n, *(stamp_of(Path(ds.label_dir) / Path(n).with_suffix(".png")) or [])] for n in names]
        return {k: v for k, v in sorted(ds.meta.items()) if isinstance(v, (str, int, float, bool, type(None)))}


# -- the table ------------------------------------------------------------------------------------------


@dataclass
class StageRun:
    """What a stage function gets: the dataset, the whole config, its folder and its inputs' paths."""

    spec: StageSpec
    dataset: LocalizationDataset
    conf: PipelineConfig
    dir: Path
    inputs: dict[str, Path]
    #: where the stage's work units run (local or Ray); never part of a key
    executor: Executor | None = None
    #: the stage's cache key (:func:`stage_key`), for stage functions that reuse finished siblings' work
    key: dict[str, Any] = field(default_factory=dict)

    def input(self, name: str) -> Path:
        return self.inputs[name]


def _nothing(conf: PipelineConfig) -> dict[str, str]:
    return {}


def _always(conf: PipelineConfig) -> bool:
    return True


@dataclass(frozen=True)
class StageSpec:
    """One row of the stage table.

    ``config(conf)`` is the part of the pipeline config the stage's result depends on (resolved: only
    the plug-in in use); ``inputs(conf)`` maps the function's argument names to ``"stage.output"`` of
    upstream stages; ``dataset`` names the :class:`DatasetFingerprint` parts it reads; ``version`` is
    bumped whenever the stage's code changes what it computes.
    """

    name: str
    fn: Callable[[StageRun], dict[str, Path]]
    config: Callable[[PipelineConfig], Any]
    outputs: tuple[str, ...]
    inputs: Callable[[PipelineConfig], dict[str, str]] = _nothing
    dataset: tuple[str, ...] | Callable[[PipelineConfig], tuple[str, ...]] = ()
    version: int = 1
    applies: Callable[[PipelineConfig], bool] = _always
    help: str = ""


@dataclass
class Stage:
    """A planned stage: its spec, key, folder and (once run) outputs."""

    name: str
    key: dict[str, Any]
    root: Path
    outputs: dict[str, Path] = field(default_factory=dict)
    seconds: float = 0.0
    skipped: bool = False
    spec: StageSpec | None = None
    inputs: dict[str, str] = field(default_factory=dict)

    @property
    def hash(self) -> str:
        return config_hash(self.key)

    @property
    def dir(self) -> Path:
        return self.root / self.name / self.hash

    def finished(self) -> bool:
        return (self.dir / MARKER).exists()


def stage_key(
    spec: StageSpec, conf: PipelineConfig, upstream: dict[str, str], fingerprint: DatasetFingerprint
) -> dict[str, Any]:
    """The cache identity of a stage: config, upstream keys, stage + semloc version, dataset parts."""
    return {
        "stage": spec.name,
        "version": spec.version,
        "semloc": __version__,
        "config": to_dict(spec.config(conf)),
        "inputs": upstream,
        "dataset": fingerprint.parts(spec.dataset(conf) if callable(spec.dataset) else spec.dataset),
    }


def plan_stages(
    conf: PipelineConfig,
    dataset: LocalizationDataset,
    output_dir: str | Path,
    table: Sequence[StageSpec] | None = None,
    fingerprint: DatasetFingerprint | None = None,
) -> dict[str, Stage]:
    """The stages of ``table`` (default :data:`STAGES`) that apply to ``conf``, in order, with keys."""
    root = Path(output_dir)
    fingerprint = fingerprint or DatasetFingerprint(dataset)
    stages: dict[str, Stage] = {}
    for spec in STAGES if table is None else table:
        if not spec.applies(conf):
            continue
        wiring = spec.inputs(conf)
        upstream: dict[str, str] = {}
        for arg, ref in sorted(wiring.items()):
            stage_name, _, output = ref.partition(".")
            if stage_name not in stages:
                raise StageTableError(
                    f"stage {spec.name}: input {arg} = {ref}, but stage {stage_name} does not run before it"
                )
            up = stages[stage_name]
            if up.spec is not None and output not in up.spec.outputs:
                raise StageTableError(
                    f"stage {spec.name}: input {arg} = {ref}, but {stage_name} has no output {output!r}"
                )
            upstream[arg] = f"{up.hash}.{output}"
        stages[spec.name] = Stage(
            spec.name, stage_key(spec, conf, upstream, fingerprint), root, spec=spec, inputs=wiring
        )
    return stages


def run_stage(stage: Stage, fn: Callable[[Path], dict[str, Path]]) -> dict[str, Path]:
    """Run ``fn(stage_dir) -> {output name: path}`` unless the stage finished before; record it.

    A finished stage's output files are checked before they are reused (:func:`_reusable`): a
    corrupt one is moved aside and the stage recomputes, or, with ``set_corrupt_policy("stop")``,
    the run stops with one line. The stage holds its folder's lock while it runs."""
    marker = stage.dir / MARKER
    if marker.exists():
        info = json.loads(marker.read_text())
        if _reusable(stage, info):
            stage.outputs = {k: stage.dir / v for k, v in info["outputs"].items()}
            stage.seconds, stage.skipped = float(info.get("seconds", 0.0)), True
            logger.info("stage %-17s %s: finished before, skipped", stage.name, stage.hash)
            return stage.outputs
    _note_previous_keys(stage)
    logger.info("stage %-17s %s: running", stage.name, stage.hash)
    stage.dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with folder_lock(stage.dir, f"stage {stage.name}"):
        outputs = fn(stage.dir)
    stage.seconds = time.perf_counter() - t0
    stage.outputs = {k: Path(v) for k, v in outputs.items()}
    info = {
        "stage": stage.name,
        "hash": stage.hash,
        "key": stage.key,
        "outputs": {k: str(Path(v).relative_to(stage.dir)) for k, v in stage.outputs.items()},
        "files": _fingerprints(stage.outputs),
        "seconds": round(stage.seconds, 3),
        "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    atomic_write_text(marker, json.dumps(info, indent=2, default=str) + "\n")
    logger.info("stage %-17s %s: done in %.1f s", stage.name, stage.hash, stage.seconds)
    return stage.outputs


def _note_previous_keys(stage: Stage) -> None:
    """Say so when a stage runs although finished folders of it exist that were keyed by the previous
    plug-in key rule (a separate ``weights`` stamp beside the extractor / matcher key): their results
    are not reused, the stage is computed again into a new folder."""
    old = []
    for marker in sorted((stage.root / stage.name).glob(f"*/{MARKER}")):
        try:
            config = json.loads(marker.read_text()).get("key", {}).get("config")
        except (OSError, json.JSONDecodeError, UnicodeDecodeError):
            continue
        if isinstance(config, dict) and "weights" in config and ("features" in config or "matching" in config):
            old.append(marker.parent.name)
    if old:
        logger.warning(
            "stage %s: %d finished folder(s) under %s (first: %s) were keyed by the plug-in key of semloc "
            "before its one identity rule (max_pixels and a separate weights stamp); not reused, computing "
            "again (delete them to free space)",
            stage.name,
            len(old),
            stage.root / stage.name,
            old[0],
        )


# -- what each stage reads from the config ------------------------------------------------------------


def effective_localization(conf: PipelineConfig) -> dict[str, Any]:
    """Localization config as run: weighted RANSAC is switched on when semantic filtering is in
    weight mode (query keypoint weights and reference 3D-point weights; otherwise unused)."""
    loc = to_dict(conf.localization)
    filt = conf.semantics.filter
    if filt.mode == "weight" and filt.side != "none":
        loc["weighted"] = True
    return loc


def filtered_sides(conf: PipelineConfig) -> tuple[bool, bool]:
    """``(reference, query)``: whether that side is matched with the filter's features. Only drop
    mode changes keypoints; weight mode keeps every keypoint and descriptor, so matching and mapping
    are those of the unfiltered features and only localization reads the filter's file."""
    filt = conf.semantics.filter
    drop = filt.side != "none" and filt.mode == "drop"
    return drop and filt.side in ("reference", "both"), drop and filt.side in ("query", "both")


def _ref_features(conf: PipelineConfig) -> str:
    return "filter.features" if filtered_sides(conf)[0] else "features.features"


def _query_features(conf: PipelineConfig) -> str:
    return "filter.features" if filtered_sides(conf)[1] else "features.features"


def _loc_features(conf: PipelineConfig) -> str:
    return "filter.features" if conf.semantics.filter.side != "none" else "features.features"


def _masking(conf: PipelineConfig) -> bool:
    return bool(conf.semantics.mask_groups) and conf.semantics.enabled


def _features_config(conf: PipelineConfig) -> dict[str, Any]:
    sem = conf.semantics
    masking = {"groups": list(sem.mask_groups), "side": sem.mask_side} if _masking(conf) else None
    # the extractor's one key (used config + weights stamp + precision): the features file's producer too
    key: dict[str, Any] = {"features": extractor_key(conf.features), "masking": masking}
    if conf.normalize.enabled:  # off: the key features stages had before normalization existed
        key["normalize"] = to_dict(conf.normalize)
    return key


def _matching_config(conf: PipelineConfig) -> dict[str, Any]:
    # the matcher's one key (used config + weights stamp + precision): the matches file's producer too
    return {"matching": matcher_key(conf.matching)}


def _sfm(conf: PipelineConfig) -> bool:
    return conf.mapping.method == "sfm"


def pairs_key(conf: PipelineConfig) -> dict[str, Any]:
    """The reference-pairs config as the stage key and the run's identity hold it."""
    key = to_dict(conf.reference_pairs)
    if not key["cross_route"]:  # off: the key reference pairs had before cross-route pairs existed
        del key["cross_route"]
    return key


def _reference_pairs_config(conf: PipelineConfig) -> dict[str, Any]:
    if not _sfm(conf):  # the pairs follow from the known poses
        return pairs_key(conf)
    # no poses: every pair up to SFM_EXHAUSTIVE_MAX photos, beyond it each photo's retrieved neighbours
    return {
        "reference_pairs": pairs_key(conf),
        "method": "sfm",
        "exhaustive_max": SFM_EXHAUSTIVE_MAX,
        "retrieval": to_dict(conf.retrieval),
        "checkpoint": file_stamp(conf.retrieval.checkpoint),
    }


def _query_pairs_config(conf: PipelineConfig) -> dict[str, Any]:
    qp = conf.query_pairs
    if qp.method == "retrieval":
        return {
            "method": "retrieval",
            "retrieval": to_dict(conf.retrieval),
            "checkpoint": file_stamp(conf.retrieval.checkpoint),
        }
    if qp.method == "poses":
        return {"method": "poses", "oracle": to_dict(qp), "num": conf.retrieval.num_loc}
    return {"method": "exhaustive"}


def _query_pairs_dataset(conf: PipelineConfig) -> tuple[str, ...]:
    if conf.query_pairs.method == "poses":  # the oracle reads the query ground truth
        return ("references", "queries", "query_poses")
    return ("references", "queries")


# -- stage functions: each computes into run.dir and returns {output name: path} -----------------------


def _all_names(dataset: LocalizationDataset) -> list[str]:
    return sorted({r.name for r in dataset.references + dataset.queries})


def _side_names(dataset: LocalizationDataset, side: str) -> list[str]:
    refs, queries = [r.name for r in dataset.references], [q.name for q in dataset.queries]
    return {"query": queries, "reference": refs, "both": refs + queries, "none": []}[side]


def _segmentation(run: StageRun) -> dict[str, Path]:
    sem, ds = run.conf.semantics, run.dataset
    segmenter = build_segmenter(sem.segmentation, ds.label_dir)
    return {"masks": write_masks(ds.image_dir, segmenter, run.dir / "masks.h5", _all_names(ds), sem.all_groups())}


def _image_sources(dataset: LocalizationDataset, names: Sequence[str]) -> dict[str, list[Any]]:
    """``{name: [resolved path, size, mtime_ns]}``: which file each image's features are made from."""
    root = Path(dataset.image_dir)
    return {n: [str((root / n).resolve()), *(stamp_of(root / n) or [])] for n in names}


def _finished_siblings(run: StageRun) -> list[tuple[Path, dict[str, Any]]]:
    """Finished folders of this stage whose key differs from this one's in the dataset part only (same
    config, inputs, stage and semloc version): their per-image work is this stage's for the same file."""
    same = {k: v for k, v in json.loads(json.dumps(run.key, default=str)).items() if k != "dataset"}
    found = []
    for marker in sorted(run.dir.parent.glob(f"*/{MARKER}")):
        if marker.parent == run.dir or not (marker.parent / SOURCES).exists():
            continue
        try:
            info = json.loads(marker.read_text())
            sources = json.loads((marker.parent / SOURCES).read_text())
        except (OSError, json.JSONDecodeError, UnicodeDecodeError):
            continue
        key = {k: v for k, v in info.get("key", {}).items() if k != "dataset"}
        if same and key == same and "features" in info.get("outputs", {}):
            found.append((marker.parent / info["outputs"]["features"], sources))
    return found


def _seed_features(run: StageRun, names: Sequence[str], output: Path) -> None:
    """Copy into a new features file the entries that finished siblings (:func:`_finished_siblings`)
    made from the very same image files, so runs over subsets of one folder extract each photo once; a
    photo whose file changed since (size or mtime) is extracted again, with a warning."""
    if output.exists() or not run.key:
        return
    want, todo = _image_sources(run.dataset, names), set(names)
    changed: set[str] = set()
    for path, sources in _finished_siblings(run):
        take = sorted(n for n in todo if sources.get(n) == want[n])
        changed |= {n for n in todo if n in sources and sources[n][0] == want[n][0] and sources[n] != want[n]}
        if not take:
            continue
        with H5Store(output, attrs=read_attrs(path)) as store:
            for name in take:
                store.put(name, read_entry(path, name))
        todo -= set(take)
        logger.info("%s: %d image(s) reused from finished stage %s", output.name, len(take), path.parent.name)
    changed &= todo
    if changed:
        logger.warning(
            "%s: %d photo(s) changed since their features were cached (first: %s); extracting them again",
            run.dir,
            len(changed),
            min(changed),
        )


def _features(run: StageRun) -> dict[str, Path]:
    sem, ds = run.conf.semantics, run.dataset
    names, output = _all_names(ds), run.dir / "features.h5"
    _seed_features(run, names, output)
    transform: Any = None
    if "masks" in run.inputs:
        transform = MaskImages(run.input("masks"), sem.mask_groups, _side_names(ds, sem.mask_side))
    norm = run.conf.normalize
    if norm.enabled:  # normalized first, then masked
        transform = NormalizeImages(norm, _side_names(ds, norm.side), then=transform)
    try:
        path = extract(
            ds.image_dir, run.conf.features, output, names=names, image_transform=transform, executor=run.executor
        )
    finally:
        if transform is not None:
            transform.close()
    atomic_write_text(run.dir / SOURCES, json.dumps(_image_sources(ds, names), indent=0, sort_keys=True) + "\n")
    return {"features": path}


def _filter(run: StageRun) -> dict[str, Path]:
    filt = run.conf.semantics.filter
    names = _side_names(run.dataset, filt.side)
    return {
        "features": filter_features(run.input("features"), run.input("masks"), filt, names, run.dir / "features.h5")
    }


def _reference_pairs(run: StageRun) -> dict[str, Path]:
    conf, refs, out = run.conf, run.dataset.references, run.dir / "pairs-ref.txt"
    if not _sfm(conf):
        return {"pairs": make_pairs(refs, conf.reference_pairs, out)}
    names = sorted(r.name for r in refs)
    if len(names) <= SFM_EXHAUSTIVE_MAX:
        return {"pairs": pairs_exhaustive(names, out)}
    rconf = from_dict(RetrievalConfig, {**to_dict(conf.retrieval), "num_loc": conf.reference_pairs.num_pairs})
    pairs = retrieve(run.input("features"), names, names, rconf, run.dir, images=run.dataset.image_dir)
    return {"pairs": pairs}


def _reference_pairs_inputs(conf: PipelineConfig) -> dict[str, str]:
    return {"features": _ref_features(conf)} if _sfm(conf) else {}


def _uses_geometry(conf: PipelineConfig) -> bool:
    return bool(MATCHERS.get(conf.matching.model).uses_geometry)


def _match(run: StageRun) -> dict[str, Path]:
    """Pairs matched. A matcher that uses geometry (``matching.model: guided``) gets, for reference
    pairs, the fundamental matrix of each pair from the known reference poses."""
    reference_pairs = run.spec.inputs(run.conf).get("pairs") == "reference_pairs.pairs"
    geometry = pose_geometry(run.dataset.references) if reference_pairs and _uses_geometry(run.conf) else None
    matches = match(
        run.input("pairs"),
        run.input("features"),
        run.conf.matching,
        run.dir / "matches.h5",
        features_ref=run.input("features_ref"),
        geometry=geometry,
        executor=run.executor,
    )
    return {"matches": matches}


def _mapping(run: StageRun) -> dict[str, Path]:
    if run.executor is not None and run.executor.remote:
        logger.info("mapping runs on this node: COLMAP triangulation / SfM is not distributed")
    conf, ds = run.conf, run.dataset
    model = build_model(
        ds.references,
        ds.image_dir,
        run.input("features"),
        run.input("matches"),
        run.input("pairs"),
        conf.mapping,
        run.dir,
        seed=conf.mapping.seed,
    )
    return {"model": model, "stats": run.dir / "stats.json"}


def _query_pairs(run: StageRun) -> dict[str, Path]:
    conf, ds = run.conf, run.dataset
    qp = conf.query_pairs
    refs, queries = ds.references, ds.queries
    if qp.method == "retrieval":
        path = retrieve(
            run.input("features"),
            [r.name for r in refs],
            [q.name for q in queries],
            conf.retrieval,
            run.dir,
            images=ds.image_dir,
            executor=run.executor,
        )
    elif qp.method == "poses":
        path = query_pairs_from_poses(queries, refs, run.dir / "pairs-query.txt", conf.retrieval.num_loc, qp.max_angle)
    else:
        path = pairs_exhaustive([q.name for q in queries], run.dir / "pairs-query.txt", [r.name for r in refs])
    return {"pairs": path}


def point_weights_for(loc_conf: LocalizationConfig, model: Path, features: Path) -> dict[int, float] | None:
    """Weights of the model's 3D points for weighted RANSAC: in weight mode, the semantic weights of
    the reference keypoints observing each point (None when RANSAC is not weighted)."""
    if not loc_conf.weighted:
        return None
    ref = ReferenceModel(model)
    return reference_point_weights(ref, features, list(ref.ids))


def _localization(run: StageRun) -> dict[str, Path]:
    loc_conf = from_dict(LocalizationConfig, effective_localization(run.conf))
    weights = point_weights_for(loc_conf, run.input("model"), run.input("features"))
    outputs = {"log": run.dir / "log.jsonl", "summary": run.dir / "summary.json", "inliers": run.dir / INLIERS_FILE}
    if loc_conf.progressive:  # matches the retrieved references itself, in rank order, and stops early
        cheap_conf = cascade_matcher_config(run.conf)
        feats = (run.input("query_features"), run.input("reference_features"))
        with contextlib.ExitStack() as stack:
            match_fn = stack.enter_context(OnDemandMatcher(run.conf.matching, *feats, run.dir / "matches.h5"))
            # localization.cascade: the cheap matcher's pairs are kept apart (another producer)
            cheap = OnDemandMatcher(cheap_conf, *feats, run.dir / CASCADE_MATCHES) if cheap_conf else None
            poses = localize(
                run.dataset.queries,
                run.input("model"),
                run.input("features"),
                None,
                run.input("pairs"),
                loc_conf,
                run.dir,
                seed=run.conf.seed,
                match_fn=match_fn,
                precision=match_fn.precision,
                executor=run.executor,
                point_weights=weights,
                cascade=stack.enter_context(cheap) if cheap is not None else None,
            )
        extra = {"cascade_matches": run.dir / CASCADE_MATCHES} if cheap_conf else {}
        return {"poses": poses, **outputs, "matches": run.dir / "matches.h5", **extra}
    poses = localize(
        run.dataset.queries,
        run.input("model"),
        run.input("features"),
        run.input("matches"),
        run.input("pairs"),
        loc_conf,
        run.dir,
        seed=run.conf.seed,
        executor=run.executor,
        point_weights=weights,
    )
    return {"poses": poses, **outputs}


def _progressive(conf: PipelineConfig) -> bool:
    return bool(conf.localization.progressive)


def _localization_inputs(conf: PipelineConfig) -> dict[str, str]:
    inputs = {"model": "mapping.model", "features": _loc_features(conf), "pairs": "query_pairs.pairs"}
    if _progressive(conf):  # no query_matches stage: the features it would have matched
        return {**inputs, "query_features": _query_features(conf), "reference_features": _ref_features(conf)}
    return {**inputs, "matches": "query_matches.matches"}


def _localization_config(conf: PipelineConfig) -> dict[str, Any]:
    key: dict[str, Any] = {"localization": key_fields(effective_localization(conf)), "seed": conf.seed}
    if _progressive(conf):  # it matches, so the matcher is part of what it computes
        key.update(_matching_config(conf))
    cheap = cascade_matcher_config(conf)
    if cheap is not None:  # and the cascade's cheap matcher, as it resolves (defaults filled in)
        key["cascade_matching"] = matcher_key(cheap)
    return key


#: the default pipeline, in execution order
STAGES: tuple[StageSpec, ...] = (
    StageSpec(
        "segmentation",
        _segmentation,
        config=lambda c: {"segmentation": to_dict(c.semantics.segmentation), "groups": to_dict(c.semantics.groups)},
        outputs=("masks",),
        dataset=("images", "labels"),
        applies=lambda c: c.semantics.enabled,
        help="semantic label maps → per-group masks (semantics.segmentation)",
    ),
    StageSpec(
        "features",
        _features,
        config=_features_config,
        outputs=("features",),
        inputs=lambda c: {"masks": "segmentation.masks"} if _masking(c) else {},
        dataset=("images",),
        help="local features of every reference and query image (features)",
    ),
    StageSpec(
        "filter",
        _filter,
        config=lambda c: {"filter": to_dict(c.semantics.filter)},
        outputs=("features",),
        inputs=lambda c: {"features": "features.features", "masks": "segmentation.masks"},
        dataset=("references", "queries"),
        applies=lambda c: c.semantics.filter.side != "none",
        help="dynamic-keypoint filtering: drop or down-weight keypoints on humans / vehicles (semantics.filter)",
    ),
    StageSpec(
        "reference_pairs",
        _reference_pairs,
        config=_reference_pairs_config,
        outputs=("pairs",),
        inputs=_reference_pairs_inputs,
        dataset=("references",),
        help="which reference images are matched for the model (reference_pairs; all or retrieved ones for SfM)",
    ),
    StageSpec(
        "reference_matches",
        _match,
        config=_matching_config,
        outputs=("matches",),
        inputs=lambda c: {
            "pairs": "reference_pairs.pairs",
            "features": _ref_features(c),
            "features_ref": _ref_features(c),
        },
        dataset=lambda c: ("references",) if _uses_geometry(c) else (),
        help="reference pairs matched (matching; guided by the known poses with matching.model=guided)",
    ),
    StageSpec(
        "mapping",
        _mapping,
        config=lambda c: to_dict(c.mapping),
        outputs=("model", "stats"),
        inputs=lambda c: {
            "features": _ref_features(c),
            "matches": "reference_matches.matches",
            "pairs": "reference_pairs.pairs",
        },
        dataset=("references",),
        help="3D model triangulated from the known poses, or SfM (mapping)",
    ),
    StageSpec(
        "query_pairs",
        _query_pairs,
        config=_query_pairs_config,
        outputs=("pairs",),
        inputs=lambda c: {"features": "features.features"} if c.query_pairs.method == "retrieval" else {},
        dataset=_query_pairs_dataset,
        help="query → reference pairs: global retrieval top-n (retrieval, query_pairs)",
    ),
    StageSpec(
        "query_matches",
        _match,
        config=_matching_config,
        outputs=("matches",),
        inputs=lambda c: {
            "pairs": "query_pairs.pairs",
            "features": _query_features(c),
            "features_ref": _ref_features(c),
        },
        applies=lambda c: not _progressive(c),
        help="query pairs matched (matching; skipped with localization.progressive, which matches on demand)",
    ),
    StageSpec(
        "localization",
        _localization,
        config=_localization_config,
        outputs=("poses", "log", "summary", "inliers"),
        inputs=_localization_inputs,
        dataset=("queries",),
        version=2,  # 2: writes inliers.jsonl; progressive matching
        help="2D–3D correspondences + seeded PnP-RANSAC per query, inliers kept (localization, seed)",
    ),
)

#: stage names in execution order
STAGE_ORDER = tuple(s.name for s in STAGES)


def replace_stage(table: Sequence[StageSpec], name: str, **changes: Any) -> tuple[StageSpec, ...]:
    """``table`` with row ``name`` changed (``fn=``, ``config=``, ``version=`` ...): a study's table."""
    if name not in {s.name for s in table}:
        raise StageTableError(f"no stage {name!r} in the table; stages: {', '.join(s.name for s in table)}")
    return tuple(dataclasses.replace(s, **changes) if s.name == name else s for s in table)


def insert_stage(table: Sequence[StageSpec], spec: StageSpec, before: str) -> tuple[StageSpec, ...]:
    """``table`` with ``spec`` inserted before row ``before``."""
    names = [s.name for s in table]
    if before not in names:
        raise StageTableError(f"no stage {before!r} in the table; stages: {', '.join(names)}")
    i = names.index(before)
    return (*table[:i], spec, *table[i:])


def describe_stages(table: Sequence[StageSpec] | None = None) -> str:
    """The stage table as text (``semloc run --help``)."""
    rows = STAGES if table is None else table
    width = max(len(s.name) for s in rows)
    lines = ["stages (OUTPUT/<stage>/<key>/; a key covers config, inputs, version, semloc version, dataset):"]
    for s in rows:
        parts = "" if callable(s.dataset) or not s.dataset else f" reads {', '.join(s.dataset)}"
        lines.append(f"  {s.name:<{width}}  v{s.version}  → {', '.join(s.outputs)}{parts}; {s.help}")
    return "\n".join(lines)


# -- corrupt cached outputs (docs/reliability.md, case 6) ---------------------------------------------

#: what a corrupt output of a finished stage does: "recompute" (moved aside) or "stop" (one-line error)
_CORRUPT_POLICY = {"policy": "recompute"}


def set_corrupt_policy(policy: str) -> None:
    """``recompute`` (default): a corrupt cached output is moved to ``<file>.corrupt-<UTC time>`` and
    its stage runs again; ``stop``: the run stops with a one-line :class:`StoreError` naming the file."""
    if policy not in ("recompute", "stop"):
        raise ValueError(f"corrupt-file policy must be recompute or stop, got {policy!r}")
    _CORRUPT_POLICY["policy"] = policy


def _sha1(path: Path) -> str:
    digest = hashlib.sha1()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _fingerprints(outputs: dict[str, Path]) -> dict[str, dict[str, Any]]:
    """Size, mtime and SHA-1 of every output *file* (folders such as a model are not fingerprinted)."""
    out = {}
    for path in outputs.values():
        path = Path(path)
        if path.is_file():
            st = path.stat()
            out[path.name] = {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha1": _sha1(path)}
    return out


def _problem(path: Path, recorded: dict[str, Any] | None) -> str | None:
    """Why a finished stage's output file cannot be reused, or None. Cheap when unchanged: a file whose
    size and mtime match the marker is trusted; otherwise its digest (and for .h5 files the store
    check) decides, so a copied output folder (new mtimes) is still reused."""
    if not path.exists():
        return f"{path} is missing"
    if recorded is not None:
        st = path.stat()
        if st.st_size == recorded.get("size") and st.st_mtime_ns == recorded.get("mtime_ns"):
            return None
    if path.suffix == ".h5":
        try:
            check_store(path)
        except StoreError as err:
            return str(err)
    if recorded is not None and _sha1(path) != recorded.get("sha1"):
        return f"{path} is corrupt (its content changed after the stage finished)"
    return None


def _reusable(stage: Stage, info: dict[str, Any]) -> bool:
    """Whether every output file of a finished stage is intact; a corrupt one is moved aside (the
    stage then recomputes) or, with the ``stop`` policy, raises."""
    recorded = info.get("files", {})
    for rel in info.get("outputs", {}).values():
        path = stage.dir / rel
        if path.is_dir() or (not path.exists() and rel not in recorded and path.suffix != ".h5"):
            continue  # folders (a model) and optional outputs are not checked here
        problem = _problem(path, recorded.get(path.name))
        if problem is None:
            continue
        if _CORRUPT_POLICY["policy"] == "stop":
            raise StoreError(f"{problem}; move it away to recompute stage {stage.name}")
        aside = None
        if path.exists():
            aside = path.with_name(f"{path.name}.corrupt-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}")
            os.replace(path, aside)
        logger.warning(
            "%s; %s, recomputing stage %s", problem, f"moved to {aside.name}" if aside else "missing", stage.name
        )
        (stage.dir / MARKER).unlink()
        return False
    return True
