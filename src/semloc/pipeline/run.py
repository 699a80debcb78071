"""``run_pipeline``: features → (semantics) → reference pairs → matches → model → query pairs →
matches → localization → evaluation, each stage a function of paths and configs (see
:mod:`semloc.pipeline.stages` for the on-disk layout and caching)."""

from __future__ import annotations

import json
import logging
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from semloc.config import config_hash, save_yaml, to_dict
from semloc.datasets.base import LocalizationDataset, reader_for
from semloc.evaluation.evaluate import evaluate
from semloc.evaluation.metrics import Metrics
from semloc.io.atomic import atomic_path, atomic_write_text
from semloc.io.poses import read_submission
from semloc.pipeline.config import PipelineConfig
from semloc.pipeline.stages import (
    STAGES,
    Stage,
    StageRun,
    StageSpec,
    StageTableError,
    pairs_key,
    plan_stages,
    run_stage,
)
from semloc.runtime.executor import Executor, build_executor

logger = logging.getLogger(__name__)


@dataclass
class PipelineResult:
    """Where everything went. ``metrics`` is the evaluation (None without ground truth)."""

    output_dir: Path
    run_dir: Path
    poses: Path
    log: Path
    stages: dict[str, Stage]
    metrics: Metrics | None = None
    seconds: float = 0.0

    @property
    def skipped(self) -> list[str]:
        return [name for name, st in self.stages.items() if st.skipped]

    def stage_seconds(self) -> dict[str, float]:
        """Compute time of every stage (from its marker when it was skipped)."""
        return {name: st.seconds for name, st in self.stages.items()}

    def output(self, stage: str, name: str) -> Path:
        """The path of output ``name`` of ``stage`` (one line naming what exists when it is not there)."""
        if stage not in self.stages:
            raise StageTableError(f"no stage {stage!r} ran; stages: {', '.join(self.stages)}")
        outputs = self.stages[stage].outputs
        if name not in outputs:
            raise StageTableError(f"stage {stage} has no output {name!r}; outputs: {', '.join(outputs)}")
        return outputs[name]

    @property
    def features(self) -> Path:
        """The features file of every reference and query image."""
        return self.output("features", "features")

    @property
    def model(self) -> Path:
        """The reference model (COLMAP folder)."""
        return self.output("mapping", "model")

    @property
    def summary(self) -> dict[str, Any]:
        """The localization summary (counts, fallbacks, seed, timing)."""
        return dict(json.loads(self.output("localization", "summary").read_text()))

    @property
    def inliers(self) -> Path | None:
        """The localization's inlier correspondences (query keypoint, 3D point id), when it wrote them."""
        path = self.stages["localization"].outputs.get("inliers") if "localization" in self.stages else None
        return path if path is not None and path.exists() else None


# -- the pipeline ------------------------------------------------------------------------------------


def _check_dataset(dataset: LocalizationDataset) -> None:
    if not dataset.references:
        raise ValueError(f"dataset {dataset.name}: no reference images")
    if not dataset.queries:
        raise ValueError(f"dataset {dataset.name}: no query images")
    if not Path(dataset.image_dir).is_dir():
        raise FileNotFoundError(f"dataset {dataset.name}: image folder not found: {dataset.image_dir}")


def _evaluate(dataset: LocalizationDataset, conf: PipelineConfig, poses: Path, out: Path) -> Metrics | None:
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
    """The benchmark's submission files, as the dataset's reader wants them (names as
    ``conf.submission_names``)."""
    return reader_for(dataset).write_submissions(dataset, read_submission(poses), run_dir, conf.submission_names)


def _stage_fn(
    stage: Stage, dataset: LocalizationDataset, conf: PipelineConfig, inputs: dict[str, Path], executor: Executor
) -> Callable[[Path], dict[str, Path]]:
    """The stage's function bound to everything but its folder (what :func:`run_stage` calls)."""
    spec = stage.spec
    assert spec is not None

    def run(folder: Path) -> dict[str, Path]:
        return spec.fn(StageRun(spec, dataset, conf, folder, inputs, executor, stage.key))

    return run


def run_stages(stages: dict[str, Stage], dataset: LocalizationDataset, conf: PipelineConfig, output_dir: Path) -> None:
    """Run (or reuse) the planned ``stages`` (:func:`~semloc.pipeline.stages.plan_stages`) in order,
    each given its upstream stages' outputs: the one orchestrator of ``semloc run`` and ``semloc map
    build`` (which plans a references-only table, :mod:`semloc.map.build`)."""
    executor = build_executor(conf.executor, Path(output_dir) / "ray")
    try:
        for stage in stages.values():
            inputs = {arg: stages[ref.split(".")[0]].outputs[ref.split(".", 1)[1]] for arg, ref in stage.inputs.items()}
            run_stage(stage, _stage_fn(stage, dataset, conf, inputs, executor))
    finally:
        executor.close()


def run_identity(conf: PipelineConfig) -> dict[str, Any]:
    """The config part of a run folder's name. Where work units run changes no result, so the executor
    is in neither the stage keys nor this; options added later and switched off are left out too, so
    run folders keep the names they had before those options existed."""
    identity = {k: v for k, v in to_dict(conf).items() if k != "executor"}
    if not conf.normalize.enabled:
        identity.pop("normalize", None)
    identity["reference_pairs"] = pairs_key(conf)
    return identity


def run_pipeline(
    dataset: LocalizationDataset,
    conf: PipelineConfig,
    output_dir: str | Path,
    table: Sequence[StageSpec] | None = None,
) -> PipelineResult:
    """Run (or resume) the stages of ``table`` (default: :data:`~semloc.pipeline.stages.STAGES`);
    finished stages are reused. Writes into ``output_dir``: the stage folders, ``runs/<config hash>/``
    (resolved ``config.yaml``, ``poses.txt``, ``result.json``, evaluation files) and copies of the
    latest run's ``config.yaml``, ``poses.txt`` and ``result.json`` at the top."""
    _check_dataset(dataset)
    t0 = time.perf_counter()
    output_dir = Path(output_dir)
    table = STAGES if table is None else tuple(table)
    stages = plan_stages(conf, dataset, output_dir, table)
    identity = run_identity(conf)
    run_dir = output_dir / "runs" / config_hash({"config": identity, "stages": {n: s.hash for n, s in stages.items()}})
    save_yaml(conf, run_dir / "config.yaml")
    run_stages(stages, dataset, conf, output_dir)
    if "localization" not in stages:
        raise StageTableError("the stage table has no localization stage")
    loc = stages["localization"].outputs

    poses = _copy(loc["poses"], run_dir / "poses.txt")
    submissions = _write_submissions(dataset, conf, loc["poses"], run_dir)
    metrics = _evaluate(dataset, conf, loc["poses"], run_dir / "evaluation")
    result = PipelineResult(output_dir, run_dir, poses, loc["log"], stages, metrics, time.perf_counter() - t0)
    model_stats = stages["mapping"].outputs.get("stats") if "mapping" in stages else None
    summary = {
        "dataset": dataset.name,
        # where the dataset was read from (semloc diagnose and semloc report find the ground truth there)
        "dataset_root": str(Path(dataset.root).resolve()),
        "dataset_kind": str(dataset.meta.get("kind") or "auto"),
        "image_dir": str(Path(dataset.image_dir).resolve()),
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
        "model": json.loads(Path(model_stats).read_text()) if model_stats else None,
        "metrics": {k: v for k, v in metrics.items() if k != "queries"} if metrics is not None else None,
        "seconds": round(result.seconds, 3),
    }
    atomic_write_text(run_dir / "result.json", json.dumps(summary, indent=2, default=str) + "\n")
    for name in ("config.yaml", "poses.txt", "result.json"):  # the latest run, for convenience
        _copy(run_dir / name, output_dir / name)
    logger.info("pipeline finished in %.1f s; poses: %s", result.seconds, poses)
    return result
