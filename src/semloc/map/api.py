"""``Map``: a built map opened once (models, features, descriptors), localizing new photos on demand.

    from semloc.map import Map
    m = Map.load("maps/door")
    res = m.localize("new.jpg")                # or an H×W×3 uint8 RGB array, or encoded image bytes
    res.to_dict()                              # the JSON record of `semloc localize`

A localization writes its query features and matches into a private temporary folder that is removed
afterwards; the map folder is only read. One localization runs at a time per ``Map`` (a lock): the
models are not shared between threads.
"""

from __future__ import annotations

import json
import logging
import math
import re
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from semloc import __version__
from semloc.config import from_dict, read_yaml, to_dict
from semloc.datasets.base import ImageRecord
from semloc.datasets.common import CAMERA_MODEL_PARAMS
from semloc.errors import SemlocError
from semloc.features.base import build_extractor
from semloc.features.extract import features_info, features_to_arrays
from semloc.geometry import Camera, Pose
from semloc.io.exif import ExifInfo, decode_image, default_camera, exif_camera, read_exif
from semloc.io.h5 import H5Store
from semloc.io.images import ImageReadError, read_image
from semloc.localization import LocalizationConfig, localize_query
from semloc.localization.localize import gather_correspondences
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
from semloc.matching.match import match
from semloc.pipeline.config import PipelineConfig
from semloc.pipeline.progressive import OnDemandMatcher
from semloc.pipeline.stages import effective_localization
from semloc.reconstruction.database import COLMAP_PIXEL_OFFSET
from semloc.retrieval.retrieve import describe_new_image, read_global_descriptors, top_k

logger = logging.getLogger(__name__)

#: the key a query is stored under in its temporary files when its name is not a plain relative path
QUERY_KEY = "query"
_SAFE_NAME = re.compile(r"[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*")


def query_key(name: str) -> str:
    """The key of a query in its temporary files: its name when that is a plain relative path (the
    RANSAC seed derives from it, as in ``semloc run``), else :data:`QUERY_KEY`."""
    if _SAFE_NAME.fullmatch(name) and ".." not in name.split("/"):
        return name
    return QUERY_KEY


CAMERA_SOURCES = ("exif", "given", "default-fov")


class IntrinsicsError(SemlocError, ValueError):
    """Given intrinsics are malformed or do not fit the photo; the message names the field."""


@dataclass
class LocalizationResult:
    """One localized photo: the JSON record of ``semloc localize`` and ``POST /localize``.

    ``qvec`` (w, x, y, z) and ``tvec`` map world to camera; ``center`` is the camera centre in world
    coordinates. ``camera`` is the camera used (COLMAP model and parameters, upright image pixels) and
    ``camera_source`` where it came from (``exif`` | ``given`` | ``default-fov``). ``inliers`` are the
    inlier keypoints ``[[x, y], ...]`` in image pixels (pixel centres at integer coordinates, upright
    image). ``timings`` are seconds per step. On failure ``success`` is false, the pose fields are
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


class Map:
    """A map folder opened for localization (see :mod:`semloc.map.store` for the layout)."""

    def __init__(self, path: Path, manifest: dict[str, Any], conf: PipelineConfig):
        self.path = path
        self.manifest = manifest
        self.conf = conf
        self.features_path = path / FEATURES
        self.global_dir = path / GLOBAL_DIR
        self.retrieval_meta = json.loads((self.global_dir / RETRIEVAL_META).read_text())
        self.model = ReferenceModel(path / MODEL_DIR)
        self.reference_names = sorted(self.model.ids)
        self.reference_descriptors = read_global_descriptors(
            self.global_dir / str(self.retrieval_meta["global_descriptors"]), self.reference_names
        )
        self.loc_conf = from_dict(LocalizationConfig, effective_localization(conf))
        self._lock = threading.Lock()
        #: drops the query keypoints on people (semloc.semantics.people.PeopleFilter), set by --filter people
        self.people_filter: Any = None
        stored = features_info(self.features_path)
        try:
            self.extractor = build_extractor(conf.features)
            self.matcher = build_matcher(conf.matching)
        except (OSError, KeyError, ValueError, RuntimeError) as err:
            raise MapError(f"{path}: cannot load the map's feature model {conf.features.model}: {err}") from None
        info = json.loads(json.dumps(self.extractor.info(), default=str))
        ignored = ("device",)
        want = {k: v for k, v in info["conf"].items() if k not in ignored}
        have = {k: v for k, v in (stored.get("conf") or {}).items() if k not in ignored}
        if stored.get("extractor") != info["extractor"] or want != have:
            raise MapError(
                f"{path}: features.h5 was made with another feature model ({stored.get('extractor')} "
                f"{stored.get('variant', '')}) than the map's config ({info['extractor']} {info['variant']}); rebuild the map"
            )
        self.matcher.check(stored)

    @classmethod
    def load(cls, path: str | Path, device: str | None = None) -> Map:
        """Open a map: checks its manifest (format, semloc version, feature model) and loads the
        feature extractor, matcher, 3D model and reference descriptors once."""
        path = Path(path)
        manifest = read_manifest(path)
        made_by = manifest.get("semloc_version")
        if made_by != __version__:
            raise MapError(
                f"{path}: map made by semloc {made_by}, this is semloc {__version__}; rebuild it (semloc map build ... --overwrite)"
            )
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

    def localize(
        self, image: Any, intrinsics: dict[str, Any] | Camera | None = None, name: str | None = None
    ) -> LocalizationResult:
        """Localize one photo (path, encoded bytes or H×W×3 RGB array) against the map."""
        with self._lock:
            return self._localize(image, intrinsics, name)

    def _localize(self, image: Any, intrinsics: Any, name: str | None) -> LocalizationResult:
        t_start = time.perf_counter()
        timings: dict[str, float] = {}

        def lap(step: str, since: float) -> float:
            now = time.perf_counter()
            timings[step] = round(now - since, 4)
            return now

        arr, exif, default_name = _load_image(image)
        h, w = arr.shape[:2]
        name = name or default_name
        camera, source, rule = self.camera_for(w, h, intrinsics, exif)
        if source == "default-fov":
            logger.warning("%s: no intrinsics given and none in EXIF; assuming the default field of view", name)
        t = lap("decode", t_start)
        result = LocalizationResult(
            name=name,
            success=False,
            camera=camera_dict(camera),
            camera_source=source,
            camera_rule=rule,
            image_size=[int(w), int(h)],
            map=str(self.manifest.get("content_hash", "")),
        )
        with tempfile.TemporaryDirectory(prefix="semloc-localize-") as tmp_dir:
            tmp = Path(tmp_dir)
            feats = self.extractor(arr)
            result.num_keypoints = len(feats)
            key = query_key(name)
            query_features = tmp / "query-features.h5"
            arrays = features_to_arrays(feats, self.conf.features.as_half)
            if self.people_filter is not None:
                arrays, result.num_dropped_people = self.people_filter(arr, arrays)
            with H5Store(query_features, attrs={"semloc_features": self.extractor.info()}) as store:
                store.put(key, arrays)
            t = lap("features", t)
            if len(feats) == 0:
                result.reason = "no keypoints detected in the photo"
                result.timings = {**timings, "total": round(time.perf_counter() - t_start, 4)}
                return result
            desc = describe_new_image(query_features, key, self.conf.retrieval, self.retrieval_meta, self.global_dir)
            k = min(self.conf.retrieval.num_loc, len(self.reference_names))
            # rank every reference (top_k skips a reference named like the query: rank under a neutral key)
            ranked = top_k(desc[None].astype(np.float32), self.reference_descriptors, k, [""], self.reference_names)
            pairs = [(key, r) for _, r in ranked]
            retrieved = [r for _, r in pairs]
            result.retrieved = retrieved
            t = lap("retrieval", t)
            record = ImageRecord(key, camera)
            matches = tmp / "matches.h5"
            if self.loc_conf.progressive:  # match the retrieved images in rank order, only as many as needed
                spent = [0.0]
                with OnDemandMatcher(
                    self.conf.matching, query_features, self.features_path, matches, matcher=self.matcher
                ) as on_demand:

                    def match_fn(query: str, reference: str) -> np.ndarray:
                        t0 = time.perf_counter()
                        try:
                            return on_demand(query, reference)
                        finally:
                            spent[0] += time.perf_counter() - t0

                    res = localize_query(
                        record, retrieved, self.model, query_features, match_fn, self.loc_conf, self.conf.seed
                    )
                timings["matching"] = round(spent[0], 4)
                result.matched = list(res.matched)
                t += spent[0]  # "pose" below: the localization's own time, without the matching in it
            else:
                match(
                    pairs,
                    query_features,
                    self.conf.matching,
                    matches,
                    features_ref=self.features_path,
                    matcher=self.matcher,
                )
                t = lap("matching", t)
                res = localize_query(
                    record, retrieved, self.model, query_features, matches, self.loc_conf, self.conf.seed
                )
                result.matched = list(retrieved)
            result.seed = res.seed
            result.num_matches = res.num_matches
            result.num_correspondences = res.num_correspondences
            result.num_inliers = res.num_inliers
            if res.fallback:
                result.reason = res.reason
            else:
                pose = res.pose
                result.success = True
                result.qvec = [float(v) for v in pose.qvec]
                result.tvec = [float(v) for v in pose.t]
                result.center = [float(v) for v in pose.center]
                result.inliers = self._inliers(key, retrieved, feats.keypoints, matches, camera, pose)
            lap("pose", t)
        result.timings = {**timings, "total": round(time.perf_counter() - t_start, 4)}
        return result

    def _inliers(
        self, key: str, retrieved: list[str], keypoints: np.ndarray, matches: Path, camera: Camera, pose: Pose
    ) -> list[list[float]]:
        """Query keypoints whose 3D point reprojects within the RANSAC threshold under the final pose."""
        corr = gather_correspondences(key, [r for r in retrieved if r in self.model], self.model, matches)
        if not len(corr):
            return []
        kp = np.asarray(keypoints, np.float64)[corr.keypoint]
        xyz = self.model.xyz(corr.point3D)
        cam = camera.to_pycolmap()
        xc = pose.transform(xyz)
        front = xc[:, 2] > 1e-9
        proj = np.full((len(xc), 2), np.inf)
        if front.any():
            proj[front] = np.asarray(cam.img_from_cam(np.ascontiguousarray(xc[front], np.float64)))[:, :2]
        err = np.linalg.norm(proj - (kp + COLMAP_PIXEL_OFFSET), axis=1)
        keep = np.unique(corr.keypoint[err <= self.loc_conf.ransac_max_error])
        pts = np.asarray(keypoints, np.float64)[keep]
        return [[round(float(x), 2), round(float(y), 2)] for x, y in pts]

    def info(self) -> dict[str, Any]:
        """The manifest plus what is checked at load time (for ``semloc map info``)."""
        return {**self.manifest, "path": str(self.path), "config": to_dict(self.conf)}
