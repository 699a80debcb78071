"""The extractor interface: an image in, keypoints/scores/descriptors in original-image pixels out.

Coordinate convention (everywhere in semloc): keypoint ``(x, y)`` is in pixels of the *original*
image with the centre of the top-left pixel at ``(0, 0)`` (OpenCV convention). COLMAP places pixel
centres at ``+0.5``; the mapping and localization steps add it.
"""

from __future__ import annotations

import abc
import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar

import cv2
import numpy as np

from semloc.config import field
from semloc.precision import check_precision, resolve_precision
from semloc.registry import Registry

EXTRACTORS: Registry = Registry(
    "extractor",
    modules=[
        "semloc.features.sift",
        "semloc.features.aliked",
        "semloc.features.disk",
        "semloc.features.xfeat",
        "semloc.features.superpoint",
    ],
    hints={
        "sift": "semloc.features.sift",
        "aliked": "semloc.features.aliked",
        "disk": "semloc.features.disk",
        "xfeat": "semloc.features.xfeat",
        "superpoint": "semloc.features.superpoint",
    },
)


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
    precision: str = field(
        "auto", help="learned models: auto (bf16 on AMX/AVX512-BF16 CPUs and CUDA, else float32) | float32 | bfloat16"
    )
    options: dict[str, Any] = field({}, help="model-specific options")

    def __post_init__(self) -> None:
        check_precision(self.precision, "features.precision")


@dataclass
class Features:
    keypoints: np.ndarray  # (N, 2) float32, original-image pixels
    scores: np.ndarray  # (N,) float32
    descriptors: np.ndarray  # (N, D) float32
    image_size: tuple[int, int]  # (width, height) of the original image

    def __post_init__(self) -> None:
        self.keypoints = np.asarray(self.keypoints, np.float32).reshape(-1, 2)
        self.scores = np.asarray(self.scores, np.float32).reshape(-1)
        self.descriptors = np.asarray(self.descriptors, np.float32)
        if self.descriptors.ndim == 1:
            self.descriptors = self.descriptors.reshape(len(self.keypoints), -1)
        n = len(self.keypoints)
        if len(self.scores) != n or len(self.descriptors) != n:
            raise ValueError(
                f"inconsistent features: {n} keypoints, {len(self.scores)} scores, {len(self.descriptors)} descriptors"
            )
        self.image_size = (int(self.image_size[0]), int(self.image_size[1]))

    def __len__(self) -> int:
        return len(self.keypoints)

    def subset(self, index: np.ndarray) -> Features:
        return Features(self.keypoints[index], self.scores[index], self.descriptors[index], self.image_size)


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
    descriptor_dim: ClassVar[int] = 0
    #: descriptor family a matcher must be built for (e.g. "aliked", "disk", "sift", "superpoint")
    family: ClassVar[str] = ""

    #: whether the model runs under autocast when ``precision`` resolves to bf16/fp16 (learned models)
    uses_precision: ClassVar[bool] = False

    def __init__(self, conf: ExtractorConfig):
        self.conf = conf
        #: the precision the model runs in (``float32`` for extractors without a learned network)
        self.precision = resolve_precision(conf.precision, conf.device) if self.uses_precision else "float32"

    def info(self) -> dict[str, Any]:
        """What a matcher needs to know about these features (stored in the features file)."""
        return {
            "extractor": self.name,
            "family": self.family,
            "variant": self.conf.variant,
            "descriptor_dim": self.descriptor_dim,
            "precision": self.precision,
            "conf": dataclasses.asdict(self.conf),
        }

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
        kpts, scores, desc = self._extract(np.ascontiguousarray(resized, dtype=np.float32))
        kpts = np.asarray(kpts, np.float32).reshape(-1, 2)
        scores = np.asarray(scores, np.float32).reshape(-1)
        desc = np.asarray(desc, np.float32)
        if len(kpts):
            desc = desc.reshape(len(kpts), -1)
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
