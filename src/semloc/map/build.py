"""``build_map``: a user's photos (+ COLMAP model, poses file, or nothing) → one self-contained map folder.

The stages are semloc's own: :func:`semloc.features.extract.extract`, :func:`semloc.pairs.make_pairs`,
:func:`semloc.matching.match.match`, :func:`semloc.reconstruction.build_model` (triangulation from the
given poses, or incremental SfM) and :func:`semloc.retrieval.retrieve` (the references' global
descriptors). The map is assembled in a hidden sibling folder and renamed into place at the end, so
an interrupted build never leaves a half-written map (nor destroys the old one with ``overwrite``).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from PIL import Image, ImageOps

from semloc import __version__
from semloc.config import config_hash, save_yaml, to_dict
from semloc.datasets.base import ImageRecord, LocalizationDataset
from semloc.datasets.colmap import load_colmap
from semloc.datasets.images import load_images
from semloc.features.base import extractor_key
from semloc.features.extract import extract
from semloc.geometry import Pose
from semloc.io.atomic import atomic_write_text
from semloc.io.h5 import H5Store, read_attrs, read_entry, remove_store
from semloc.io.identity import file_stamp
from semloc.io.poses import write_submission
from semloc.map.store import (
    CONFIG,
    FEATURES,
    GLOBAL_DIR,
    MANIFEST,
    MAP_FORMAT,
    MAP_FORMAT_VERSION,
    MODEL_DIR,
    REFERENCES,
    RETRIEVAL_META,
    STATS,
    THUMBNAILS,
    MapError,
    content_hash,
    thumbnail_name,
)
from semloc.matching.base import MATCHERS, matcher_key
from semloc.matching.guided import pose_geometry
from semloc.matching.match import match
from semloc.pairs import make_pairs, pairs_exhaustive
from semloc.pipeline.config import PipelineConfig
from semloc.pipeline.presets import build_pipeline_config
from semloc.pipeline.stages import DatasetFingerprint
from semloc.reconstruction import build_model
from semloc.retrieval import RetrievalConfig, retrieve
from semloc.semantics.people import filter_map_features

logger = logging.getLogger(__name__)

SOURCE_KINDS = ("colmap", "poses", "sfm")
#: SfM matches every pair up to this many photos, beyond it each photo's retrieved neighbours
SFM_EXHAUSTIVE_MAX = 60
THUMBNAIL_SIZE = 320


@dataclass
class MapSource:
    """Where the reference poses come from: a COLMAP model, a poses file (+ cameras), or SfM."""

    kind: str
    model: Path | None = None
    poses: Path | None = None
    cameras: Path | None = None

    def __post_init__(self) -> None:
        if self.kind not in SOURCE_KINDS:
            raise MapError(f"map source must be one of {', '.join(SOURCE_KINDS)}, got {self.kind!r}")
        if self.kind == "colmap" and self.model is None:
            raise MapError("a colmap map source needs the model folder")
        if self.kind == "poses" and self.poses is None:
            raise MapError("a poses map source needs the poses file")

    def read(self, images: Path) -> LocalizationDataset:
        """The references (with poses and cameras; without poses for SfM)."""
        if self.kind == "colmap":
            assert self.model is not None
            return load_colmap(images, self.model)
        return load_images(images, self.poses if self.kind == "poses" else None, self.cameras)

    def describe(self) -> dict[str, Any]:
        out: dict[str, Any] = {"kind": self.kind}
        for key in ("model", "poses", "cameras"):
            value = getattr(self, key)
            if value is not None:
                out[key] = str(Path(value).resolve())
        return out


def map_config(preset: str | Path = "default", overrides: list[str] | None = None, sfm: bool = False) -> PipelineConfig:
    """The pipeline config of a map: ``default`` ← ``preset`` (name or YAML) ← ``--set`` overrides;
    with ``sfm``, ``mapping.method`` becomes ``sfm``."""
    conf = build_pipeline_config(str(preset), list(overrides or []))
    if sfm:
        conf.mapping.method = "sfm"
    return conf


def _key(*parts: Any) -> str:
    return config_hash(json.loads(json.dumps(parts, default=str)))


def _copy_features(src: Path, names: list[str], dst: Path) -> Path:
    """The entries ``names`` of features file ``src`` into a new features file ``dst`` (same attributes)."""
    with H5Store(dst, attrs=read_attrs(src)) as store:
        for name in names:
            store.put(name, read_entry(src, name))
    return dst


def _thumbnails(images: Path, names: list[str], out: Path) -> None:
    for name in names:
        dst = out / thumbnail_name(name)
        dst.parent.mkdir(parents=True, exist_ok=True)
        with Image.open(images / name) as img:
            thumb = ImageOps.exif_transpose(img).convert("RGB")
            thumb.thumbnail((THUMBNAIL_SIZE, THUMBNAIL_SIZE))
            thumb.save(dst, quality=80)


def _reference_pairs(refs: list[ImageRecord], conf: PipelineConfig, features: Path, work: Path) -> Path:
    names = [r.name for r in refs]
    if conf.mapping.method != "sfm":
        return make_pairs(refs, conf.reference_pairs, work / "pairs-ref.txt")
    if len(names) <= SFM_EXHAUSTIVE_MAX:
        return pairs_exhaustive(names, work / "pairs-ref.txt")
    # no poses: each photo's most similar photos by global descriptor
    rconf = RetrievalConfig(**{**to_dict(conf.retrieval), "num_loc": conf.reference_pairs.num_pairs})
    return retrieve(features, names, names, rconf, work / "sfm-pairs")


def _model_poses(model_dir: Path) -> dict[str, Pose]:
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    return {im.name: Pose.from_pycolmap(im.cam_from_world()) for im in rec.images.values() if im.has_pose}


def _retrieval_meta(global_dir: Path) -> dict[str, Any]:
    metas = sorted(global_dir.glob("pairs-query-*.json"))
    if len(metas) != 1:
        raise RuntimeError(f"{global_dir}: expected one retrieval record, found {len(metas)}")
    meta = json.loads(metas[0].read_text())
    # the (empty) pairs file of a reference-only retrieval run is of no use in a map
    (global_dir / meta["pairs"]).unlink(missing_ok=True)
    metas[0].rename(global_dir / RETRIEVAL_META)
    return meta


def _cached_stores(
    image_dir: Path, names: list[str], conf: PipelineConfig, work: Path, geometry_key: str = ""
) -> tuple[Path, Path]:
    """(features file holding ``names``, matches file) in the build's work or ``--cache`` folder.

    Both files are keyed by the semloc version, the image folder and the extractor / matcher identity,
    not by which photos a build uses, so builds over subsets or supersets of a folder share them (each
    entry is computed once). A sidecar records every photo's size and mtime when its features were
    made; if a photo changed since, both files are discarded and rebuilt (features and the matches
    made from them would be stale). ``geometry_key``: for a matcher guided by the reference poses,
    a fingerprint of those poses (its matches depend on them).
    """
    feats_key = _key(__version__, str(image_dir.resolve()), extractor_key(conf.features))
    features = work / f"features-{feats_key}.h5"
    matches = work / f"matches-{_key(feats_key, matcher_key(conf.matching), geometry_key)}.h5"
    stamps_path = work / f"features-{feats_key}.stamps.json"
    stamps: dict[str, Any] = json.loads(stamps_path.read_text()) if stamps_path.exists() else {}
    current = {n: file_stamp(image_dir / n) or [] for n in names}
    changed = sorted(n for n in names if n in stamps and stamps[n] != current[n])
    if changed or (features.exists() and not stamps_path.exists()):
        logger.warning(
            "%s: %d photo(s) changed since their features were cached (first: %s); discarding the cache",
            work,
            len(changed),
            changed[0] if changed else "?",
        )
        remove_store(features)
        remove_store(matches)
        stamps = {}
    extract(image_dir, conf.features, features, names=names, strict=True)
    stamps.update(current)
    atomic_write_text(stamps_path, json.dumps(stamps, indent=0, sort_keys=True) + "\n")
    return features, matches


def build_map(
    images: str | Path,
    source: MapSource | LocalizationDataset,
    output: str | Path,
    preset: str | Path = "default",
    overwrite: bool = False,
    *,
    overrides: list[str] | None = None,
    cache_dir: str | Path | None = None,
    people: Any = None,
) -> Path:
    """Build a map folder at ``output`` from the photos in ``images`` and their ``source`` of poses.

    ``preset``: a packaged pipeline preset name or a YAML file (features, matcher, pairs, mapping,
    retrieval and localization settings, stored with the map). ``overrides``: ``key=value`` strings
    as ``--set``. ``cache_dir``: keep features and matches there (keyed by config and image folder)
    so later builds over the same photos reuse them. ``people``: a
    :class:`semloc.semantics.people.PeopleFilter` that drops the references' keypoints on people before
    matching (the map keeps the filtered features). An existing ``output`` is refused unless
    ``overwrite``; it is replaced only once the new map is complete. Returns ``output``.
    """
    t0 = time.perf_counter()
    images, output = Path(images), Path(output)
    if output.exists() and not overwrite:
        raise MapError(f"{output} exists; pass --overwrite (overwrite=True) to replace it")
    if output.exists() and not (output / MANIFEST).exists() and any(output.iterdir()):
        raise MapError(f"{output} exists and is not a semloc map; refusing to replace it")
    dataset = source.read(images) if isinstance(source, MapSource) else source
    sfm = isinstance(source, MapSource) and source.kind == "sfm"
    conf = map_config(preset, overrides, sfm=sfm)
    refs = sorted(dataset.references, key=lambda r: r.name)
    if len(refs) < 2:
        raise MapError(f"{images}: a map needs at least 2 reference photos, got {len(refs)}")
    names = [r.name for r in refs]
    image_dir = Path(dataset.image_dir)

    output.parent.mkdir(parents=True, exist_ok=True)
    staging = output.parent / f".{output.name}.building-{os.getpid()}"
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir()
    work = Path(cache_dir) if cache_dir is not None else staging / ".work"
    work.mkdir(parents=True, exist_ok=True)
    try:
        # a matcher guided by the known poses (epipolar band) gets them, and its matches are keyed by them
        guided = bool(MATCHERS.get(conf.matching.model).uses_geometry) and all(r.pose is not None for r in refs)
        geometry = pose_geometry(refs) if guided else None
        geometry_key = _key(DatasetFingerprint(dataset).part("references")) if guided else ""
        feats_all, matches_path = _cached_stores(image_dir, names, conf, work, geometry_key)
        if people is not None:  # filtered features get their own file and their own matches
            feats_all, matches_path = filter_map_features(feats_all, matches_path, image_dir, names, people)
        map_features = _copy_features(feats_all, names, staging / FEATURES)
        # pairs depend on the references themselves (names, cameras, poses: semloc.pipeline.stages)
        pairs_key = _key(
            __version__,
            DatasetFingerprint(dataset).part("references"),
            to_dict(conf.reference_pairs),
            conf.mapping.method,
        )
        pairs = _reference_pairs(refs, conf, map_features, work / f"pairs-{pairs_key}")
        matches = match(pairs, feats_all, conf.matching, matches_path, geometry=geometry)
        mapping_dir = staging / ".mapping"
        model_dir = build_model(
            refs, image_dir, map_features, matches, pairs, conf.mapping, mapping_dir, seed=conf.mapping.seed
        )
        model_dir.rename(staging / MODEL_DIR)
        (mapping_dir / "stats.json").rename(staging / STATS)
        shutil.rmtree(mapping_dir)
        poses = _model_poses(staging / MODEL_DIR)
        registered = sorted(poses)
        if len(registered) < 2:
            raise MapError(
                f"{images}: only {len(registered)} photo(s) ended up in the model; nothing to localize against"
            )
        write_submission(staging / REFERENCES, poses, name_style="full")
        retrieve(staging / FEATURES, registered, [], conf.retrieval, staging / GLOBAL_DIR)
        retrieval_meta = _retrieval_meta(staging / GLOBAL_DIR)
        _thumbnails(image_dir, registered, staging / THUMBNAILS)
        save_yaml(conf, staging / CONFIG)
        if cache_dir is None:
            shutil.rmtree(work)
        for lock in staging.rglob("*.lock"):
            lock.unlink()
        stats = json.loads((staging / STATS).read_text())
        sources: dict[str, int] = {}
        for name in names:
            src = dataset.meta.get("camera_sources", {}).get(name, "unknown")
            sources[src] = sources.get(src, 0) + 1
        manifest = {
            "format": MAP_FORMAT,
            "format_version": MAP_FORMAT_VERSION,
            "semloc_version": __version__,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "name": output.name,
            "source": {
                **(source.describe() if isinstance(source, MapSource) else {"kind": "dataset"}),
                "images": str(image_dir.resolve()),
            },
            "gauge": "free" if conf.mapping.method == "sfm" else "given",
            "gauge_note": (
                "structure-from-motion: scale, position and orientation of the world frame are arbitrary"
                if conf.mapping.method == "sfm"
                else "the world frame and scale of the given reference poses"
            ),
            "preset": str(preset),
            "people_filter": people.conf if people is not None else None,
            "features": {
                "model": conf.features.model,
                "variant": conf.features.variant,
                "max_keypoints": conf.features.max_keypoints,
                "resize_max": conf.features.resize_max,
            },
            "matcher": {"model": conf.matching.model, "features": conf.matching.features},
            "retrieval": {
                "method": conf.retrieval.method,
                "num_loc": conf.retrieval.num_loc,
                "num_clusters": conf.retrieval.num_clusters,
                "vocabulary": retrieval_meta.get("vocabulary"),
                "global_descriptors": retrieval_meta.get("global_descriptors"),
                "index": retrieval_meta.get("index"),
                "descriptor_dim": retrieval_meta.get("descriptor_dim"),
            },
            "mapping": {"method": conf.mapping.method, "seed": conf.mapping.seed},
            "num_images": len(names),
            "num_registered_images": len(registered),
            "num_points3D": int(stats.get("num_points3D", 0)),
            "model_stats": stats,
            "camera_sources": sources,
            "build_seconds": round(time.perf_counter() - t0, 2),
        }
        manifest["content_hash"] = content_hash(staging)
        atomic_write_text(staging / MANIFEST, json.dumps(manifest, indent=2, default=str) + "\n")
        if output.exists():
            old = output.parent / f".{output.name}.old-{os.getpid()}"
            output.rename(old)
            staging.rename(output)
            shutil.rmtree(old)
        else:
            staging.rename(output)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    logger.info(
        "map %s: %d/%d images, %d points, %.1f s",
        output,
        manifest["num_registered_images"],
        manifest["num_images"],
        manifest["num_points3D"],
        manifest["build_seconds"],
    )
    return output
