"""semloc: long-term visual localization with semantic segmentation.

In memory, one photo (docs/api.md)::

    import semloc
    the_map = semloc.Map.load("maps/door")
    features = the_map.extractor(semloc.read_image("new.jpg"))           # Features (arrays)
    matches = {r: the_map.match(features, r) for r in the_map.retrieve(features)}
    result, inliers = semloc.localize_query(features, camera, matches, the_map.model, the_map.loc_conf)

The pipeline steps are plain functions with one argument order — inputs, then config, then output —
and return what they wrote::

    import semloc
    feats = semloc.extract("images/", semloc.extractor_preset("aliked-n16"), "feats.h5")
    matches = semloc.match("pairs.txt", feats, semloc.matcher_preset("lightglue-aliked"), "matches.h5")
    poses = semloc.localize(queries, "model/", feats, matches, "pairs-query.txt", semloc.LocalizationConfig(), "loc/")
    result = semloc.run_pipeline(semloc.load_dataset("data/tiny"), semloc.pipeline_preset("synth-tiny"), "out/")

Names are imported on first use, so ``import semloc`` stays cheap.
"""

from __future__ import annotations

__version__ = "0.2.0"

# glog (pycolmap) must not write log files into the system temp folder: its flags are read from the
# environment when pycolmap loads, so they are set before anything imports it (semloc.io.colmap_logging)
from semloc.io.colmap_logging import configure_environment as _configure_colmap_logging  # noqa: E402

_configure_colmap_logging()

# torch's compile caches likewise: torchvision's import makes the inductor cache folder, by default in
# the system temp folder; it goes under the user's cache folder instead (semloc.runtime.caches)
from semloc.runtime.caches import route_library_caches as _route_library_caches  # noqa: E402

_route_library_caches()

_LAZY = {
    # the in-memory core: arrays in, arrays out
    "read_image": ("semloc.io.images", "read_image"),
    "Features": ("semloc.io.features", "Features"),
    "Camera": ("semloc.geometry", "Camera"),
    "Pose": ("semloc.geometry", "Pose"),
    "build_extractor": ("semloc.features.base", "build_extractor"),
    "build_matcher": ("semloc.matching.base", "build_matcher"),
    "matches_as_pairs": ("semloc.io.matches", "matches0_to_pairs"),
    "localize_query": ("semloc.localization.core", "localize_query"),
    "ReferenceModel": ("semloc.localization.model", "ReferenceModel"),
    "Map": ("semloc.map.api", "Map"),
    "FusedMap": ("semloc.map.api", "FusedMap"),
    # pipeline steps on files
    "extract": ("semloc.features.extract", "extract"),
    "read_features": ("semloc.features.extract", "read_features"),
    "ExtractorConfig": ("semloc.features.base", "ExtractorConfig"),
    "extractor_preset": ("semloc.features.presets", "extractor_preset"),
    "match": ("semloc.matching.match", "match"),
    "MatcherConfig": ("semloc.matching.base", "MatcherConfig"),
    "matcher_preset": ("semloc.matching.presets", "matcher_preset"),
    "load_config": ("semloc.config", "load_config"),
    "read_matches": ("semloc.io.h5", "read_matches"),
    "read_pairs": ("semloc.io.pairs", "read_pairs"),
    "write_pairs": ("semloc.io.pairs", "write_pairs"),
    "localize": ("semloc.pipeline.localize", "localize"),
    "LocalizationConfig": ("semloc.localization.config", "LocalizationConfig"),
    "load_dataset": ("semloc.datasets", "load_dataset"),
    "run_pipeline": ("semloc.pipeline.run", "run_pipeline"),
    "pipeline_preset": ("semloc.pipeline.presets", "pipeline_preset"),
    "PipelineConfig": ("semloc.pipeline.config", "PipelineConfig"),
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'semloc' has no attribute {name!r}")


__all__ = list(_LAZY)
