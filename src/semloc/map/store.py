"""The on-disk layout of a persistent map, its manifest and content hash.

::

    MAP/
      manifest.json        what the map is (see docs/ownplace.md); written last
      config.yaml          the resolved pipeline config the map was built with (and localizes with)
      model/               COLMAP binary model: cameras.bin, images.bin, points3D.bin (semloc's triangulation)
      features.h5          local features of every reference image (keypoints index the model's 2D points)
      global/              retrieval: vocabulary-*.npz, global-*.h5 (+ pca-*.npz), retrieval.json
      references.txt       reference poses, ``name qw qx qy qz tx ty tz`` (world → camera)
      stats.json           model statistics (points, track length, reprojection error)
      thumbnails/NAME.jpg  reference photos, longest side 320 px (for the web page)

The content hash is the SHA-256 over every file but ``manifest.json`` (relative path, size and bytes,
in sorted path order); ``semloc map info`` recomputes it to tell whether a map was modified.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from semloc.errors import SemlocError

MANIFEST = "manifest.json"
CONFIG = "config.yaml"
MODEL_DIR = "model"
FEATURES = "features.h5"
GLOBAL_DIR = "global"
RETRIEVAL_META = "retrieval.json"
REFERENCES = "references.txt"
STATS = "stats.json"
THUMBNAILS = "thumbnails"
MAP_FORMAT = "semloc-map"
MAP_FORMAT_VERSION = 1


class MapError(SemlocError, ValueError):
    """A map folder is missing, incomplete, from another semloc version or feature model; or a
    build would overwrite one. The message is one line naming the folder."""


def content_hash(root: str | Path) -> str:
    """``sha256:<hex>`` over every file under ``root`` except the manifest (see module doc)."""
    root = Path(root)
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        rel = path.relative_to(root).as_posix()
        if rel == MANIFEST:
            continue
        digest.update(f"{rel}\0{path.stat().st_size}\0".encode())
        with open(path, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                digest.update(chunk)
        digest.update(b"\0")
    return "sha256:" + digest.hexdigest()


def read_manifest(root: str | Path) -> dict[str, Any]:
    """The manifest of a map folder; a one-line :class:`MapError` when there is none or it is unreadable."""
    root = Path(root)
    if not root.is_dir():
        raise MapError(f"map folder not found: {root}")
    path = root / MANIFEST
    if not path.exists():
        raise MapError(f"{root} is not a semloc map (no {MANIFEST}; an interrupted build leaves none)")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise MapError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != MAP_FORMAT:
        raise MapError(f"{path}: not a semloc map manifest (format is not {MAP_FORMAT!r})")
    if int(manifest.get("format_version", 0)) != MAP_FORMAT_VERSION:
        raise MapError(
            f"{path}: map format version {manifest.get('format_version')} is not {MAP_FORMAT_VERSION}; rebuild the map"
        )
    return manifest


def thumbnail_name(image_name: str) -> str:
    """Where the thumbnail of reference ``image_name`` lives under ``thumbnails/`` (always .jpg)."""
    return str(Path(image_name).with_suffix(".jpg").as_posix())
