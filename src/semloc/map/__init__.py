"""Persistent maps of a user's own place: build once (:func:`build_map`), localize new photos on
demand (:meth:`Map.localize`). Layout and manifest: :mod:`semloc.map.store`, docs/ownplace.md."""

from semloc.map.api import FusedMap, IntrinsicsError, LocalizationResult, Map, camera_dict, parse_intrinsics
from semloc.map.build import MapSource, build_map, map_config
from semloc.map.store import MapError, content_hash, read_manifest

__all__ = [
    "FusedMap",
    "IntrinsicsError",
    "LocalizationResult",
    "Map",
    "MapError",
    "MapSource",
    "build_map",
    "camera_dict",
    "content_hash",
    "map_config",
    "parse_intrinsics",
    "read_manifest",
]
