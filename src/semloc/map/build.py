"""``build_map``: a user's photos (+ COLMAP model, poses file, or nothing) → one self-contained map folder.

A map is the pipeline's stage table (:data:`semloc.pipeline.stages.STAGES`) run by the one orchestrator
(:func:`semloc.pipeline.run.run_stages`) on a references-only view of the photos: features, reference
pairs, reference matches and mapping (triangulation from the given poses, or SfM), plus a
retrieval-index stage (:data:`RETRIEVAL_INDEX`: the references' global descriptors). The stages run in
the ``--cache`` folder (or a temporary one) with the table's keys, so builds over the same photos reuse
finished stages, and builds over subsets of one folder extract each photo once. Their outputs are then
packed into the map folder, assembled in a hidden sibling folder and renamed into place at the end, so
an interrupted build never leaves a half-written map (nor destroys the old one with ``overwrite``).
"""

from __future__ import annotations

import dataclasses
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
from semloc.config import save_yaml, to_dict
from semloc.datasets.base import LocalizationDataset
from semloc.datasets.colmap import load_colmap
from semloc.datasets.images import load_images
from semloc.features.base import extractor_key
from semloc.geometry import Pose
from semloc.io.atomic import atomic_write_bytes, atomic_write_text
from semloc.io.identity import file_sha256, file_stamp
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
from semloc.matching.base import matcher_key
from semloc.pipeline.config import PipelineConfig
from semloc.pipeline.presets import build_pipeline_config
from semloc.pipeline.run import run_stages
from semloc.pipeline.stages import STAGES, Stage, StageRun, StageSpec, plan_stages
from semloc.retrieval import retrieve
from semloc.semantics.config import SemanticsConfig

logger = logging.getLogger(__name__)

SOURCE_KINDS = ("colmap", "poses", "sfm")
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


def _thumbnails(images: Path, names: list[str], out: Path) -> None:
    for name in names:
        dst = out / thumbnail_name(name)
        dst.parent.mkdir(parents=True, exist_ok=True)
        with Image.open(images / name) as img:
            thumb = ImageOps.exif_transpose(img).convert("RGB")
            thumb.thumbnail((THUMBNAIL_SIZE, THUMBNAIL_SIZE))
            thumb.save(dst, quality=80)


def _model_poses(model_dir: Path) -> dict[str, Pose]:
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    return {im.name: Pose.from_pycolmap(im.cam_from_world()) for im in rec.images.values() if im.has_pose}


# -- the map's stage table: the pipeline's reference side + a retrieval index -------------------------


def _retrieval_index(run: StageRun) -> dict[str, Path]:
    """Global descriptors (and vocabulary) of the references the model registered, with their record
    as ``retrieval.json``: the map's ``global/`` folder."""
    out = run.dir / GLOBAL_DIR
    registered = sorted(_model_poses(run.input("model")))
    retrieve(run.input("features"), registered, [], run.conf.retrieval, out, images=run.dataset.image_dir)
    metas = sorted(out.glob("pairs-query-*.json"))
    if len(metas) != 1:
        raise RuntimeError(f"{out}: expected one retrieval record, found {len(metas)}")
    meta = json.loads(metas[0].read_text())
    # the (empty) pairs file of a reference-only retrieval run is of no use in a map
    (out / meta["pairs"]).unlink(missing_ok=True)
    if run.conf.retrieval.method == "checkpoint":
        meta.update(_keep_checkpoint(Path(run.conf.retrieval.checkpoint), out))
    atomic_write_text(out / RETRIEVAL_META, json.dumps(meta, indent=1, sort_keys=True) + "\n")
    metas[0].unlink()
    return {"global": out, "meta": out / RETRIEVAL_META}


def _keep_checkpoint(path: Path, out: Path) -> dict[str, str]:
    """A copy of the retrieval checkpoint the references were described with, in the map's ``global/``
    under a name with its content hash: the map describes new photos with this copy, whatever later
    happens to the file it was built from (and the map folder can move)."""
    digest = file_sha256(path)
    name = f"checkpoint-{digest[:16]}{path.suffix}"
    if not (out / name).exists():
        atomic_write_bytes(out / name, path.read_bytes())
    return {"checkpoint_file": name, "checkpoint_sha256": digest}


#: the map's retrieval-index stage (the query side of ``semloc run`` retrieves at localization time)
RETRIEVAL_INDEX = StageSpec(
    "retrieval_index",
    _retrieval_index,
    config=lambda c: {"retrieval": to_dict(c.retrieval), "checkpoint": file_stamp(c.retrieval.checkpoint)},
    outputs=("global", "meta"),
    inputs=lambda c: {"features": "features.features", "model": "mapping.model"},
    help="global descriptors of the registered references (retrieval), the map's retrieval index",
)

#: the rows of :data:`STAGES` a map is made of (no query side; segmentation and filter only with a
#: reference-side drop filter, e.g. ``--filter people``)
MAP_ROWS = ("segmentation", "features", "filter", "reference_pairs", "reference_matches", "mapping")
#: ``semloc map build``'s stage table
MAP_STAGES: tuple[StageSpec, ...] = (*(s for s in STAGES if s.name in MAP_ROWS), RETRIEVAL_INDEX)


def references_view(dataset: LocalizationDataset) -> LocalizationDataset:
    """The dataset a map is built from: its references (sorted by name), no queries."""
    refs = sorted(dataset.references, key=lambda r: r.name)
    return dataclasses.replace(dataset, references=refs, queries=[])


def stage_config(conf: PipelineConfig) -> PipelineConfig:
    """The config the map's stages run with: ``conf`` with only a reference-side drop filter kept of
    ``semantics`` (the map keeps the filtered features, e.g. ``--filter people``); image masking and
    weight mode are not applied to a map (said in a warning)."""
    sem = conf.semantics
    if not sem.enabled:
        return conf
    filt = sem.filter
    if filt.side in ("reference", "both") and filt.mode == "drop" and not sem.mask_groups:
        if filt.side == "both":
            logger.info("map build: the filter applies to the map's reference photos (query side: semloc localize)")
        return dataclasses.replace(
            conf, semantics=dataclasses.replace(sem, filter=dataclasses.replace(filt, side="reference"))
        )
    logger.warning(
        "map build: semantics.* other than a reference-side drop filter is not applied to a map "
        "(its features are unmasked and unfiltered)"
    )
    return dataclasses.replace(conf, semantics=SemanticsConfig())


def with_people_filter(conf: PipelineConfig, people: Any) -> PipelineConfig:
    """``conf`` with the references' keypoints on people dropped before matching (``--filter people``):
    the ``people`` segmentation provider with ``people``'s detector settings and a reference-side drop
    filter of the human group."""
    seg = dataclasses.replace(
        conf.semantics.segmentation,
        provider="people",
        people_detector=people.conf["detector"],
        people_threshold=float(people.conf["threshold"]),
        people_shrink=float(people.conf["shrink"]),
    )
    filt = dataclasses.replace(conf.semantics.filter, groups=["human"], side="reference", mode="drop")
    return dataclasses.replace(conf, semantics=dataclasses.replace(conf.semantics, segmentation=seg, filter=filt))


def plan_map(
    dataset: LocalizationDataset, conf: PipelineConfig, root: Path, table: tuple[StageSpec, ...] = MAP_STAGES
) -> dict[str, Stage]:
    """The map's stages (``table``, default :data:`MAP_STAGES`) planned on the references-only view
    of ``dataset`` in ``root``, with their keys; run them with :func:`semloc.pipeline.run.run_stages`
    and :func:`stage_config`."""
    return plan_stages(stage_config(conf), references_view(dataset), root, table)


def plugin_keys(conf: PipelineConfig) -> dict[str, Any]:
    """The plug-in keys a map records (the same ones its stages' keys and its stores' producers hold)."""
    return {"features": extractor_key(conf.features), "matcher": matcher_key(conf.matching)}


def _warn_old_cache(root: Path) -> None:
    old = sorted(root.glob("features-*.stamps.json"))
    if old:
        logger.warning(
            "%s: %d cache file set(s) of the previous map-build layout (features-*.h5, matches-*.h5, "
            "*.stamps.json) are no longer read: their photos are extracted again into %s/features/; delete them",
            root,
            len(old),
            root,
        )


# -- packing the stages' outputs into a map folder ----------------------------------------------------


def _check_output(output: Path, overwrite: bool) -> None:
    if output.exists() and not overwrite:
        raise MapError(f"{output} exists; pass --overwrite (overwrite=True) to replace it")
    if output.exists() and not (output / MANIFEST).exists() and any(output.iterdir()):
        raise MapError(f"{output} exists and is not a semloc map; refusing to replace it")


def _pack(stages: dict[str, Stage], image_dir: Path, conf: PipelineConfig, staging: Path) -> list[str]:
    """The stages' outputs copied into the map layout (:mod:`semloc.map.store`); returns the names of
    the registered references."""
    out = {name: stage.outputs for name, stage in stages.items()}
    # the features the model was triangulated with: the filtered ones when a filter ran
    shutil.copyfile((out.get("filter") or out["features"])["features"], staging / FEATURES)
    shutil.copytree(out["mapping"]["model"], staging / MODEL_DIR)
    shutil.copyfile(out["mapping"]["stats"], staging / STATS)
    shutil.copytree(out["retrieval_index"]["global"], staging / GLOBAL_DIR, ignore=shutil.ignore_patterns("*.lock"))
    poses = _model_poses(staging / MODEL_DIR)
    registered = sorted(poses)
    if len(registered) < 2:
        raise MapError(
            f"{image_dir}: only {len(registered)} photo(s) ended up in the model; nothing to localize against"
        )
    write_submission(staging / REFERENCES, poses, name_style="full")
    _thumbnails(image_dir, registered, staging / THUMBNAILS)
    save_yaml(conf, staging / CONFIG)
    return registered


def _manifest(
    output: Path,
    source: MapSource | LocalizationDataset,
    dataset: LocalizationDataset,
    conf: PipelineConfig,
    preset: str | Path,
    stages: dict[str, Stage],
    staging: Path,
) -> dict[str, Any]:
    """The map's manifest (docs/ownplace.md), less its build time and content hash."""
    sfm = conf.mapping.method == "sfm"
    stats = json.loads((staging / STATS).read_text())
    retrieval_meta = json.loads((staging / GLOBAL_DIR / RETRIEVAL_META).read_text())
    sources: dict[str, int] = {}
    for ref in dataset.references:
        src = dataset.meta.get("camera_sources", {}).get(ref.name, "unknown")
        sources[src] = sources.get(src, 0) + 1
    return {
        "format": MAP_FORMAT,
        "format_version": MAP_FORMAT_VERSION,
        "semloc_version": __version__,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "name": output.name,
        "source": {
            **(source.describe() if isinstance(source, MapSource) else {"kind": "dataset"}),
            "images": str(Path(dataset.image_dir).resolve()),
        },
        "gauge": "free" if sfm else "given",
        "gauge_note": (
            "structure-from-motion: scale, position and orientation of the world frame are arbitrary"
            if sfm
            else "the world frame and scale of the given reference poses"
        ),
        "preset": str(preset),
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
            **{k: retrieval_meta.get(k) for k in ("vocabulary", "global_descriptors", "descriptor_dim", "index")},
        },
        "mapping": {"method": conf.mapping.method, "seed": conf.mapping.seed},
        "people_filter": _people_filter(conf),
        "keys": {**plugin_keys(conf), "stages": {name: stage.hash for name, stage in stages.items()}},
        "num_images": len(dataset.references),
        "num_registered_images": len(_model_poses(staging / MODEL_DIR)),
        "num_points3D": int(stats.get("num_points3D", 0)),
        "model_stats": stats,
        "camera_sources": sources,
    }


def _people_filter(conf: PipelineConfig) -> dict[str, Any] | None:
    """The person detector settings of a map whose references' keypoints on people were dropped."""
    seg = conf.semantics.segmentation
    if seg.provider != "people" or conf.semantics.filter.side == "none":
        return None
    return {"detector": seg.people_detector, "threshold": seg.people_threshold, "shrink": seg.people_shrink}


def _move_into_place(staging: Path, output: Path) -> None:
    if output.exists():
        old = output.parent / f".{output.name}.old-{os.getpid()}"
        output.rename(old)
        staging.rename(output)
        shutil.rmtree(old)
    else:
        staging.rename(output)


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
    as ``--set``. ``cache_dir``: the stage table's folder (see the module doc), kept so that later
    builds over the same photos reuse finished stages; a changed photo changes the stage keys. An
    existing ``output`` is refused unless ``overwrite``; it is replaced only once the new map is
    complete. ``people``: a :class:`semloc.semantics.people.PeopleFilter` whose detector finds the
    people in the reference photos; their keypoints are dropped before matching and the map keeps the
    filtered features (:func:`with_people_filter`). Returns ``output``.
    """
    t0 = time.perf_counter()
    images, output = Path(images), Path(output)
    _check_output(output, overwrite)
    dataset = references_view(source.read(images) if isinstance(source, MapSource) else source)
    conf = map_config(preset, overrides, sfm=isinstance(source, MapSource) and source.kind == "sfm")
    if people is not None:
        conf = with_people_filter(conf, people)
    if len(dataset.references) < 2:
        raise MapError(f"{images}: a map needs at least 2 reference photos, got {len(dataset.references)}")
    output.parent.mkdir(parents=True, exist_ok=True)
    staging = output.parent / f".{output.name}.building-{os.getpid()}"
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir()
    root = Path(cache_dir) if cache_dir is not None else staging / ".work"
    root.mkdir(parents=True, exist_ok=True)
    try:
        _warn_old_cache(root)
        run_conf = stage_config(conf)
        stages = plan_map(dataset, run_conf, root)
        run_stages(stages, dataset, run_conf, root)
        _pack(stages, Path(dataset.image_dir), conf, staging)
        manifest = _manifest(output, source, dataset, conf, preset, stages, staging)
        if cache_dir is None:
            shutil.rmtree(root)
        manifest["build_seconds"] = round(time.perf_counter() - t0, 2)
        manifest["content_hash"] = content_hash(staging)
        atomic_write_text(staging / MANIFEST, json.dumps(manifest, indent=2, default=str) + "\n")
        _move_into_place(staging, output)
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
