"""``run_pipeline``: features → (semantics) → reference pairs → matches → model → query pairs →
matches → localization → evaluation, each stage a function of paths and configs (see
:mod:`semloc.pipeline.stages` for the on-disk layout and caching)."""

from __future__ import annotations

import json
import logging
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from semloc.config import config_hash, from_dict, save_yaml, to_dict
from semloc.datasets.base import LocalizationDataset
from semloc.executor import Executor, build_executor
from semloc.io.atomic import atomic_path, atomic_write_text
from semloc.localization.config import LocalizationConfig
from semloc.pipeline.config import PipelineConfig
from semloc.pipeline.stages import Stage, effective_localization, filtered_sides, plan_stages, run_stage

logger = logging.getLogger(__name__)


@dataclass
class PipelineResult:
    """Where everything went. ``metrics`` is the evaluation (None without ground truth)."""

    output_dir: Path
    run_dir: Path
    poses: Path
    log: Path
    stages: dict[str, Stage]
    metrics: dict | None = None
    seconds: float = 0.0

    @property
    def skipped(self) -> list[str]:
        return [name for name, st in self.stages.items() if st.skipped]

    def stage_seconds(self) -> dict[str, float]:
        """Compute time of every stage (from its marker when it was skipped)."""
        return {name: st.seconds for name, st in self.stages.items()}


# -- stage functions: each takes its folder and returns {output name: path} ------------------------


def _segmentation(dataset: LocalizationDataset, conf: PipelineConfig, out: Path) -> dict[str, Path]:
    from semloc.semantics.masks import write_masks
    from semloc.semantics.providers import build_segmenter

    sem = conf.semantics
    names = sorted({r.name for r in dataset.references + dataset.queries})
    segmenter = build_segmenter(sem.segmentation, dataset.label_dir)
    return {"masks": write_masks(dataset.image_dir, segmenter, out / "masks.h5", names, sem.all_groups())}


def _side_names(dataset: LocalizationDataset, side: str) -> list[str]:
    refs, queries = [r.name for r in dataset.references], [q.name for q in dataset.queries]
    return {"query": queries, "reference": refs, "both": refs + queries, "none": []}[side]


def _features(
    dataset: LocalizationDataset, conf: PipelineConfig, masks: Path | None, out: Path, executor: Executor | None = None
) -> dict[str, Path]:
    from semloc.features.extract import extract

    transform = None
    if masks is not None and conf.semantics.mask_groups:
        from semloc.semantics.masking import MaskImages

        transform = MaskImages(masks, conf.semantics.mask_groups, _side_names(dataset, conf.semantics.mask_side))
    names = sorted({r.name for r in dataset.references + dataset.queries})
    try:
        path = extract(
            dataset.image_dir,
            conf.features,
            out / "features.h5",
            names=names,
            image_transform=transform,
            executor=executor,
        )
    finally:
        if transform is not None:
            transform.close()
    return {"features": path}


def _filter(
    dataset: LocalizationDataset, conf: PipelineConfig, features: Path, masks: Path, out: Path
) -> dict[str, Path]:
    from semloc.semantics.filtering import filter_features

    filt = conf.semantics.filter
    names = _side_names(dataset, filt.side)
    return {"features": filter_features(features, masks, filt, names, out / "features.h5")}


def _reference_pairs(dataset: LocalizationDataset, conf: PipelineConfig, out: Path) -> dict[str, Path]:
    from semloc.pairs import make_pairs

    return {"pairs": make_pairs(dataset.references, conf.reference_pairs, out / "pairs-ref.txt")}


def _match(
    pairs: Path, features: Path, features_ref: Path, conf: PipelineConfig, out: Path, executor: Executor | None = None
) -> dict[str, Path]:
    from semloc.matching.match import match

    matches = match(pairs, features, conf.matching, out / "matches.h5", features_ref=features_ref, executor=executor)
    return {"matches": matches}


def _mapping(
    dataset: LocalizationDataset, conf: PipelineConfig, features: Path, matches: Path, pairs: Path, out: Path
) -> dict[str, Path]:
    from semloc.mapping import build_model

    if conf.executor.kind != "local":
        logger.info("mapping runs on this node: COLMAP triangulation / SfM is not distributed")
    model = build_model(
        dataset.references, dataset.image_dir, features, matches, pairs, conf.mapping, out, seed=conf.mapping.seed
    )
    return {"model": model, "stats": out / "stats.json"}


def _query_pairs(
    dataset: LocalizationDataset, conf: PipelineConfig, features: Path, out: Path, executor: Executor | None = None
) -> dict[str, Path]:
    from semloc.pairs import pairs_exhaustive, query_pairs_from_poses

    qp = conf.query_pairs
    refs, queries = dataset.references, dataset.queries
    if qp.method == "retrieval":
        from semloc.retrieval import retrieve

        path = retrieve(
            features,
            [r.name for r in refs],
            [q.name for q in queries],
            conf.retrieval,
            out,
            images=dataset.image_dir,
            executor=executor,
        )
    elif qp.method == "poses":
        path = query_pairs_from_poses(queries, refs, out / "pairs-query.txt", conf.retrieval.num_loc, qp.max_angle)
    else:
        path = pairs_exhaustive([q.name for q in queries], out / "pairs-query.txt", [r.name for r in refs])
    return {"pairs": path}


def _localization(
    dataset: LocalizationDataset,
    conf: PipelineConfig,
    model: Path,
    features: Path,
    matches: Path,
    pairs: Path,
    out: Path,
    executor: Executor | None = None,
) -> dict[str, Path]:
    from semloc.localization import localize

    loc_conf = from_dict(LocalizationConfig, effective_localization(conf))
    poses = localize(dataset.queries, model, features, matches, pairs, loc_conf, out, seed=conf.seed, executor=executor)
    return {"poses": poses, "log": out / "log.jsonl", "summary": out / "summary.json"}


# -- the pipeline ------------------------------------------------------------------------------------


def _check_dataset(dataset: LocalizationDataset) -> None:
    if not dataset.references:
        raise ValueError(f"dataset {dataset.name}: no reference images")
    if not dataset.queries:
        raise ValueError(f"dataset {dataset.name}: no query images")
    if not Path(dataset.image_dir).is_dir():
        raise FileNotFoundError(f"dataset {dataset.name}: image folder not found: {dataset.image_dir}")


def _evaluate(dataset: LocalizationDataset, conf: PipelineConfig, poses: Path, out: Path) -> dict | None:
    from semloc.evaluation.evaluate import evaluate
    from semloc.io.poses import read_submission

    gt = {q.name: q.pose for q in dataset.queries if q.pose is not None}
    if not gt:
        logger.info("no query ground truth: evaluation skipped")
        return None
    conditions = {q.name: q.condition for q in dataset.queries}
    return evaluate(read_submission(poses), gt, conditions, conf.evaluation, out)


def _copy(src: Path, dst: Path) -> Path:
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)
    return dst


def _write_submissions(dataset: LocalizationDataset, conf: PipelineConfig, poses: Path, run_dir: Path) -> list[Path]:
    """The benchmark's submission files: visuallocalization.net format (``submission.txt``, names
    as ``conf.submission_names``) and, for 4Seasons, the relative-pose files."""
    from semloc.io.poses import read_submission, write_submission

    estimates = read_submission(poses)
    written = [write_submission(run_dir / "submission.txt", estimates, name_style=conf.submission_names)]
    if dataset.meta.get("kind") == "fourseasons" and dataset.meta.get("relocalization"):
        from semloc.datasets.fourseasons import relative_submission

        written += relative_submission(dataset, estimates, run_dir / "4seasons")
    return written


def _run_stages(
    dataset: LocalizationDataset, conf: PipelineConfig, stages: dict[str, Stage], executor: Executor
) -> dict[str, Path]:
    """Run (or reuse) every planned stage; returns the localization stage's outputs."""
    masks = None
    if "segmentation" in stages:
        masks = run_stage(stages["segmentation"], lambda d: _segmentation(dataset, conf, d))["masks"]
    features = run_stage(stages["features"], lambda d: _features(dataset, conf, masks, d, executor))["features"]
    ref_feats = query_feats = loc_feats = features
    if "filter" in stages:
        filtered = loc_feats = run_stage(stages["filter"], lambda d: _filter(dataset, conf, features, masks, d))[
            "features"
        ]
        ref_filtered, query_filtered = filtered_sides(conf)
        ref_feats = filtered if ref_filtered else features
        query_feats = filtered if query_filtered else features
    ref_pairs = run_stage(stages["reference_pairs"], lambda d: _reference_pairs(dataset, conf, d))["pairs"]
    ref_matches = run_stage(
        stages["reference_matches"], lambda d: _match(ref_pairs, ref_feats, ref_feats, conf, d, executor)
    )["matches"]
    model = run_stage(stages["mapping"], lambda d: _mapping(dataset, conf, ref_feats, ref_matches, ref_pairs, d))[
        "model"
    ]
    query_pairs = run_stage(stages["query_pairs"], lambda d: _query_pairs(dataset, conf, features, d, executor))[
        "pairs"
    ]
    query_matches = run_stage(
        stages["query_matches"], lambda d: _match(query_pairs, query_feats, ref_feats, conf, d, executor)
    )["matches"]
    return run_stage(
        stages["localization"],
        lambda d: _localization(dataset, conf, model, loc_feats, query_matches, query_pairs, d, executor),
    )


def run_pipeline(dataset: LocalizationDataset, conf: PipelineConfig, output_dir: str | Path) -> PipelineResult:
    """Run (or resume) the whole pipeline; finished stages are reused. Writes into ``output_dir``:
    the stage folders, ``runs/<config hash>/`` (resolved ``config.yaml``, ``poses.txt``,
    ``result.json``, evaluation files) and copies of the latest run's ``config.yaml``,
    ``poses.txt`` and ``result.json`` at the top."""
    _check_dataset(dataset)
    t0 = time.perf_counter()
    output_dir = Path(output_dir)
    stages = plan_stages(conf, dataset, output_dir)
    # the executor never changes results: not part of the run's hash (nor of any stage key)
    run_key = {k: v for k, v in to_dict(conf).items() if k != "executor"}
    run_dir = output_dir / "runs" / config_hash({"config": run_key, "dataset": stages["features"].key["dataset"]})
    save_yaml(conf, run_dir / "config.yaml")
    executor = build_executor(conf.executor, output_dir / "ray")
    try:
        loc = _run_stages(dataset, conf, stages, executor)
    finally:
        executor.close()

    poses = _copy(loc["poses"], run_dir / "poses.txt")
    submissions = _write_submissions(dataset, conf, loc["poses"], run_dir)
    metrics = _evaluate(dataset, conf, loc["poses"], run_dir / "evaluation")
    result = PipelineResult(output_dir, run_dir, poses, loc["log"], stages, metrics, time.perf_counter() - t0)
    summary = {
        "dataset": dataset.name,
        "seed": conf.seed,
        "config_hash": run_dir.name,
        "poses": str(poses),
        "log": str(loc["log"]),
        "submissions": [str(p) for p in submissions],
        "stages": {
            n: {"dir": str(s.dir), "hash": s.hash, "seconds": round(s.seconds, 3), "skipped": s.skipped}
            for n, s in stages.items()
        },
        "localization": json.loads(Path(loc["summary"]).read_text()),
        "model": json.loads(Path(stages["mapping"].outputs["stats"]).read_text()),
        "metrics": {k: v for k, v in (metrics or {}).items() if k != "queries"} or None,
        "seconds": round(result.seconds, 3),
    }
    atomic_write_text(run_dir / "result.json", json.dumps(summary, indent=2, default=str) + "\n")
    for name in ("config.yaml", "poses.txt", "result.json"):  # the latest run, for convenience
        _copy(run_dir / name, output_dir / name)
    logger.info("pipeline finished in %.1f s; poses: %s", result.seconds, poses)
    return result
