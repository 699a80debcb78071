"""SIFT (Lowe, 2004) from OpenCV, with RootSIFT descriptors by default.

Knobs: ``max_keypoints`` → OpenCV's ``nfeatures`` (then an exact top-k by response in the base
class: OpenCV returns one keypoint per dominant orientation, so it may give a few more);
``detection_threshold`` > 0 → minimum keypoint response (the DoG contrast, image in [0, 1]).
SIFT has no NMS radius (extrema are 26-neighbourhood maxima of the DoG pyramid).

``options`` (all optional):

* ``root`` (true): RootSIFT (L1-normalise, square root; L2 norm 1); false: L2-normalised SIFT;
* ``contrast_threshold`` (0.04), ``edge_threshold`` (10), ``n_octave_layers`` (3), ``sigma`` (1.6):
  OpenCV's detector parameters;
* ``precise_upscale`` (true): OpenCV's ``enable_precise_upscale``. OpenCV's default doubling of
  the image for octave -1 shifts every keypoint by +0.25 px; with this option keypoints follow the
  pixel-centre convention of semloc exactly.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from semloc.config import ConfigError
from semloc.features.base import EXTRACTORS, Extractor, ExtractorConfig

#: option name → (OpenCV keyword, default, type)
_CV_OPTIONS: dict[str, tuple[str, Any, type]] = {
    "contrast_threshold": ("contrastThreshold", 0.04, float),
    "edge_threshold": ("edgeThreshold", 10.0, float),
    "n_octave_layers": ("nOctaveLayers", 3, int),
    "sigma": ("sigma", 1.6, float),
    "precise_upscale": ("enable_precise_upscale", True, bool),
}
_OTHER_OPTIONS = ("root",)


def _opencv_kwargs(options: dict[str, Any]) -> dict[str, Any]:
    unknown = sorted(set(options) - set(_CV_OPTIONS) - set(_OTHER_OPTIONS))
    if unknown:
        raise ConfigError(
            f"options: unknown SIFT option(s) {', '.join(unknown)}; "
            f"valid: {', '.join(sorted([*_CV_OPTIONS, *_OTHER_OPTIONS]))}"
        )
    kwargs = {}
    for key, (cv_key, default, tp) in _CV_OPTIONS.items():
        value = options.get(key, default)
        try:
            kwargs[cv_key] = tp(value)
        except (TypeError, ValueError) as err:
            raise ConfigError(f"options.{key}: expected {tp.__name__}, got {value!r}") from err
    return kwargs


def root_sift(desc: np.ndarray) -> np.ndarray:
    """RootSIFT (Arandjelović & Zisserman, 2012): L1-normalise, then element-wise square root."""
    desc = np.maximum(desc.astype(np.float32), 0.0)
    return np.sqrt(desc / np.maximum(desc.sum(1, keepdims=True), 1e-8))


@EXTRACTORS.register("sift")
class SIFT(Extractor):
    uses = ("max_keypoints", "options")
    name = "sift"
    family = "sift"
    descriptor_dim = 128

    def __init__(self, conf: ExtractorConfig):
        super().__init__(conf)
        nfeatures = conf.max_keypoints if conf.max_keypoints > 0 else 0
        self._sift = cv2.SIFT.create(nfeatures=nfeatures, **_opencv_kwargs(conf.options))
        self.root = bool(conf.options.get("root", True))

    def _extract(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        gray8 = np.clip(gray * 255.0 + 0.5, 0, 255).astype(np.uint8)
        kps, desc = self._sift.detectAndCompute(gray8, None)
        if desc is None or not kps:
            return np.zeros((0, 2)), np.zeros(0), np.zeros((0, self.descriptor_dim))
        xy = np.array([k.pt for k in kps], np.float32)
        scores = np.array([k.response for k in kps], np.float32)
        if self.root:
            desc = root_sift(desc)
        else:
            desc = desc.astype(np.float32)
            desc = desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-8)
        return xy, scores, desc
