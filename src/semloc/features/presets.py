"""Named extractor presets (``semloc extract --list``). Each is a set of ExtractorConfig overrides."""

from __future__ import annotations

from semloc.config import ConfigError, deep_merge, from_dict, register_presets
from semloc.features.base import ExtractorConfig

EXTRACTOR_PRESETS: dict[str, dict] = {
    "aliked-n16": {
        "model": "aliked",
        "variant": "aliked-n16",
        "max_keypoints": 2048,
        "resize_max": 1024,
        "nms_radius": 4,
    },
    "aliked-n16-640": {
        "model": "aliked",
        "variant": "aliked-n16",
        "max_keypoints": 1024,
        "resize_max": 640,
        "nms_radius": 4,
    },
    "aliked-n16-1024": {
        "model": "aliked",
        "variant": "aliked-n16",
        "max_keypoints": 4096,
        "resize_max": 1024,
        "nms_radius": 4,
    },
    "aliked-n32": {
        "model": "aliked",
        "variant": "aliked-n32",
        "max_keypoints": 2048,
        "resize_max": 1024,
        "nms_radius": 4,
    },
    "aliked-t16": {
        "model": "aliked",
        "variant": "aliked-t16",
        "max_keypoints": 2048,
        "resize_max": 1024,
        "nms_radius": 4,
    },
    "disk": {"model": "disk", "max_keypoints": 2048, "resize_max": 1024, "remove_borders": 0, "nms_radius": 2},
    "xfeat": {"model": "xfeat", "max_keypoints": 2048, "resize_max": 1024, "remove_borders": 0, "nms_radius": 2},
    "sift": {"model": "sift", "max_keypoints": 4096, "resize_max": 1600, "grayscale": True, "remove_borders": 0},
    # SuperPoint: hloc's "superpoint_aachen" settings; weights are a checkpoint the user names
    "superpoint": {
        "model": "superpoint",
        "max_keypoints": 4096,
        "nms_radius": 3,
        "detection_threshold": 0.005,
        "resize_max": 1024,
        "grayscale": True,
    },
    "superpoint-max": {
        "model": "superpoint",
        "max_keypoints": 4096,
        "nms_radius": 3,
        "detection_threshold": 0.005,
        "resize_max": 1600,
        "resize_force": True,
        "grayscale": True,
    },
    # semloc's own CPU-trained SuperPoint (packaged weights, docs/superpoint.md); its heatmap is
    # sparser than the public model's, hence the lower threshold
    "superpoint-semloc": {
        "model": "superpoint",
        "variant": "semloc",
        "max_keypoints": 4096,
        "nms_radius": 3,
        "detection_threshold": 0.001,
        "resize_max": 1024,
        "grayscale": True,
    },
    "superpoint-semloc-masked": {
        "model": "superpoint",
        "variant": "semloc-masked",
        "max_keypoints": 4096,
        "nms_radius": 3,
        "detection_threshold": 0.001,
        "resize_max": 1024,
        "grayscale": True,
    },
    "superpoint-semloc-pseudo-filtered": {
        "model": "superpoint",
        "variant": "semloc-pseudo-filtered",
        "max_keypoints": 4096,
        "nms_radius": 3,
        "detection_threshold": 0.001,
        "resize_max": 1024,
        "grayscale": True,
    },
}

register_presets(ExtractorConfig, EXTRACTOR_PRESETS)

#: research variants of thesis Chapter 9 (semantic SuperPoint training, docs/superpoint.md): shipped
#: so the experiments can be reproduced, but trained on a short CPU budget and weaker than the main
#: presets; they are not held to the foundation's matching bar
EXPERIMENTAL_PRESETS: frozenset[str] = frozenset({"superpoint-semloc-masked", "superpoint-semloc-pseudo-filtered"})

#: the matcher each extractor preset is meant to be used with
NATURAL_MATCHER: dict[str, str] = {
    "aliked-n16": "lightglue-aliked",
    "aliked-n16-640": "lightglue-aliked",
    "aliked-n16-1024": "lightglue-aliked",
    "aliked-n32": "lightglue-aliked",
    "aliked-t16": "nn-mutual",  # 64-D descriptors: no LightGlue weights
    "disk": "lightglue-disk",
    "xfeat": "lighterglue",
    "sift": "nn-ratio",
    "superpoint": "superglue",
    "superpoint-max": "superglue",
    "superpoint-semloc": "sinkhorn",
    "superpoint-semloc-masked": "sinkhorn",
    "superpoint-semloc-pseudo-filtered": "sinkhorn",
}


def extractor_preset(name: str, overrides: dict | None = None) -> ExtractorConfig:
    if name not in EXTRACTOR_PRESETS:
        raise ConfigError(f"unknown extractor preset '{name}'; available: {', '.join(sorted(EXTRACTOR_PRESETS))}")
    return from_dict(ExtractorConfig, deep_merge(EXTRACTOR_PRESETS[name], overrides or {}))
