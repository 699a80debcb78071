"""``semloc semantics compare``: recall with and without dynamic-keypoint filtering, side by side.

Runs the pipeline once per variant (the stage cache shares features and, where possible, the
reference model) and reports, per variant: recall per threshold, mean inliers, the 2D–3D inliers
of the estimated poses that lie on dynamic objects (by the masks of ``--groups``), and the
reference model's 3D points observed on dynamic objects.

    semloc semantics compare --dataset data/tiny --output out/compare \
        --set semantics.segmentation.provider=labels --variants none,query-drop,reference-drop,both-drop,query-weight
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from semloc.config import deep_merge, replace, to_dict
from semloc.datasets.base import LocalizationDataset
from semloc.experiments.config import ConfigurationSpec, ExperimentConfig
from semloc.io.atomic import atomic_write_text

logger = logging.getLogger(__name__)

DEFAULT_VARIANTS = ("none", "query-drop", "reference-drop", "both-drop", "query-weight")


def parse_variant(text: str) -> tuple[str, str]:
    """``none`` | ``<side>-<mode>`` with side query|reference|both and mode drop|weight."""
    if text == "none":
        return "none", "drop"
    side, _, mode = text.partition("-")
    if side not in ("query", "reference", "both") or mode not in ("drop", "weight"):
        raise ValueError(f"variant {text!r}: use none or <query|reference|both>-<drop|weight>")
    return side, mode


def parse_variants(text: str) -> list[str]:
    """A comma-separated list of variants, each checked by :func:`parse_variant`."""
    variants = [v.strip() for v in text.split(",") if v.strip()]
    if not variants:
        raise ValueError("no filtering variant given")
    for v in variants:
        parse_variant(v)
    return variants


def variant_settings(variant: str) -> dict[str, Any]:
    """The dotted pipeline keys of a variant (what :func:`run_variant` sets over the config)."""
    side, mode = parse_variant(variant)
    return {
        "semantics.filter.side": side,
        "semantics.filter.mode": mode,
        "localization.progressive": False,
        "localization.cascade": "",  # every retrieved image matched: no cascade either
    }


def filtering_experiment(
    dataset: str | Path,
    base: dict[str, Any] | None = None,
    variants: Sequence[str] = DEFAULT_VARIANTS,
    runs: int = 1,
    conditions: Sequence[str] = (),
    thresholds: Sequence[Sequence[float]] = (),
    provider: str = "labels",
    name: str = "filtering",
    preset: str = "",
) -> ExperimentConfig:
    """The comparison as an experiment of the generic framework (:mod:`semloc.experiments.sweep`):
    one configuration per variant, named by it, ``runs`` seeded runs each (per-query records,
    resumable, ranked and tested by :func:`semloc.experiments.analysis.analyze`). Each variant's
    pipeline config is the one :func:`run_variant` runs, so :func:`compare_filtering` on the same
    stage cache afterwards computes nothing but its dynamic-inlier counts."""
    seg = {"semantics": {"segmentation": {"provider": provider}}}
    return ExperimentConfig(
        name=name,
        dataset=str(dataset),
        preset=preset,
        base=deep_merge(seg, base or {}),
        configurations=[ConfigurationSpec(v, variant_settings(v)) for v in variants],
        runs=runs,
        conditions=list(conditions),
        thresholds=[list(t) for t in thresholds],
    )


@dataclass
class VariantResult:
    variant: str
    recall: dict[str, float]  # threshold label -> fraction (all queries)
    mean_inliers: float
    inliers: int
    dynamic_inliers: int
    dynamic_correspondences: int
    query_keypoints: int
    dynamic_query_keypoints: int
    dynamic_points: int
    points: int
    run_dir: str
    features: str  # the features file the queries were localized with

    def as_dict(self) -> dict:
        return dict(vars(self))


def _localized_features(result) -> tuple[Path, Path, Path, Path]:
    st = result.stages
    feats = st["filter"].outputs["features"] if "filter" in st else st["features"].outputs["features"]
    return (
        Path(feats),
        Path(st["mapping"].outputs["model"]),
        Path(st["query_matches"].outputs["matches"]),
        Path(st["query_pairs"].outputs["pairs"]),
    )


def run_variant(
    dataset: LocalizationDataset, conf, variant: str, masks: Path, pipeline_dir: Path, groups: Sequence[str]
):
    from semloc.io.poses import read_submission
    from semloc.pipeline.localize import retrieved_by_query
    from semloc.pipeline.run import run_pipeline
    from semloc.semantics.dynamic_counts import dynamic_inliers, dynamic_points
    from semloc.semantics.filtering import dynamic_labels

    side, mode = parse_variant(variant)
    # the dynamic-inlier counts read the matches to every retrieved image: no progressive early stop
    vconf = replace(
        conf,
        {"semantics": {"filter": {"side": side, "mode": mode}}, "localization": {"progressive": False, "cascade": ""}},
    )
    result = run_pipeline(dataset, vconf, pipeline_dir)
    feats, model, matches, pairs = _localized_features(result)
    queries = [q.name for q in dataset.queries]
    poses = read_submission(result.poses)
    poses = {q.name: poses[q.name] for q in dataset.queries if q.name in poses}
    counts = dynamic_inliers(
        dataset.queries,
        poses,
        retrieved_by_query(pairs),
        model,
        feats,
        matches,
        masks,
        groups,
        vconf.localization.ransac_max_error,
        vconf.semantics.filter.margin,
    )
    labels = dynamic_labels(feats, masks, groups, queries, vconf.semantics.filter.margin)
    n_dyn_pts, n_pts = dynamic_points(model, masks, groups, vconf.semantics.filter.margin)
    recall = result.metrics.recall.get("all", {}) if result.metrics is not None else {}
    log = [json.loads(line) for line in Path(result.log).read_text().splitlines() if line.strip()]
    return VariantResult(
        variant=variant,
        recall=recall,
        mean_inliers=sum(e["num_inliers"] for e in log) / max(1, len(log)),
        inliers=sum(c.inliers for c in counts),
        dynamic_inliers=sum(c.dynamic_inliers for c in counts),
        dynamic_correspondences=sum(c.dynamic_correspondences for c in counts),
        query_keypoints=int(sum(len(v) for v in labels.values())),
        dynamic_query_keypoints=int(sum(int(v.sum()) for v in labels.values())),
        dynamic_points=n_dyn_pts,
        points=n_pts,
        run_dir=str(result.run_dir),
        features=str(feats),
    )


def compare_filtering(
    dataset: LocalizationDataset,
    conf,
    output_dir: str | Path,
    variants: Sequence[str] = DEFAULT_VARIANTS,
    groups: Sequence[str] | None = None,
    pipeline_dir: str | Path | None = None,
) -> list[VariantResult]:
    """Run every variant; write ``compare.md`` and ``compare.json`` into ``output_dir``. The
    pipeline's stage cache is ``pipeline_dir`` (default ``output_dir/pipeline``)."""
    from semloc.semantics.masks import dataset_masks

    output_dir = Path(output_dir)
    if conf.semantics.segmentation.provider == "none":
        conf = replace(conf, {"semantics": {"segmentation": {"provider": "labels"}}})
    groups = list(groups or conf.semantics.filter.groups)
    masks = dataset_masks(dataset, conf.semantics, output_dir)
    pipeline_dir = Path(pipeline_dir) if pipeline_dir else output_dir / "pipeline"
    results = [run_variant(dataset, conf, v, masks, pipeline_dir, groups) for v in variants]
    atomic_write_text(
        output_dir / "compare.json",
        json.dumps({"groups": groups, "config": to_dict(conf), "variants": [r.as_dict() for r in results]}, indent=1),
    )
    atomic_write_text(output_dir / "compare.md", format_comparison(results))
    return results


def format_comparison(results: Sequence[VariantResult]) -> str:
    labels = list(results[0].recall) if results else []
    head = " / ".join(labels) or "recall"
    lines = [
        f"| filtering | recall [%] ({head}) | mean inliers | inliers on dynamic | dynamic query KPs | "
        "3D points on dynamic |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        recall = " / ".join(f"{100 * r.recall[t]:.1f}" for t in labels) or "-"
        lines.append(
            f"| {r.variant} | {recall} | {r.mean_inliers:.1f} | {r.dynamic_inliers} of {r.inliers} | "
            f"{r.dynamic_query_keypoints} of {r.query_keypoints} | {r.dynamic_points} of {r.points} |"
        )
    return "\n".join(lines) + "\n"
