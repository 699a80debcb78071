"""``Map``: a built map opened once (models, features, descriptors), localizing new photos on demand.

    from semloc.map import Map
    m = Map.load("maps/door")
    res = m.localize("new.jpg")                # or an H×W×3 uint8 RGB array, or encoded image bytes
    res.to_dict()                              # the JSON record of `semloc localize`

A localization runs in memory — extract, describe, retrieve, match, PnP-RANSAC — and writes no file;
the map folder is only read. ``Map.localize`` may be called from several threads at once: the models
run inference only, the reference features are read through one locked, cached reader.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import re
import threading
import time
from collections import OrderedDict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from semloc import __version__
from semloc.config import from_dict, read_yaml, to_dict
from semloc.datasets.common import CAMERA_MODEL_PARAMS
from semloc.errors import SemlocError
from semloc.features.base import build_extractor
from semloc.features.extract import features_info
from semloc.features.normalize import METHODS as NORMALIZE_METHODS
from semloc.features.normalize import NormalizeConfig, normalized
from semloc.geometry import Camera, Pose
from semloc.io.exif import ExifInfo, decode_image, default_camera, exif_camera, read_exif
from semloc.io.features import Features, FeaturesFile, as_stored, features_producer, features_to_arrays
from semloc.io.identity import file_sha256
from semloc.io.images import ImageReadError, read_image
from semloc.localization import LocalizationConfig, LocalizedQuery, MatchFn, localize_query, matches_as_pairs
from semloc.localization.config import CAMERA_MODES
from semloc.localization.fusion import Family, StackedModel, family_inliers, localize_fused, stacked_keypoints
from semloc.localization.model import ReferenceModel
from semloc.map.store import (
    CONFIG,
    FEATURES,
    GLOBAL_DIR,
    MODEL_DIR,
    RETRIEVAL_META,
    THUMBNAILS,
    MapError,
    content_hash,
    read_manifest,
    thumbnail_name,
)
from semloc.matching.base import build_matcher
from semloc.pipeline.config import PipelineConfig, cascade_matcher_config
from semloc.pipeline.stages import effective_localization
from semloc.retrieval.index import load_index, pairs_from_index
from semloc.retrieval.retrieve import QueryDescriber, read_global_descriptors, top_k

logger = logging.getLogger(__name__)

#: the name a query's RANSAC seed is keyed by when its name is not a plain relative path
QUERY_KEY = "query"
_SAFE_NAME = re.compile(r"[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*")


def query_key(name: str) -> str:
    """The name a query is localized under: its name when that is a plain relative path (the RANSAC
    seed derives from it, as in ``semloc run``), else :data:`QUERY_KEY`."""
    if _SAFE_NAME.fullmatch(name) and ".." not in name.split("/"):
        return name
    return QUERY_KEY


#: ``camera_source`` of a record: given intrinsics, EXIF or the default field of view used as they are,
#: or an EXIF focal length refined / a focal length estimated with the pose (``camera_mode``)
CAMERA_SOURCES = ("exif", "given", "default-fov", "refined", "estimated")


class IntrinsicsError(SemlocError, ValueError):
    """Given intrinsics are malformed or do not fit the photo; the message names the field."""


@dataclass
class LocalizationResult:
    """One localized photo: the JSON record of ``semloc localize`` and ``POST /localize``.

    ``qvec`` (w, x, y, z) and ``tvec`` map world to camera; ``center`` is the camera centre in world
    coordinates. ``camera`` is the camera used (COLMAP model and parameters, upright image pixels; its
    focal length and radial term as estimated with the pose when they were) and ``camera_source``
    where it came from (``given`` | ``exif`` | ``default-fov`` as they were, ``refined`` an EXIF
    focal length refined, ``estimated`` a focal length estimated without one; see ``camera_mode``);
    ``focal_length`` is the camera's focal length (pixels). ``position_uncertainty`` (map units) and
    ``rotation_uncertainty_deg`` are one standard deviation along the worst-determined axis of the
    pose covariance (:mod:`semloc.localization.uncertainty`); ``confidence`` is the calibrated
    probability that the pose is within (0.5 m, 5°) (:mod:`semloc.localization.confidence`; 0 without
    a pose). ``success`` needs enough inliers, uncertainties below the map's thresholds and, for an
    estimated focal length, one in the plausible range. ``inliers`` are the
    query keypoints of the accepted pose's RANSAC inliers ``[[x, y], ...]`` in image pixels (pixel
    centres at integer coordinates, upright image). ``timings`` are seconds per step. On failure ``success`` is false, the pose fields are
    None and ``reason`` says why.
    """

    name: str
    success: bool
    qvec: list[float] | None = None
    tvec: list[float] | None = None
    center: list[float] | None = None
    camera: dict[str, Any] = field(default_factory=dict)
    camera_source: str = ""
    camera_rule: str = ""
    camera_mode: str = ""
    focal_length: float | None = None
    position_uncertainty: float | None = None
    rotation_uncertainty_deg: float | None = None
    position_uncertainty_ratio: float | None = None
    confidence: float | None = 0.0
    image_size: list[int] = field(default_factory=list)
    num_keypoints: int = 0
    #: query keypoints dropped inside person boxes (``Map.people_filter``; 0 when no filter is set)
    num_dropped_people: int = 0
    num_matches: int = 0
    num_correspondences: int = 0
    num_inliers: int = 0
    retrieved: list[str] = field(default_factory=list)
    #: the retrieved images that were matched (all of them, or with localization.progressive the
    #: first ones in rank order until the early-stop rule passed)
    matched: list[str] = field(default_factory=list)
    #: the matcher whose matches gave the pose (the map's, or the cheap one of localization.cascade)
    matcher: str = ""
    #: localization.cascade: accepted (the cheap matcher's pose passed the early-stop rule) | escalated
    #: (it did not: the map's matcher ran); "" = no cascade. cascade_matched: what the cheap one matched
    cascade: str = ""
    cascade_matched: list[str] = field(default_factory=list)
    #: localization.rerank: the retrieved images in the order the cheap matcher's PnP inliers gave
    reranked: list[str] = field(default_factory=list)
    #: normalize: what was done to the photo before extraction (clahe | gamma; "" = nothing)
    normalized: str = ""
    #: feature fusion (:class:`FusedMap`): the accepted pose's RANSAC inliers per feature family,
    #: e.g. {"aliked": 212, "sift": 57}; {} = one family
    fused: dict[str, int] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    reason: str = ""
    inliers: list[list[float]] = field(default_factory=list)
    seed: int = 0
    map: str = ""

    @property
    def pose(self) -> Pose | None:
        if self.qvec is None or self.tvec is None:
            return None
        return Pose.from_qt(self.qvec, self.tvec)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict())


def camera_dict(cam: Camera) -> dict[str, Any]:
    return {"model": cam.model, "width": cam.width, "height": cam.height, "params": [float(p) for p in cam.params]}


def parse_intrinsics(data: dict[str, Any] | Camera, width: int, height: int, where: str = "intrinsics") -> Camera:
    """``{model, width, height, params}`` (COLMAP model and parameter order; width/height default to the
    photo's) → :class:`Camera`; a one-line :class:`IntrinsicsError` when it does not fit a photo of
    ``width``×``height`` (EXIF orientation applied)."""
    if isinstance(data, Camera):
        cam = data
    else:
        if not isinstance(data, dict):
            raise IntrinsicsError(
                f"{where}: expected an object {{model, width, height, params}}, got {type(data).__name__}"
            )
        unknown = set(data) - {"model", "width", "height", "params"}
        if unknown:
            raise IntrinsicsError(f"{where}: unknown field(s) {sorted(unknown)}; use model, width, height, params")
        model = str(data.get("model", "")).upper()
        if model not in CAMERA_MODEL_PARAMS:
            raise IntrinsicsError(
                f"{where}.model: {data.get('model')!r} is not one of {', '.join(CAMERA_MODEL_PARAMS)}"
            )
        params = data.get("params")
        if not isinstance(params, list | tuple) or len(params) != CAMERA_MODEL_PARAMS[model]:
            raise IntrinsicsError(f"{where}.params: {model} takes {CAMERA_MODEL_PARAMS[model]} numbers, got {params!r}")
        try:
            values = [float(p) for p in params]
            w, h = int(data.get("width", width)), int(data.get("height", height))
        except (TypeError, ValueError):
            raise IntrinsicsError(f"{where}: params, width and height must be numbers") from None
        if not all(math.isfinite(v) for v in values) or values[0] <= 0:
            raise IntrinsicsError(f"{where}.params: non-finite or non-positive focal length in {values}")
        cam = Camera(model, w, h, np.array(values))
    if (cam.width, cam.height) != (width, height):
        raise IntrinsicsError(
            f"{where}: camera is {cam.width}x{cam.height} but the photo is {width}x{height} (EXIF orientation applied)"
        )
    return cam


def _load_image(image: Any) -> tuple[np.ndarray, ExifInfo | None, str]:
    """(upright float32 H×W×3 in [0, 1], EXIF or None, default name) of a path, bytes or an array."""
    if isinstance(image, str | Path):
        path = Path(image)
        arr = read_image(path)
        return arr, read_exif(path), path.name
    if isinstance(image, bytes | bytearray | memoryview):
        rgb, info = decode_image(bytes(image))
        return rgb.astype(np.float32) / 255.0, info, "upload"
    if isinstance(image, np.ndarray):
        if image.ndim == 2:
            image = np.repeat(image[..., None], 3, axis=2)
        if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] < 1 or image.shape[1] < 1:
            raise ImageReadError("<array>", f"expected an H×W×3 RGB array, got shape {image.shape}")
        if image.dtype == np.uint8:
            arr = image.astype(np.float32) / 255.0
        else:
            arr = np.clip(image.astype(np.float32), 0.0, 1.0)
        return np.ascontiguousarray(arr), None, "array"
    raise TypeError(f"localize() takes a path, image bytes or an H×W×3 array, got {type(image).__name__}")


def _check_made_by(path: Path, made_by: str) -> None:
    """A map of this format from this or an earlier semloc loads (the format version, checked by
    :func:`read_manifest`, says what the folder holds); one from a newer semloc may hold what this
    one cannot read: a one-line error."""
    from packaging.version import InvalidVersion, Version

    try:
        newer = Version(made_by) > Version(__version__)
    except InvalidVersion:
        raise MapError(f"{path}: the manifest's semloc_version {made_by!r} is not a version; rebuild the map") from None
    if newer:
        raise MapError(
            f"{path}: map made by semloc {made_by}, newer than this semloc {__version__}; upgrade semloc "
            "or rebuild the map with this one (semloc map build ... --overwrite)"
        )


def _drop_people(people: Any, image: np.ndarray, feats: Features) -> tuple[Features, int]:
    """A photo's features without the keypoints inside its person boxes (``--filter people``)."""
    arrays, dropped = people(image, features_to_arrays(feats, as_half=False))
    return Features(arrays["keypoints"], arrays["scores"], arrays["descriptors"].T, feats.image_size), dropped


def _timed_match(the_map: Map, feats: Features, cheap: bool, spent: list[float]) -> MatchFn:
    """``the_map.match`` of a photo's ``feats`` (the cheap matcher if ``cheap``) as a match function;
    the seconds it takes are added to ``spent[0]`` (lapped as ``matching``)."""

    def match_fn(query: str, reference: str) -> np.ndarray:
        t0 = time.perf_counter()
        try:
            return the_map.match(feats, reference, cheap=cheap)
        finally:
            spent[0] += time.perf_counter() - t0

    return match_fn


@dataclass
class _Photo:
    """A photo being localized: the decoded image, its camera, the settings and the open record."""

    image: np.ndarray
    name: str
    camera: Camera
    source: str
    conf: LocalizationConfig
    result: LocalizationResult
    clock: _Clock


class _Clock:
    """Seconds per step of one localization (``timings``)."""

    def __init__(self) -> None:
        self.start = self.last = time.perf_counter()
        self.timings: dict[str, float] = {}

    def lap(self, step: str, excluding: tuple[str, float] | None = None) -> None:
        """Time since the last lap as ``step``; ``excluding=(other, seconds)`` books that part of it
        as ``other`` instead."""
        now = time.perf_counter()
        spent = now - self.last
        if excluding is not None:
            self.timings[excluding[0]] = round(excluding[1], 4)
            spent -= excluding[1]
        self.timings[step] = round(spent, 4)
        self.last = now

    def finish(self) -> dict[str, float]:
        return {**self.timings, "total": round(time.perf_counter() - self.start, 4)}


def _fill(result: LocalizationResult, located: LocalizedQuery, keypoints: np.ndarray) -> None:
    """Copy a localization's statistics, camera, uncertainty, pose and inlier keypoints into the record."""
    res, inliers = located
    result.camera_source = res.camera_source or result.camera_source
    if res.camera_params:
        result.camera = {**result.camera, "params": [float(v) for v in res.camera_params]}
        result.focal_length = round(float(res.camera_params[0]), 3)
    result.position_uncertainty = res.position_uncertainty
    result.rotation_uncertainty_deg = res.rotation_uncertainty_deg
    result.position_uncertainty_ratio = res.position_uncertainty_ratio
    result.matched = list(res.matched)
    result.matcher, result.cascade, result.cascade_matched = res.matcher, res.cascade, list(res.cascade_matched)
    result.reranked = list(res.reranked)
    result.seed = res.seed
    result.num_matches = res.num_matches
    result.num_correspondences = res.num_correspondences
    result.num_inliers = res.num_inliers
    if res.fallback:
        result.reason = res.reason
        return
    pose = res.pose
    result.success = True
    result.confidence = res.confidence
    result.qvec = [float(v) for v in pose.qvec]
    result.tvec = [float(v) for v in pose.t]
    result.center = [float(v) for v in pose.center]
    pts = np.asarray(keypoints, np.float64)[np.unique(inliers.keypoint)]
    result.inliers = [[round(float(x), 2), round(float(y), 2)] for x, y in pts]


class ReferenceFeatures:
    """The map's reference features, read through one open file and kept in a bounded LRU cache;
    safe to use from several threads (one lock around the file and the cache)."""

    def __init__(self, path: Path, cache_size: int = 256):
        self._file = FeaturesFile(path)
        self._cache: OrderedDict[str, Features] = OrderedDict()
        self._size = cache_size
        self._lock = threading.Lock()

    def __call__(self, name: str) -> Features:
        with self._lock:
            if name in self._cache:
                self._cache.move_to_end(name)
                return self._cache[name]
            feats = self._file.read(name)
            self._cache[name] = feats
            if len(self._cache) > self._size:
                self._cache.popitem(last=False)
            return feats

    def close(self) -> None:
        with self._lock:
            self._file.close()


class Map:
    """A map folder opened for localization (see :mod:`semloc.map.store` for the layout)."""

    def __init__(self, path: Path, manifest: dict[str, Any], conf: PipelineConfig):
        self.path = path
        self.manifest = manifest
        self.conf = conf
        self.features_path = path / FEATURES
        self.global_dir = path / GLOBAL_DIR
        self.retrieval_meta = json.loads((self.global_dir / RETRIEVAL_META).read_text())
        if conf.retrieval.method == "checkpoint":
            conf.retrieval = dataclasses.replace(conf.retrieval, checkpoint=str(self._retrieval_checkpoint()))
        self.model = ReferenceModel(path / MODEL_DIR)
        self.reference_names = sorted(self.model.ids)
        self.reference_descriptors = read_global_descriptors(
            self.global_dir / str(self.retrieval_meta["global_descriptors"]), self.reference_names
        )
        self.loc_conf = from_dict(LocalizationConfig, effective_localization(conf))
        # the map's retrieval index (maps built before it existed rank with a plain top-k)
        index_name = self.retrieval_meta.get("index")
        self.index = (
            load_index(self.global_dir / str(index_name), expect_ntotal=len(self.reference_names))
            if index_name
            else None
        )
        #: drops the query keypoints on people (semloc.semantics.people.PeopleFilter), set by --filter people
        self.people_filter: Any = None
        stored = features_info(self.features_path)
        try:
            self.extractor = build_extractor(conf.features)
            self.matcher = build_matcher(conf.matching)
            cheap_conf = cascade_matcher_config(conf)  # localization.cascade: the cheap matcher first
            self.cascade_matcher = build_matcher(cheap_conf) if cheap_conf is not None else None
            self.describer = QueryDescriber(conf.retrieval, self.retrieval_meta, self.global_dir)
        except (OSError, KeyError, ValueError, RuntimeError) as err:
            raise MapError(f"{path}: cannot load the map's feature model {conf.features.model}: {err}") from None
        # the store's own identity rule (features_producer), less the precision it ran in: features
        # made in bf16 on another CPU still match this machine's float32 ones
        info = json.loads(json.dumps(self.extractor.info(), default=str))
        want, have = ({k: v for k, v in features_producer(i).items() if k != "precision"} for i in (info, stored))
        if want != have:
            raise MapError(
                f"{path}: features.h5 was made with another feature model ({stored.get('extractor')} "
                f"{stored.get('variant', '')}) than the map's config ({info['extractor']} {info['variant']}); rebuild the map"
            )
        for matcher in (self.matcher, self.cascade_matcher):
            if matcher is not None:
                matcher.check(stored)
                matcher.load()  # now, once: not by the first of several concurrent localizations
        self.reference_features = ReferenceFeatures(self.features_path)

    def _retrieval_checkpoint(self) -> Path:
        """The global-descriptor checkpoint new photos are described with: the map's own copy (checked
        against its hash), or, in maps built before maps kept one, the file the build used, refused when
        its size or time differs from what the references were described with."""
        name = self.retrieval_meta.get("checkpoint_file")
        if name:
            kept = self.global_dir / str(name)
            if not kept.is_file():
                raise MapError(f"{self.path}: incomplete map, {GLOBAL_DIR}/{name} is missing")
            if file_sha256(kept) != self.retrieval_meta.get("checkpoint_sha256"):
                raise MapError(f"{kept}: the retrieval checkpoint differs from the one the map was built with")
            return kept
        built = self.retrieval_meta.get("checkpoint") or {}
        source = Path(str(built.get("path") or self.conf.retrieval.checkpoint))
        if not source.is_file():
            raise MapError(f"{self.path}: the map's retrieval checkpoint {source} is not found (rebuild the map)")
        st = source.stat()
        if [st.st_size, int(st.st_mtime)] != [built.get("size"), built.get("mtime")]:
            raise MapError(
                f"{self.path}: the retrieval checkpoint {source} changed since the map was built (rebuild the map)"
            )
        return source

    @classmethod
    def load(cls, path: str | Path, device: str | None = None) -> Map:
        """Open a map: checks its manifest (format, semloc version, feature model) and loads the
        feature extractor, matcher, 3D model and reference descriptors once."""
        path = Path(path)
        manifest = read_manifest(path)
        _check_made_by(path, str(manifest.get("semloc_version", "")))
        for name in (CONFIG, FEATURES, MODEL_DIR, GLOBAL_DIR + "/" + RETRIEVAL_META):
            if not (path / name).exists():
                raise MapError(f"{path}: incomplete map, {name} is missing")
        data = read_yaml(path / CONFIG)
        if device:
            for section in ("features", "matching", "retrieval"):
                data.setdefault(section, {})["device"] = device
        try:
            conf = from_dict(PipelineConfig, data)
        except (SemlocError, ValueError, TypeError) as err:
            raise MapError(f"{path / CONFIG}: {err}") from None
        mf = manifest.get("features", {})
        if mf.get("model") != conf.features.model or mf.get("variant", "") != conf.features.variant:
            raise MapError(
                f"{path}: manifest feature model {mf.get('model')} {mf.get('variant', '')} differs from "
                f"config.yaml ({conf.features.model} {conf.features.variant})"
            )
        return cls(path, manifest, conf)

    # -- for the web page -------------------------------------------------------------------------

    def reference_cameras(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """(name, camera centre xyz, world → camera rotation R) of every reference image, by name."""
        out = []
        for name in self.reference_names:
            pose = self.model.pose(name)
            out.append((name, pose.center, pose.R))
        return out

    def points_xyz(self) -> np.ndarray:
        """(N, 3) world coordinates of the map's 3D points."""
        pts = self.model.rec.points3D
        if not len(pts):
            return np.zeros((0, 3))
        return np.stack([np.asarray(p.xyz) for p in pts.values()])

    def thumbnail(self, name: str) -> Path | None:
        """The thumbnail JPEG of reference ``name`` (None if it has none)."""
        if name not in self.model:
            return None
        path = self.path / THUMBNAILS / thumbnail_name(name)
        return path if path.is_file() else None

    def verify(self) -> bool:
        """Whether the folder's content still hashes to the manifest's ``content_hash``."""
        return content_hash(self.path) == self.manifest.get("content_hash")

    # -- localization ----------------------------------------------------------------------------

    def camera_for(
        self, width: int, height: int, intrinsics: dict[str, Any] | Camera | None, exif: ExifInfo | None
    ) -> tuple[Camera, str, str]:
        """(camera, source, rule): given intrinsics, else EXIF, else the default field of view."""
        if intrinsics is not None:
            return parse_intrinsics(intrinsics, width, height), "given", ""
        if exif is not None:
            found = exif_camera(exif, width, height)
            if found is not None:
                return found[0], "exif", found[1]
        return default_camera(width, height), "default-fov", "focal = 1.2 x longest side"

    def localization_config(self, camera_mode: str | None = None) -> LocalizationConfig:
        """The map's localization settings, with ``camera_mode`` (fixed | refine | estimate) if given."""
        if camera_mode is None or camera_mode == self.loc_conf.camera_mode:
            return self.loc_conf
        if camera_mode not in CAMERA_MODES:
            raise SemlocError(f"camera_mode: {camera_mode!r} is not one of {', '.join(CAMERA_MODES)}")
        return dataclasses.replace(self.loc_conf, camera_mode=camera_mode)

    def normalize_config(self, normalize: str | NormalizeConfig | None = None) -> NormalizeConfig:
        """The map's photo normalization, with another method (none | clahe | gamma | auto) or config if given."""
        if normalize is None:
            return self.conf.normalize
        if isinstance(normalize, NormalizeConfig):
            return normalize
        if normalize not in NORMALIZE_METHODS:
            raise SemlocError(f"normalize: {normalize!r} is not one of {', '.join(NORMALIZE_METHODS)}")
        return dataclasses.replace(self.conf.normalize, method=normalize)

    def localize(
        self,
        image: Any,
        intrinsics: dict[str, Any] | Camera | None = None,
        name: str | None = None,
        camera_mode: str | None = None,
        normalize: str | NormalizeConfig | None = None,
    ) -> LocalizationResult:
        """Localize one photo (path, encoded bytes or H×W×3 RGB array) against the map, in memory.
        ``camera_mode`` (fixed | refine | estimate; default the map's ``localization.camera_mode``):
        what is estimated of a camera that was not given (see :class:`LocalizationConfig`).
        ``normalize`` (none | clahe | gamma | auto, or a whole config; default the map's
        ``normalize``): what is done to the photo before extraction (:mod:`semloc.features.normalize`).
        Thread-safe: several photos may be localized at once."""
        photo = self._begin(image, intrinsics, name, camera_mode)
        feats = self.photo_features(photo, self.normalize_config(normalize))
        photo.clock.lap("features")
        result = photo.result
        if len(feats) == 0:
            result.reason = "no keypoints detected in the photo"
        else:
            result.retrieved = self.retrieve(feats)
            photo.clock.lap("retrieval")
            located = self._match_and_localize(
                query_key(photo.name), feats, (photo.camera, photo.source), result.retrieved, photo.clock, photo.conf
            )
            _fill(result, located, feats.keypoints)
        result.timings = photo.clock.finish()
        return result

    def _begin(
        self, image: Any, intrinsics: dict[str, Any] | Camera | None, name: str | None, camera_mode: str | None
    ) -> _Photo:
        """Decode a photo, choose its camera and open its record (the first steps of a localization)."""
        clock = _Clock()
        loc_conf = self.localization_config(camera_mode)
        arr, exif, default_name = _load_image(image)
        h, w = arr.shape[:2]
        name = name or default_name
        camera, source, rule = self.camera_for(w, h, intrinsics, exif)
        if source == "default-fov":
            if loc_conf.camera_mode == "estimate":
                logger.info("%s: no intrinsics given and none in EXIF; estimating the focal length", name)
            else:
                logger.warning(
                    "%s: no intrinsics given and none in EXIF; starting from the default field of view", name
                )
        clock.lap("decode")
        result = LocalizationResult(
            name=name,
            success=False,
            camera=camera_dict(camera),
            camera_source=source,
            camera_rule=rule,
            camera_mode=loc_conf.camera_mode,
            focal_length=round(float(camera.params[0]), 3),
            image_size=[int(w), int(h)],
            map=str(self.manifest.get("content_hash", "")),
        )
        return _Photo(arr, name, camera, source, loc_conf, result, clock)

    def photo_features(self, photo: _Photo, norm_conf: NormalizeConfig) -> Features:
        """A photo's features with the map's extractor, after its normalization and without the
        keypoints on people (``people_filter``); counted in its record."""
        seen, method = normalized(photo.image, norm_conf)
        photo.result.normalized = "" if method == "none" else method
        feats = as_stored(self.extractor(seen), self.conf.features.as_half)
        photo.result.num_keypoints += len(feats)
        if self.people_filter is not None:
            feats, dropped = _drop_people(self.people_filter, photo.image, feats)
            photo.result.num_dropped_people += dropped
        return feats

    def retrieve(self, feats: Features) -> list[str]:
        """The map images most similar to a photo's features, best first (``retrieval.num_loc``)."""
        desc = self.describer(feats.descriptors, feats.scores)
        k = min(self.conf.retrieval.num_loc, len(self.reference_names))
        # rank every reference (top_k skips a reference named like the query: rank under a neutral key)
        query = desc[None].astype(np.float32)
        if self.index is not None:
            ranked = pairs_from_index(self.index, query, k, [""], self.reference_names)
        else:
            ranked = top_k(query, self.reference_descriptors, k, [""], self.reference_names)
        return [r for _, r in ranked]

    def match(self, feats: Features, reference: str, cheap: bool = False) -> np.ndarray:
        """(K, 2) matches (photo keypoint, reference keypoint) of a photo's features to a map image,
        with the map's matcher or (``cheap``) the cheap one of ``localization.cascade``."""
        matcher = self.cascade_matcher if cheap else self.matcher
        if matcher is None:
            raise MapError(f"{self.path}: the map has no localization.cascade matcher")
        m0, _ = matcher(feats, self.reference_features(reference))
        return matches_as_pairs(m0)

    def _match_and_localize(
        self,
        key: str,
        feats: Features,
        camera_and_source: tuple[Camera, str],
        retrieved: list[str],
        clock: _Clock,
        loc_conf: LocalizationConfig,
    ) -> LocalizedQuery:
        """Match the retrieved images (all, or with ``localization.progressive`` in rank order until
        the early-stop rule passes; with ``localization.cascade`` the cheap matcher first) and
        localize; the matching time (both matchers) is lapped on its own."""
        spent = [0.0]
        camera, source = camera_and_source

        def timed(cheap: bool) -> MatchFn:
            return _timed_match(self, feats, cheap, spent)

        common: dict[str, Any] = {"name": key, "seed": self.conf.seed, "camera_source": source}
        if loc_conf.progressive:
            cheap = timed(True) if self.cascade_matcher is not None else None  # built iff localization.cascade
            located = localize_query(
                feats, camera, timed(False), self.model, loc_conf, retrieved=retrieved, cascade=cheap, **common
            )
        else:
            matches = {r: timed(False)(key, r) for r in retrieved}
            located = localize_query(feats, camera, matches, self.model, loc_conf, **common)
        clock.lap("pose", excluding=("matching", spent[0]))
        names = (self.matcher.name, self.cascade_matcher.name if self.cascade_matcher is not None else "")
        located.result.matcher = names[1] if located.result.cascade == "accepted" else names[0]
        return located

    def info(self) -> dict[str, Any]:
        """The manifest plus what is checked at load time (for ``semloc map info``)."""
        return {**self.manifest, "path": str(self.path), "config": to_dict(self.conf)}


#: reference poses of fused maps agree within this (camera centres, map units; rotations, radians)
FUSED_POSE_TOLERANCE = 1e-6


class FusedMap:
    """Maps of the same reference images and poses, each built with its own features (e.g. one with
    the default ALIKED + LightGlue and one with ``--set features.preset=sift``), localizing a photo
    with every family's 2D–3D correspondences in one PnP-RANSAC (:mod:`semloc.localization.fusion`).

        fused = FusedMap.load(["maps/door", "maps/door-sift"])
        res = fused.localize("night.jpg")         # res.fused: inliers per feature family

    The first map leads: its retrieval ranks the references, its localization and normalization
    settings apply (``localization.cascade`` only when every map has a cheap matcher) and its camera
    rules; every map extracts the photo with its own model and matches the retrieved images with its
    own matcher. A family that finds no keypoint in a photo (SIFT on a dark one) takes no part in its
    pose (``fused`` gives it 0 inliers). Thread-safe like :class:`Map`.
    """

    def __init__(self, maps: list[Map]):
        if len(maps) < 2:
            raise MapError("FusedMap: needs two maps or more (a single map localizes with Map.localize)")
        lead = maps[0]
        for other in maps[1:]:
            if other.reference_names != lead.reference_names:
                missing = sorted(set(lead.reference_names) ^ set(other.reference_names))
                raise MapError(
                    f"{other.path}: not the reference images of {lead.path} ({len(missing)} differ, e.g. {missing[0]}); "
                    "fused maps are built from the same images and poses"
                )
            for name in lead.reference_names:
                a, b = lead.model.pose(name), other.model.pose(name)
                if (
                    np.abs(a.center - b.center).max() > FUSED_POSE_TOLERANCE * max(1.0, np.abs(a.center).max())
                    or np.abs(a.R - b.R).max() > FUSED_POSE_TOLERANCE
                ):
                    raise MapError(
                        f"{other.path}: reference {name} has another pose than in {lead.path}; "
                        "fused maps need the same known poses (map build --poses or --colmap)"
                    )
        self.maps = maps
        self.path = lead.path
        self.manifest = lead.manifest
        self.model = StackedModel([m.model for m in maps])
        labels = [m.conf.features.model for m in maps]
        self.families = [label if labels.count(label) == 1 else f"{label}-{i}" for i, label in enumerate(labels)]

    # -- what the service and the pictures read: the lead map's ------------------------------------

    @property
    def reference_names(self) -> list[str]:
        return self.maps[0].reference_names

    def reference_cameras(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        return self.maps[0].reference_cameras()

    def points_xyz(self) -> np.ndarray:
        """The 3D points of every family's model."""
        return np.concatenate([m.points_xyz() for m in self.maps])

    def thumbnail(self, name: str) -> Path | None:
        return self.maps[0].thumbnail(name)

    def verify(self) -> bool:
        return all(m.verify() for m in self.maps)

    def info(self) -> dict[str, Any]:
        return {**self.maps[0].info(), "fused": [m.info() for m in self.maps[1:]]}

    @property
    def people_filter(self) -> Any:
        """The person filter of every map (``--filter people``): set once, used by each family."""
        return self.maps[0].people_filter

    @people_filter.setter
    def people_filter(self, people: Any) -> None:
        for m in self.maps:
            m.people_filter = people

    @classmethod
    def load(cls, paths: list[str | Path], device: str | None = None) -> FusedMap:
        """Open every map (:meth:`Map.load`) and check that they share their reference images and poses."""
        return cls([Map.load(p, device) for p in paths])

    def localize(
        self,
        image: Any,
        intrinsics: dict[str, Any] | Camera | None = None,
        name: str | None = None,
        camera_mode: str | None = None,
        normalize: str | NormalizeConfig | None = None,
    ) -> LocalizationResult:
        """Localize one photo with every map's features in one PnP (arguments as :meth:`Map.localize`)."""
        lead = self.maps[0]
        photo = lead._begin(image, intrinsics, name, camera_mode)
        norm_conf = lead.normalize_config(normalize)
        feats = [m.photo_features(photo, norm_conf) for m in self.maps]
        photo.clock.lap("features")
        result = photo.result
        if len(feats[0]) == 0:
            result.reason = f"no {self.families[0]} keypoints detected in the photo"
            result.timings = photo.clock.finish()
            return result
        result.retrieved = lead.retrieve(feats[0])
        photo.clock.lap("retrieval")
        spent = [0.0]
        conf = photo.conf
        with_cascade = all(m.cascade_matcher is not None for m in self.maps)
        if conf.cascade and not with_cascade:
            conf = dataclasses.replace(conf, cascade="", rerank=False)
        # a family without keypoints in this photo (SIFT on a dark one) takes no part: the others localize it
        used = [i for i, f in enumerate(feats) if len(f)]
        families = [
            Family(
                self.families[i],
                feats[i],
                _timed_match(self.maps[i], feats[i], False, spent),
                self.maps[i].model,
                cascade=_timed_match(self.maps[i], feats[i], True, spent) if conf.cascade else None,
            )
            for i in used
        ]
        located = localize_fused(
            families,
            photo.camera,
            conf,
            name=query_key(photo.name),
            retrieved=result.retrieved,
            seed=lead.conf.seed,
            camera_source=photo.source,
            model=self.model if len(used) == len(self.maps) else None,
        )
        photo.clock.lap("pose", excluding=("matching", spent[0]))
        cheap = located.result.cascade == "accepted"
        located.result.matcher = "+".join(
            (m.cascade_matcher.name if cheap and m.cascade_matcher is not None else m.matcher.name)
            for m in (self.maps[i] for i in used)
        )
        _fill(result, located, stacked_keypoints(families))
        if result.success:
            result.fused = {label: 0 for label in self.families} | family_inliers(located, families)
        result.timings = photo.clock.finish()
        return result
