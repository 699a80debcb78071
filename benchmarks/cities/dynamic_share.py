"""Dynamic share of a rendered city's query keypoints: the share on human / vehicle labels.

    python benchmarks/cities/dynamic_share.py data/cities/crowded [data/cities/busy ...] [--features sift]

Extracts the queries' features with the synth-small pipeline preset's extractor (ALIKED-n16, 1024
keypoints at 640 px; ``--features sift`` for OpenCV SIFT), writes the ground-truth masks (``labels``
provider) and counts the keypoints on the dynamic groups with
:func:`semloc.semantics.filtering.keypoint_statistics` (Eq. 10.1, the thesis's Table 10.10 counts).
Also prints the labelled dynamic pixel area. Work files go under ``<city>/.dynamic-share/``.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np


def measure(root: Path, features: str) -> dict:
    from semloc.config import replace
    from semloc.datasets.synth import load_synth_dataset
    from semloc.features.extract import extract
    from semloc.pipeline.presets import pipeline_preset
    from semloc.semantics.cityscapes import resolve_groups
    from semloc.semantics.config import SegmentationConfig
    from semloc.semantics.filtering import keypoint_statistics
    from semloc.semantics.masks import MaskReader, write_masks
    from semloc.semantics.providers import build_segmenter

    dataset = load_synth_dataset(root)
    names = sorted(q.name for q in dataset.queries)
    conf = pipeline_preset("synth-small").features
    if features == "sift":
        conf = replace(conf, ["model=sift", "variant=", "max_keypoints=1024"])
    work = root / ".dynamic-share"
    work.mkdir(exist_ok=True)
    t0 = time.perf_counter()
    feats = extract(dataset.image_dir, conf, work / f"features-{features}.h5", names=names)
    t1 = time.perf_counter()
    groups = resolve_groups()
    segmenter = build_segmenter(SegmentationConfig(provider="labels"), label_dir=dataset.label_dir)
    masks = write_masks(dataset.image_dir, segmenter, work / "masks.h5", names=names, groups=groups)
    stats = keypoint_statistics(feats, masks, ("human", "vehicle"), names)
    with MaskReader(masks) as reader:
        area = float(np.mean([reader.union(n, ["human", "vehicle"]).mean() for n in names]))
    conditions = sorted({q.condition for q in dataset.queries if getattr(q, "condition", None)})
    return {
        "city": root.name,
        "features": features,
        "queries": stats.images,
        "keypoints": stats.total,
        "dynamic_keypoints": stats.dynamic,
        "dynamic_share_pct": round(100.0 * stats.dynamic / max(stats.total, 1), 2),
        "per_group": stats.per_group,
        "dynamic_area_pct": round(100.0 * area, 2),
        "conditions": conditions,
        "extract_s_per_image": round((t1 - t0) / max(len(names), 1), 3),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("cities", type=Path, nargs="+", help="rendered city folders (semloc synth --output)")
    parser.add_argument("--features", choices=["aliked", "sift"], default="aliked")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    for root in args.cities:
        print(json.dumps(measure(root, args.features)), flush=True)


if __name__ == "__main__":
    main()
