"""The extractor interface: an image in, keypoints/scores/descriptors in original-image pixels out.

Coordinate convention (everywhere in semloc): keypoint ``(x, y)`` is in pixels of the *original*
image with the centre of the top-left pixel at ``(0, 0)`` (OpenCV convention). COLMAP places pixel
centres at ``+0.5``; the mapping and localization steps add it.
"""

from __future__ import annotations

import abc
import dataclasses
import logging
from dataclasses import dataclass
from typing import Any, ClassVar

import cv2
import numpy as np

from semloc.config import ConfigError, ConfigView, check_number, field, plugin_options, plugin_options_help, to_dict
from semloc.io.features import Features, set_legacy_key_rule
from semloc.io.identity import file_stamp
from semloc.registry import Registry
from semloc.runtime.precision import check_precision, resolve_precision

logger = logging.getLogger(__name__)

#: extractor plug-ins: one module per model in this package (``semloc.features.<name>``), found by the
#: registry itself (see :mod:`semloc.registry`); third-party ones under the entry-point group below
EXTRACTORS: Registry = Registry(
    "extractor",
    package="semloc.features",
    entry_points="semloc.extractors",
    skip=("base", "extract", "presets", "torchutils"),
)

#: ExtractorConfig fields every extractor is subject to (applied by :class:`Extractor` and the store)
SHARED_FIELDS = (
    "model",
    "max_pixels",
    "max_keypoints",
    "detection_threshold",
    "resize_max",
    "resize_force",
    "grayscale",
    "remove_borders",
    "as_half",
)
#: fields that change where a model runs, not what it computes: readable by every model, never in cache
#: keys as written (the *resolved* precision and runtime are, see :func:`extractor_key`)
RUNTIME_FIELDS = ("device", "precision", "runtime")
#: ``runtime`` values (semloc.features.compiled): the engine that runs a model's network
RUNTIMES = ("torch", "onnxruntime", "openvino", "auto")
#: shared fields that change no result: ``max_pixels`` only refuses images (a per-image failure)
UNKEYED_FIELDS = ("max_pixels",)


@dataclass
class ExtractorConfig:
    """Options shared by all extractors; model-specific extras go in ``options``."""

    model: str = field("aliked", help="registered extractor: sift, aliked, disk, xfeat, superpoint")
    variant: str = field("", help="model variant, e.g. aliked-n16 / aliked-n32 / aliked-t16")
    weights: str = field("", help="checkpoint file for models without packaged weights (superpoint)")
    max_keypoints: int = field(2048, help="keep at most this many keypoints (best scores); -1 = all")
    detection_threshold: float = field(0.0, help="minimum detector score (model units); 0 = fixed top-k")
    nms_radius: int = field(4, help="non-maximum suppression radius in pixels (models that have one)")
    resize_max: int = field(1024, help="resize so the longest side is at most this; 0 = no resizing")
    resize_force: bool = field(False, help="also upsample images smaller than resize_max")
    grayscale: bool = field(False, help="feed the model a grayscale image")
    remove_borders: int = field(4, help="drop keypoints closer than this to the border (resized px)")
    as_half: bool = field(True, help="store descriptors as float16")
    device: str = field("cpu", help="torch device")
    max_pixels: int = field(
        100_000_000,
        help="images with more pixels (width x height) are refused as a per-image failure before decoding",
    )
    precision: str = field(
        "auto", help="learned models: auto (bf16 on AMX/AVX512-BF16 CPUs and CUDA, else float32) | float32 | bfloat16"
    )
    runtime: str = field(
        "torch",
        help="engine for the network (aliked): torch | onnxruntime | openvino (an ONNX export of the packaged "
        "weights, cached under ~/.cache/semloc/onnx) | auto (the fastest installed one, else torch)",
    )
    options: dict[str, Any] = field({}, help="model-specific options")

    def __post_init__(self) -> None:
        # 0 is refused: it used to mean "all" silently; -1 is the documented "all"
        check_number(self.max_keypoints, "max_keypoints", minimum=1, allowed=(-1,))
        check_number(self.detection_threshold, "detection_threshold", minimum=0)
        check_number(self.nms_radius, "nms_radius", minimum=0)
        check_number(self.resize_max, "resize_max", minimum=0)
        check_number(self.remove_borders, "remove_borders", minimum=0)
        check_number(self.max_pixels, "max_pixels", minimum=1)
        check_precision(self.precision, "precision")
        if self.runtime not in RUNTIMES:
            raise ConfigError(f"runtime must be one of {'|'.join(RUNTIMES)}, got {self.runtime!r}")


def resize_scale(width: int, height: int, resize_max: int, resize_force: bool) -> float:
    """Scale factor applied to an image before extraction (1.0 = unchanged)."""
    if resize_max <= 0:
        return 1.0
    longest = max(width, height)
    if longest > resize_max or (resize_force and longest < resize_max):
        return resize_max / longest
    return 1.0


class Extractor(abc.ABC):
    """Base class. Subclasses implement :meth:`_extract` on the (resized) image.

    ``_extract`` receives float32 [0,1] H×W×3 RGB (or H×W when ``grayscale``) and returns
    keypoints in *that* image's pixels; the base class maps them back to original pixels.
    """

    name: ClassVar[str] = ""
    #: the ExtractorConfig fields this model reads besides :data:`SHARED_FIELDS`; they, and only
    #: they, enter the cache key (:func:`extractor_key`), and reading any other field is an error
    uses: ClassVar[tuple[str, ...]] = ()
    #: descriptor width (a class constant, or set per instance when it depends on the variant)
    descriptor_dim: int = 0
    #: descriptor family a matcher must be built for (e.g. "aliked", "disk", "sift", "superpoint")
    family: ClassVar[str] = ""
    #: smallest side (pixels, after resizing) the model can run on; smaller images get no keypoints
    min_side: ClassVar[int] = 1

    #: whether the model runs under autocast when ``precision`` resolves to bf16/fp16 (learned models)
    uses_precision: ClassVar[bool] = False
    #: this model's own options: a dataclass (fields with :func:`semloc.config.field` help texts)
    #: read from ``ExtractorConfig.options``; resolved in :attr:`options` and, defaults filled in,
    #: part of the cache key. None: the model reads no ``options`` of its own
    Options: ClassVar[type | None] = None
    #: the runtimes besides torch that can run the network (semloc.features.compiled)
    compiled_runtimes: ClassVar[tuple[str, ...]] = ()
    #: whether descriptors are unit vectors: the base class renormalises them in float32 after the
    #: model, so reduced precision (bf16 norms are off by up to ~0.4 %) never reaches the matchers
    unit_descriptors: ClassVar[bool] = False

    def __init__(self, conf: ExtractorConfig):
        used = _used_fields(type(self))
        self.conf: ExtractorConfig = ConfigView(conf, SHARED_FIELDS + RUNTIME_FIELDS + ("variant",) + used)  # type: ignore[assignment]
        #: the precision the model runs in (``float32`` for extractors without a learned network)
        self.precision = resolve_precision(conf.precision, conf.device) if self.uses_precision else "float32"
        #: the resolved :attr:`Options` (None for a model without them)
        self.options: Any = _resolved_options(type(self), conf)
        #: the engine the network runs on (``runtime`` resolved, see :func:`resolve_extractor_runtime`)
        self.runtime = resolve_extractor_runtime(type(self), conf)

    def info(self) -> dict[str, Any]:
        """What a matcher needs to know about these features (stored in the features file)."""
        return {
            "extractor": self.name,
            "family": self.family,
            "variant": self.conf.variant,
            "descriptor_dim": self.descriptor_dim,
            "precision": self.precision,
            "runtime": self.runtime,
            "conf": dataclasses.asdict(self.conf.unwrap()),  # type: ignore[attr-defined]
            # the one identity of these features: stage keys, the store producer and map manifests use it
            "key": model_key(type(self), self.conf.unwrap()),  # type: ignore[attr-defined]
        }

    def too_small(self, width: int, height: int) -> str | None:
        """Why an image of this size gets no keypoints (too small for the model), or None."""
        scale = resize_scale(width, height, self.conf.resize_max, self.conf.resize_force)
        new_w, new_h = max(1, round(width * scale)), max(1, round(height * scale))
        if min(new_w, new_h) >= self.min_side:
            return None
        return f"{width}x{height} px ({new_w}x{new_h} as extracted) is smaller than the {self.min_side} px {self.name} needs"

    def __call__(self, image: np.ndarray) -> Features:
        h, w = image.shape[:2]
        if self.conf.grayscale and image.ndim == 3:
            image = image @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
        scale = resize_scale(w, h, self.conf.resize_max, self.conf.resize_force)
        if scale != 1.0:
            new_w, new_h = max(1, round(w * scale)), max(1, round(h * scale))
            interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
            resized = cv2.resize(image, (new_w, new_h), interpolation=interp)
        else:
            new_w, new_h, resized = w, h, image
        if self.too_small(w, h):
            empty = np.zeros((0, 2), np.float32)
            return Features(empty, np.zeros(0, np.float32), np.zeros((0, self.descriptor_dim), np.float32), (w, h))
        kpts, scores, desc = self._extract(np.ascontiguousarray(resized, dtype=np.float32))
        kpts = np.asarray(kpts, np.float32).reshape(-1, 2)
        scores = np.asarray(scores, np.float32).reshape(-1)
        desc = np.asarray(desc, np.float32)
        if len(kpts):
            desc = desc.reshape(len(kpts), -1)
            if self.unit_descriptors:
                desc = desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), np.float32(1e-12))
        else:  # no detections: keep the descriptor width so stores and matchers see N×D
            desc = desc.reshape(0, desc.shape[-1] if desc.ndim == 2 else self.descriptor_dim)
        b = self.conf.remove_borders
        if b > 0 and len(kpts):
            keep = (kpts[:, 0] >= b) & (kpts[:, 1] >= b) & (kpts[:, 0] <= new_w - 1 - b) & (kpts[:, 1] <= new_h - 1 - b)
            kpts, scores, desc = kpts[keep], scores[keep], desc[keep]
        if self.conf.detection_threshold > 0 and len(kpts):
            keep = scores >= self.conf.detection_threshold
            kpts, scores, desc = kpts[keep], scores[keep], desc[keep]
        if self.conf.max_keypoints > 0 and len(kpts) > self.conf.max_keypoints:
            order = np.argsort(-scores, kind="stable")[: self.conf.max_keypoints]
            kpts, scores, desc = kpts[order], scores[order], desc[order]
        if scale != 1.0:
            # pixel centres at integer coords: x_orig + .5 = (x_resized + .5) * (w / new_w)
            sx, sy = w / new_w, h / new_h
            kpts = np.stack([(kpts[:, 0] + 0.5) * sx - 0.5, (kpts[:, 1] + 0.5) * sy - 0.5], -1)
        return Features(kpts, scores, desc, (w, h))

    @abc.abstractmethod
    def _extract(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Model-specific work; see the class docstring."""


def build_extractor(conf: ExtractorConfig) -> Extractor:
    cls = EXTRACTORS.get(conf.model)
    return cls(conf)


def _used_fields(cls: type[Extractor]) -> tuple[str, ...]:
    """The ExtractorConfig fields a model reads besides the shared ones (``options`` with :attr:`~Extractor.Options`)."""
    return cls.uses if cls.Options is None or "options" in cls.uses else (*cls.uses, "options")


def _resolved_options(cls: type[Extractor], conf: ExtractorConfig) -> Any:
    return None if cls.Options is None else plugin_options(cls.Options, conf.options, "features.options.")


def extractor_options_help() -> str:
    """Every registered extractor's own options, for ``semloc extract --help`` / ``--list``."""
    blocks = [
        plugin_options_help(name, cls.Options, "options.")
        for name in EXTRACTORS.names()
        if (cls := EXTRACTORS.get(name)).Options is not None
    ]
    return "extractor options (--set options.KEY=VALUE, or features.options.KEY in a pipeline):\n" + (
        "\n".join(blocks) if blocks else "  (no extractor declares options of its own)"
    )


def resolve_extractor_runtime(cls: type[Extractor], conf: ExtractorConfig) -> str:
    """``conf.runtime`` for extractor class ``cls``: ``torch`` as given; ``auto`` → the fastest
    installed runtime ``cls`` supports, else torch; a runtime ``cls`` cannot use is a ConfigError."""
    if conf.runtime == "torch":
        return "torch"
    if conf.runtime != "auto" and conf.runtime not in cls.compiled_runtimes:
        raise ConfigError(f"runtime: {cls.name or cls.__name__} runs on torch only, not {conf.runtime}")
    if not cls.compiled_runtimes:
        return "torch"
    from semloc.features.compiled import resolve_runtime

    runtime = resolve_runtime(conf.runtime)
    if conf.runtime == "auto":
        logger.info("runtime auto: %s runs on %s", cls.name, runtime)
    return runtime


def extractor_key(conf: ExtractorConfig) -> dict[str, Any]:
    """The identity of the features ``conf`` makes, the one rule every cache uses (the features stage's
    key, the features file's producer, the map manifest): the model, its variant, the shared fields
    that change results (not ``max_pixels``, which only refuses images), the fields the model declares
    (:attr:`Extractor.uses`), the stamp of its weights file when it reads one, and the precision it
    runs in on this machine. Not the knobs of other models, not the device."""
    return model_key(EXTRACTORS.get(conf.model), conf)


def model_key(cls: type[Extractor], conf: ExtractorConfig) -> dict[str, Any]:
    """:func:`extractor_key` for extractor class ``cls`` (also one that is not registered, e.g. a
    caller's own instance passed to :func:`semloc.features.extract.extract`)."""
    fields = [f for f in (*SHARED_FIELDS, "variant", *_used_fields(cls)) if f not in UNKEYED_FIELDS]
    key: dict[str, Any] = {f: getattr(conf, f) for f in dict.fromkeys(fields)}
    if cls.Options is not None:  # the options as the model reads them: defaults filled in
        key["options"] = to_dict(_resolved_options(cls, conf))
    if "weights" in cls.uses:
        key["weights_stamp"] = file_stamp(conf.weights)
    # the precision it runs in, resolved on this machine ("auto" is bf16 on some CPUs only)
    key["precision"] = resolve_precision(conf.precision, conf.device) if cls.uses_precision else "float32"
    # the runtime it runs on, resolved; torch (the reference) leaves the key as it was before runtimes
    runtime = resolve_extractor_runtime(cls, conf)
    if runtime != "torch":
        key["runtime"] = runtime
    return key


def _legacy_info_key(info: dict[str, Any]) -> dict[str, Any] | None:
    """The key of features described by a file of semloc 0.1.x (no ``key`` recorded): recomputed from
    the config it recorded, with the precision it recorded. Such a file is accepted as made by the same
    extractor when the fields the model uses agree (its weights file, unrecorded, is taken as today's)."""
    stored = info.get("conf")
    if not isinstance(stored, dict) or not EXTRACTORS.known(str(stored.get("model", ""))):
        return None
    known = {f.name for f in dataclasses.fields(ExtractorConfig)}
    try:
        conf = ExtractorConfig(**{k: v for k, v in stored.items() if k in known})
    except (TypeError, ValueError):
        return None
    key = extractor_key(dataclasses.replace(conf, precision="float32"))
    key["precision"] = str(info.get("precision", key["precision"]))
    return key


set_legacy_key_rule(_legacy_info_key)
