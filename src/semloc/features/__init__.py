"""Local feature extraction: the extractor interface, models (one module each) and presets.

from semloc.features import extract, extractor_preset, read_features
path = extract("images/", extractor_preset("aliked-n16"), "features.h5")
feats = read_features(path, "img1.jpg")           # keypoints, scores, descriptors (N×D), image_size
"""

from semloc.features.base import EXTRACTORS, Extractor, ExtractorConfig, Features, build_extractor, extractor_key
from semloc.features.extract import extract, features_info, read_features
from semloc.features.presets import EXTRACTOR_PRESETS, extractor_preset

__all__ = [
    "EXTRACTORS",
    "EXTRACTOR_PRESETS",
    "Extractor",
    "ExtractorConfig",
    "Features",
    "build_extractor",
    "extract",
    "extractor_key",
    "extractor_preset",
    "features_info",
    "read_features",
]
