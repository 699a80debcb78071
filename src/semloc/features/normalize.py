"""Photo normalization before feature extraction: local contrast for dark and low-contrast photos.

A night photo or one taken in fog has its structure in a few grey levels; the detector's scores and the
descriptors see less of it than in daylight. :func:`normalize_image` stretches it back before the
extractor runs, on query photos (``normalize.side: query``, the default) or on every image:

- ``clahe``: the CIE L* channel's 0.5–99.5 percentile range stretched to the full range, then
  contrast-limited adaptive histogram equalization (OpenCV), the colour (a*, b*) kept;
- ``gamma``: one global power law that brings the mean luminance to ``target_mean`` (brightens only);
- ``auto``: ``clahe`` on a photo whose mean luminance is below ``dark_below`` or whose luminance
  spread (standard deviation) is below ``contrast_below``, other photos unchanged.

Images are float32 RGB (or grey) in [0, 1], as :func:`semloc.io.images.read_image` returns them. The
pipeline's features stage applies it through its ``image_transform``; ``Map.localize`` applies it to the
photo. Off (``method: none``) by default: docs/benchmarks.md says what it does on the rendered cities.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from semloc.config import ConfigError, check_number, field

METHODS = ("none", "clahe", "gamma", "auto")
SIDES = ("query", "both")

#: Rec. 601 luma weights of R, G, B
_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)


@dataclass
class NormalizeConfig:
    """Which photos are normalized before extraction, and how."""

    method: str = field("none", help="none | clahe | gamma | auto (clahe on dark or low-contrast photos only)")
    side: str = field("query", help="which images: query (the photos to localize) | both (the map's images too)")
    clip_limit: float = field(2.0, help="clahe: contrast limit per tile (OpenCV clipLimit)")
    tiles: int = field(8, help="clahe: the image is equalized in tiles x tiles regions")
    target_mean: float = field(0.45, help="gamma: mean luminance after the power law (0..1)")
    dark_below: float = field(0.25, help="auto: a photo with mean luminance below this is normalized")
    contrast_below: float = field(0.12, help="auto: a photo whose luminance standard deviation is below this too")

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ConfigError(f"normalize.method must be one of {'|'.join(METHODS)}, got {self.method!r}")
        if self.side not in SIDES:
            raise ConfigError(f"normalize.side must be one of {'|'.join(SIDES)}, got {self.side!r}")
        check_number(self.clip_limit, "normalize.clip_limit", minimum=0)
        check_number(self.tiles, "normalize.tiles", minimum=1)
        check_number(
            self.target_mean,
            "normalize.target_mean",
            minimum=0,
            maximum=1,
            exclusive_minimum=True,
            exclusive_maximum=True,
        )
        check_number(self.dark_below, "normalize.dark_below", minimum=0)
        check_number(self.contrast_below, "normalize.contrast_below", minimum=0)

    @property
    def enabled(self) -> bool:
        return self.method != "none"


def luminance(image: np.ndarray) -> np.ndarray:
    """(H, W) luma in [0, 1] of an RGB or grey float image."""
    img = np.asarray(image, dtype=np.float32)
    return img if img.ndim == 2 else img[..., :3] @ _LUMA


def photo_stats(image: np.ndarray) -> tuple[float, float]:
    """(mean, standard deviation) of the photo's luminance, the two numbers ``auto`` decides on."""
    y = luminance(image)
    return float(y.mean()), float(y.std())


def chosen_method(image: np.ndarray, conf: NormalizeConfig) -> str:
    """What :func:`normalize_image` does to this photo: ``none``, ``clahe`` or ``gamma``."""
    if conf.method != "auto":
        return conf.method
    mean, std = photo_stats(image)
    return "clahe" if mean < conf.dark_below or std < conf.contrast_below else "none"


def _stretch(channel: np.ndarray, low: float = 0.5, high: float = 99.5) -> np.ndarray:
    """The channel's ``low``..``high`` percentile range stretched to [0, 1] (a flat channel is left alone):
    CLAHE's clip limit bounds how far it can spread a photo that uses a tenth of the grey levels."""
    lo, hi = np.percentile(channel, [low, high])
    if hi - lo < 1e-3:
        return channel
    return np.clip((channel - lo) / (hi - lo), 0.0, 1.0)


def _clahe(image: np.ndarray, clip_limit: float, tiles: int) -> np.ndarray:
    # equalized in 8 bits: OpenCV scales the clip limit by tile area / bins, and with 65536 bins of a
    # 16-bit channel nearly every bin is clipped (a 10x under-exposed photo came out almost unchanged)
    import cv2

    img = np.clip(np.asarray(image, dtype=np.float32), 0.0, 1.0)
    clahe = cv2.createCLAHE(clipLimit=float(clip_limit), tileGridSize=(int(tiles), int(tiles)))
    if img.ndim == 2:
        grey = np.round(_stretch(img) * 255.0).astype(np.uint8)
        return clahe.apply(grey).astype(np.float32) / 255.0
    lab = cv2.cvtColor(np.ascontiguousarray(img[..., :3]), cv2.COLOR_RGB2Lab)  # L* in [0, 100]
    light = np.round(_stretch(lab[..., 0] / 100.0) * 255.0).astype(np.uint8)
    lab[..., 0] = clahe.apply(light).astype(np.float32) * (100.0 / 255.0)
    out = np.clip(cv2.cvtColor(lab, cv2.COLOR_Lab2RGB), 0.0, 1.0)
    return out if img.shape[-1] == 3 else np.concatenate([out, img[..., 3:]], axis=-1)


def _gamma(image: np.ndarray, target_mean: float) -> np.ndarray:
    img = np.clip(np.asarray(image, dtype=np.float32), 0.0, 1.0)
    mean = float(luminance(img).mean())
    if not 0.0 < mean < target_mean:  # black, or already as bright: left alone
        return img
    return np.power(img, math.log(target_mean) / math.log(mean), dtype=np.float32)


def normalized(image: np.ndarray, conf: NormalizeConfig) -> tuple[np.ndarray, str]:
    """(the photo as the extractor should see it, what was done: none | clahe | gamma); the input
    itself when nothing is done."""
    method = chosen_method(image, conf)
    if method == "clahe":
        return _clahe(image, conf.clip_limit, conf.tiles), method
    if method == "gamma":
        return _gamma(image, conf.target_mean), method
    return image, "none"


def normalize_image(image: np.ndarray, conf: NormalizeConfig) -> np.ndarray:
    """The photo as the extractor should see it (:func:`normalized` without the method)."""
    return normalized(image, conf)[0]


class NormalizeImages:
    """``image_transform(name, image)`` for :func:`semloc.features.extract.extract`: normalizes the
    images in ``names`` (all when None) and, after ``then``, hands the result on (e.g. to masking)."""

    def __init__(
        self,
        conf: NormalizeConfig,
        names: Iterable[str] | None = None,
        then: Callable[[str, np.ndarray], np.ndarray] | None = None,
    ):
        self.conf = conf
        self.names = set(names) if names is not None else None
        self.then = then

    def __call__(self, name: str, image: np.ndarray) -> np.ndarray:
        if self.conf.enabled and (self.names is None or name in self.names):
            image = normalize_image(image, self.conf)
        return self.then(name, image) if self.then is not None else image

    def close(self) -> None:
        close: Any = getattr(self.then, "close", None)
        if close is not None:
            close()
