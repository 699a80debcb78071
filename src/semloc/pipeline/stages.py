"""Stage planning: every stage's output folder is keyed by the hash of its own config and all of
its upstream stages' configs, so runs that differ only downstream share the upstream outputs.

    <output_dir>/<stage>/<hash>/...          outputs of one stage
    <output_dir>/<stage>/<hash>/stage.json   marker written when the stage finished: its key
                                             (config + upstream hashes), outputs and run time

A stage whose marker exists is skipped (its outputs are reused).
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from semloc.config import config_hash, to_dict
from semloc.datasets.base import LocalizationDataset
from semloc.io.atomic import atomic_write_text
from semloc.pipeline.config import PipelineConfig
from semloc.precision import resolved_config

logger = logging.getLogger(__name__)

MARKER = "stage.json"

#: stage names in execution order
STAGE_ORDER = (
    "segmentation",
    "features",
    "filter",
    "reference_pairs",
    "reference_matches",
    "mapping",
    "query_pairs",
    "query_matches",
    "localization",
)


@dataclass
class Stage:
    name: str
    key: dict[str, Any]
    root: Path
    outputs: dict[str, Path] = field(default_factory=dict)
    seconds: float = 0.0
    skipped: bool = False

    @property
    def hash(self) -> str:
        return config_hash(self.key)

    @property
    def dir(self) -> Path:
        return self.root / self.name / self.hash

    def finished(self) -> bool:
        return (self.dir / MARKER).exists()


def _digest(names: list[str]) -> str:
    return hashlib.sha1("\n".join(sorted(names)).encode()).hexdigest()[:12]


def dataset_key(dataset: LocalizationDataset) -> dict[str, str]:
    """What identifies a dataset for caching: its image folder and the names of its images."""
    return {
        "name": dataset.name,
        "image_dir": str(Path(dataset.image_dir).resolve()),
        "references": _digest([r.name for r in dataset.references]),
        "queries": _digest([q.name for q in dataset.queries]),
    }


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


def plan_stages(conf: PipelineConfig, dataset: LocalizationDataset, output_dir: str | Path) -> dict[str, Stage]:
    """The stages ``run_pipeline`` will run for ``conf`` (only those that apply), with their folders."""
    root = Path(output_dir)
    sem = conf.semantics
    ds = dataset_key(dataset)
    stages: dict[str, Stage] = {}

    def add(name: str, key: dict[str, Any]) -> Stage:
        stages[name] = Stage(name, key, root)
        return stages[name]

    seg = None
    if sem.enabled:
        seg = add(
            "segmentation", {"dataset": ds, "segmentation": to_dict(sem.segmentation), "groups": to_dict(sem.groups)}
        )
    masking = (
        {"groups": list(sem.mask_groups), "side": sem.mask_side, "masks": seg.hash}
        if (sem.mask_groups and seg)
        else None
    )
    feats = add("features", {"dataset": ds, "features": resolved_config(conf.features), "masking": masking})
    # the features each side is matched with (filtered_sides); a filtered file holds every image
    # but only filters its side, so an unfiltered side keeps the upstream key
    ref_feats = query_feats = loc_feats = feats
    if sem.filter.side != "none":
        filt = loc_feats = add("filter", {"features": feats.hash, "masks": seg.hash, "filter": to_dict(sem.filter)})
        ref_filtered, query_filtered = filtered_sides(conf)
        ref_feats = filt if ref_filtered else feats
        query_feats = filt if query_filtered else feats
    ref_pairs = add("reference_pairs", {"dataset": ds, "reference_pairs": to_dict(conf.reference_pairs)})
    ref_matches = add(
        "reference_matches",
        {"features": ref_feats.hash, "pairs": ref_pairs.hash, "matching": resolved_config(conf.matching)},
    )
    mapping = add("mapping", {"matches": ref_matches.hash, "mapping": to_dict(conf.mapping)})
    if conf.query_pairs.method == "retrieval":
        qp_key = {"features": feats.hash, "retrieval": to_dict(conf.retrieval)}
    elif conf.query_pairs.method == "poses":
        qp_key = {"dataset": ds, "oracle": to_dict(conf.query_pairs), "num": conf.retrieval.num_loc}
    else:
        qp_key = {"dataset": ds, "exhaustive": True}
    query_pairs = add("query_pairs", qp_key)
    query_matches = add(
        "query_matches",
        {
            "features": query_feats.hash,
            "features_ref": ref_feats.hash,
            "pairs": query_pairs.hash,
            "matching": resolved_config(conf.matching),
        },
    )
    add(
        "localization",
        {
            "model": mapping.hash,
            "matches": query_matches.hash,
            "features": loc_feats.hash,
            "localization": effective_localization(conf),
            "seed": conf.seed,
        },
    )
    return stages


def run_stage(stage: Stage, fn: Callable[[Path], dict[str, Path]]) -> dict[str, Path]:
    """Run ``fn(stage_dir) -> {output name: path}`` unless the stage finished before; record it."""
    marker = stage.dir / MARKER
    if marker.exists():
        info = json.loads(marker.read_text())
        stage.outputs = {k: stage.dir / v for k, v in info["outputs"].items()}
        stage.seconds, stage.skipped = float(info.get("seconds", 0.0)), True
        logger.info("stage %-17s %s: finished before, skipped", stage.name, stage.hash)
        return stage.outputs
    logger.info("stage %-17s %s: running", stage.name, stage.hash)
    stage.dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    outputs = fn(stage.dir)
    stage.seconds = time.perf_counter() - t0
    stage.outputs = {k: Path(v) for k, v in outputs.items()}
    info = {
        "stage": stage.name,
        "hash": stage.hash,
        "key": stage.key,
        "outputs": {k: str(Path(v).relative_to(stage.dir)) for k, v in stage.outputs.items()},
        "seconds": round(stage.seconds, 3),
        "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    atomic_write_text(marker, json.dumps(info, indent=2, default=str) + "\n")
    logger.info("stage %-17s %s: done in %.1f s", stage.name, stage.hash, stage.seconds)
    return stage.outputs
