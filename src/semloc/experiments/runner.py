"""The default experiment runner: semloc's pipeline (:func:`semloc.pipeline.run_pipeline`).

Every configuration runs with the experiment's shared ``work/`` folder as the pipeline's output
folder. The pipeline keys each stage by the hash of its own and its upstream configs, so a
configuration that changes only the matcher reuses the features, one that changes only RANSAC
reuses the matches, and seeded repetitions reuse everything above the seeded stages.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from semloc.config import load_config, to_dict
from semloc.experiments.records import QueryOutcome, RunRecord, normalize_thresholds
from semloc.io.atomic import atomic_write_text
from semloc.io.features import FeaturesFile

logger = logging.getLogger(__name__)

#: per-query log fields copied into the run record (for the report's statistics)
LOG_FIELDS = ("num_matches", "num_correspondences", "num_inliers", "reason")
#: a retrieved reference "sees the query's place" within this distance and rotation (report diagnostics)
RETRIEVAL_HIT_M = 10.0
RETRIEVAL_HIT_DEG = 30.0


def retrieval_hits(dataset: Any, log: dict) -> dict[str, int | None]:
    """Per query: 1-based rank of the first retrieved reference within RETRIEVAL_HIT_M metres and
    RETRIEVAL_HIT_DEG degrees of the query's true pose (None: no retrieved image is near it)."""
    from semloc.geometry import pose_error

    refs = {r.name: r.pose for r in dataset.references if r.pose is not None}
    out: dict[str, int | None] = {}
    for q in dataset.queries:
        res = log.get(q.name)
        if q.pose is None or res is None:
            continue
        out[q.name] = None
        for rank, name in enumerate(res.retrieved, 1):
            if name in refs:
                dt, dr = pose_error(refs[name], q.pose)
                if dt <= RETRIEVAL_HIT_M and dr <= RETRIEVAL_HIT_DEG:
                    out[q.name] = rank
                    break
    return out


def _camera_json(camera: Any) -> dict:
    return {
        "model": camera.model,
        "width": int(camera.width),
        "height": int(camera.height),
        "params": [float(p) for p in camera.params],
    }


def outcomes(metrics: Mapping[str, Any], log_path: Path | None, dataset: Any | None = None) -> list[QueryOutcome]:
    """Per-query outcomes from an evaluation's ``queries`` rows and the localization log (with the
    dataset: also the rank of the first retrieved reference near the query, ``retrieval_hit``)."""
    log = {}
    if log_path is not None and Path(log_path).exists():
        from semloc.pipeline.localize import read_log

        log = read_log(log_path)
    hits = retrieval_hits(dataset, log) if dataset is not None else {}
    out = []
    for row in metrics["queries"]:
        res = log.get(row["name"])
        extra = {k: getattr(res, k) for k in LOG_FIELDS} if res is not None else {}
        if row["name"] in hits:
            extra["retrieval_hit"] = hits[row["name"]]
        out.append(
            QueryOutcome(
                row["name"],
                row.get("condition", ""),
                float("inf") if row.get("t_err") is None else float(row["t_err"]),
                float("inf") if row.get("r_err") is None else float(row["r_err"]),
                bool(res.fallback) if res is not None else not row.get("estimated", True),
                extra,
            )
        )
    return out


def artifacts_of(
    stages: dict[str, Any], poses: Path, log: Path, dataset: Any | None, image_dir: str | None
) -> dict[str, str]:
    """Paths the report's failure gallery reads (see :mod:`semloc.report.gallery`)."""

    def out(stage: str, key: str) -> str | None:
        st = stages.get(stage)
        if st is None:
            return None
        p = st["dir"] if isinstance(st, dict) else st.outputs.get(key)
        if isinstance(st, dict):  # from result.json: stage dir + its marker's outputs
            marker = Path(p) / "stage.json"
            if not marker.exists():
                return None
            p = Path(p) / json.loads(marker.read_text())["outputs"][key]
        return str(p) if p is not None else None

    matched = out("filter", "features") or out("features", "features")
    arts = {
        "poses": str(poses),
        "log": str(log),
        "features_query": matched,
        "features_ref": matched,
        "matches": out("query_matches", "matches"),
        "model": out("mapping", "model"),
        "image_dir": image_dir,
    }
    if dataset is not None and getattr(dataset, "label_dir", None):
        arts["label_dir"] = str(dataset.label_dir)
    return {k: v for k, v in arts.items() if v}


def keypoint_stats(stages: dict[str, Any], dataset: Any) -> dict[str, float]:
    """Mean keypoints per image of the features the matcher saw (queries / references), split into
    static and dynamic (thesis Table 10.10) when the run has semantic masks."""
    st = stages.get("filter") or stages["features"]
    features = st.outputs["features"]
    groups = {"query": [q.name for q in dataset.queries], "reference": [r.name for r in dataset.references]}
    out: dict[str, float] = {}
    with FeaturesFile(features) as fh:
        for side, names in groups.items():
            counts = [fh.num_keypoints(n) for n in names if n in fh]
            if counts:
                out[f"{side}: total"] = float(sum(counts) / len(counts))
    seg = stages.get("segmentation")
    if seg is not None and "masks" in seg.outputs:
        from semloc.semantics.filtering import keypoint_statistics

        ks = keypoint_statistics(features, seg.outputs["masks"], ("human", "vehicle"), groups["query"])
        if ks.images:
            out["query: static"] = ks.static / ks.images
            out["query: dynamic"] = ks.dynamic / ks.images
    return out


class PipelineRunner:
    """Runs one configuration × seed through :func:`semloc.pipeline.run_pipeline`."""

    def __init__(self) -> None:
        self._datasets: dict[str, Any] = {}

    def validate(self, pipeline_config: dict[str, Any]) -> dict[str, Any]:
        """Check every key against :class:`PipelineConfig` and fill in the defaults."""
        from semloc.pipeline.config import PipelineConfig

        return to_dict(load_config(PipelineConfig, pipeline_config))

    def preset(self, name: str) -> dict:
        from semloc.pipeline.presets import preset_dict

        return preset_dict(name)

    def dataset(self, spec: str) -> Any:
        if not spec:
            raise FileNotFoundError("the experiment file names no dataset (key 'dataset')")
        if spec not in self._datasets:
            from semloc.datasets import load_dataset

            self._datasets[spec] = load_dataset(spec)
        return self._datasets[spec]

    def __call__(self, request: Any) -> RunRecord:
        from semloc.pipeline import PipelineConfig, run_pipeline

        data = dict(request.pipeline_config)
        if request.thresholds:
            data = {**data, "evaluation": {**data.get("evaluation", {}), "thresholds": request.thresholds}}
        conf = load_config(PipelineConfig, data)
        ds = self.dataset(request.dataset)
        result = run_pipeline(ds, conf, request.work_dir)
        if result.metrics is None:
            raise ValueError(f"dataset {request.dataset}: queries have no ground-truth poses, nothing to rank")
        request.run_dir.mkdir(parents=True, exist_ok=True)
        cameras = atomic_write_text(
            request.run_dir / "cameras.json", json.dumps({q.name: _camera_json(q.camera) for q in ds.queries})
        )
        arts = artifacts_of(result.stages, result.poses, result.log, ds, str(ds.image_dir))
        arts["cameras"] = str(cameras)
        arts["pipeline_run"] = str(result.run_dir)
        timings = {"total": result.seconds}
        timings.update({f"stage.{n}": s.seconds for n, s in result.stages.items() if not s.skipped})
        arts["computed_stages"] = ",".join(n for n, s in result.stages.items() if not s.skipped)
        kp = atomic_write_text(request.run_dir / "keypoints.json", json.dumps(keypoint_stats(result.stages, ds)))
        arts["keypoint_stats"] = str(kp)
        return RunRecord(
            config_id=request.configuration.config_id,
            label=request.configuration.label,
            seed=request.seed,
            params=request.configuration.params,
            pipeline_config=to_dict(conf),
            thresholds=normalize_thresholds(result.metrics["thresholds"]),
            queries=outcomes(result.metrics, result.log, ds),
            artifacts=arts,
            timings=timings,
        )


def record_from_run_dir(folder: str | Path, dataset: str | None = None) -> RunRecord:
    """A run record for one ``semloc run`` output (its top folder or a ``runs/<hash>/`` folder)."""
    folder = Path(folder)
    summary_path = folder / "result.json"
    if not summary_path.exists():
        raise FileNotFoundError(f"{summary_path} not found: not a pipeline run folder")
    summary = json.loads(summary_path.read_text())
    run_dir = Path(summary["poses"]).parent
    metrics_path = run_dir / "evaluation" / "metrics.json"
    if not metrics_path.exists():
        raise FileNotFoundError(f"{metrics_path} not found: the run has no evaluation (no ground truth?)")
    metrics = json.loads(metrics_path.read_text())
    conf_path = run_dir / "config.yaml"
    from semloc.config import read_yaml

    conf = read_yaml(conf_path) if conf_path.exists() else {}
    image_dir = summary.get("image_dir")
    features_marker = Path(summary["stages"]["features"]["dir"]) / "stage.json"
    if image_dir is None and features_marker.exists():  # a run written by semloc 0.1.0
        image_dir = json.loads(features_marker.read_text())["key"].get("dataset", {}).get("image_dir")
    ds = None
    if dataset:
        from semloc.datasets import load_dataset

        ds = load_dataset(dataset)
    arts = artifacts_of(summary["stages"], Path(summary["poses"]), Path(summary["log"]), ds, image_dir)
    if ds is not None:
        cams = atomic_write_text(
            run_dir / "cameras.json", json.dumps({q.name: _camera_json(q.camera) for q in ds.queries})
        )
        arts["cameras"] = str(cams)
    label = f"run {summary.get('config_hash', run_dir.name)}"
    return RunRecord(
        config_id=summary.get("config_hash", run_dir.name),
        label=label,
        seed=int(summary.get("seed", 0)),
        params={},
        pipeline_config=conf,
        thresholds=normalize_thresholds(metrics["thresholds"]),
        queries=outcomes(metrics, Path(summary["log"]), ds),
        artifacts=arts,
        timings={"total": float(summary.get("seconds", 0.0))},
    )
