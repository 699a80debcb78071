"""Photo normalization before extraction (``normalize``): what each method does to real photos, the
``auto`` rule, the config errors, the cache keys, and that it gives ALIKED more correct matches on dark
and foggy versions of real photos (scikit-image's bundled photos, known homographies)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from semloc.config import ConfigError, from_dict
from semloc.features.normalize import (
    NormalizeConfig,
    NormalizeImages,
    chosen_method,
    luminance,
    normalize_image,
    normalized,
    photo_stats,
)
from semloc.testing import random_homography, skimage_photo, warp_points


def _photo(name: str = "astronaut") -> np.ndarray:
    return cv2.resize(skimage_photo(name), (640, 480), interpolation=cv2.INTER_AREA)


def _as_8bit(img: np.ndarray) -> np.ndarray:
    return (np.round(np.clip(img, 0, 1) * 255) / 255).astype(np.float32)


def _night(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Under-exposed about 12× with sensor noise, stored in 8 bits (as a night photo is)."""
    return _as_8bit(img * 0.08 + rng.normal(0, 0.004, img.shape))


def _fog(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Contrast squeezed towards a bright grey (as fog does), 8 bits."""
    return _as_8bit(0.6 + 0.25 * (img - 0.6) + rng.normal(0, 0.004, img.shape))


def _gradient(img: np.ndarray) -> float:
    y = luminance(img)
    return float(np.abs(np.diff(y, axis=0)).mean() + np.abs(np.diff(y, axis=1)).mean())


def test_clahe_restores_local_contrast_and_keeps_the_image_format():
    rng = np.random.default_rng(0)
    photo = _photo()
    for spoilt in (_night(photo, rng), _fog(photo, rng)):
        out = normalize_image(spoilt, NormalizeConfig(method="clahe"))
        assert out.shape == spoilt.shape and out.dtype == np.float32
        assert out.min() >= 0.0 and out.max() <= 1.0
        assert _gradient(out) > 2.0 * _gradient(spoilt)
        # colour survives: the photo's reddest region stays red
        red = photo[..., 0] - photo[..., 1] > 0.3
        assert red.sum() > 1000 and (out[red, 0] > out[red, 1]).mean() > 0.9
    grey = normalize_image(luminance(_night(photo, rng)), NormalizeConfig(method="clahe"))
    assert grey.ndim == 2 and grey.dtype == np.float32


def test_gamma_brightens_dark_photos_only():
    rng = np.random.default_rng(1)
    photo = _photo("coffee")
    dark = _night(photo, rng)
    out = normalize_image(dark, NormalizeConfig(method="gamma", target_mean=0.45))
    assert photo_stats(dark)[0] < 0.05 and 0.3 < photo_stats(out)[0] < 0.6
    bright = normalize_image(photo, NormalizeConfig(method="gamma", target_mean=0.3))
    assert photo_stats(photo)[0] > 0.3 and bright is not photo and np.array_equal(bright, photo)


def test_auto_normalizes_dark_and_low_contrast_photos_and_leaves_the_rest():
    rng = np.random.default_rng(2)
    conf = NormalizeConfig(method="auto")
    for name in ("astronaut", "coffee", "chelsea"):
        photo = _photo(name)
        assert chosen_method(photo, conf) == "none"
        same, method = normalized(photo, conf)
        assert method == "none" and same is photo  # untouched: the very array
        assert chosen_method(_night(photo, rng), conf) == "clahe"
        assert chosen_method(_fog(photo, rng), conf) == "clahe"
    # the thresholds decide
    mean, std = photo_stats(_photo())
    assert chosen_method(_photo(), NormalizeConfig(method="auto", dark_below=mean + 0.01)) == "clahe"
    assert chosen_method(_photo(), NormalizeConfig(method="auto", contrast_below=std + 0.01)) == "clahe"
    assert chosen_method(_photo(), NormalizeConfig(method="none")) == "none"


def test_normalize_images_transform_acts_on_the_named_images_then_hands_on():
    rng = np.random.default_rng(3)
    dark = _night(_photo(), rng)
    seen = []

    def then(name, image):
        seen.append(name)
        return image

    transform = NormalizeImages(NormalizeConfig(method="clahe"), names=["q.png"], then=then)
    assert not np.array_equal(transform("q.png", dark), dark)
    assert transform("r.png", dark) is dark
    assert seen == ["q.png", "r.png"]
    assert NormalizeImages(NormalizeConfig())("q.png", dark) is dark


def test_normalize_config_errors_name_the_field():
    from semloc.pipeline.config import PipelineConfig

    for bad, field in (
        ({"method": "histeq"}, "normalize.method"),
        ({"side": "reference"}, "normalize.side"),
        ({"tiles": 0}, "normalize.tiles"),
        ({"target_mean": 1.5}, "normalize.target_mean"),
    ):
        with pytest.raises((ConfigError, ValueError)) as err:
            from_dict(PipelineConfig, {"normalize": bad})
        assert field in str(err.value) and "\n" not in str(err.value)


def test_normalization_enters_the_features_key_only_when_on():
    from semloc.pipeline.config import PipelineConfig
    from semloc.pipeline.stages import _features_config

    off = _features_config(PipelineConfig())
    assert "normalize" not in off  # the key features stages had before normalization existed
    on = _features_config(from_dict(PipelineConfig, {"normalize": {"method": "auto"}}))
    assert on["normalize"]["method"] == "auto" and {k: v for k, v in on.items() if k != "normalize"} == off
    other = _features_config(from_dict(PipelineConfig, {"normalize": {"method": "auto", "dark_below": 0.3}}))
    assert other != on


@pytest.mark.slow  # ALIKED on 2 photos x 5 versions: about 10 s on two cores
def test_clahe_gives_aliked_more_correct_matches_on_dark_and_foggy_photos():
    """The query-side case: the reference photo as it is, the query warped by a known homography and
    spoilt (night, fog); mutual nearest neighbours on ALIKED descriptors, a match correct within 3 px."""
    from semloc.features.base import ExtractorConfig, build_extractor
    from semloc.matching.base import MatcherConfig, build_matcher

    extractor = build_extractor(ExtractorConfig(model="aliked", max_keypoints=1024, resize_max=640))
    matcher = build_matcher(MatcherConfig(model="nn"))
    totals = {"none": 0, "clahe": 0}
    for name in ("astronaut", "coffee"):
        rng = np.random.default_rng(0)
        photo = _photo(name)
        H = random_homography(640, 480, rng, 0.15)
        warped = cv2.warpPerspective(photo, H, (640, 480))
        ref = extractor(photo)
        for spoil in (_night, _fog):
            query = spoil(warped, rng)
            correct = {}
            for method in ("none", "clahe"):
                feats = extractor(normalize_image(query, NormalizeConfig(method=method)))
                m0, _ = matcher(ref, feats)
                ok = np.flatnonzero(m0 >= 0)
                err = np.linalg.norm(warp_points(H, ref.keypoints[ok]) - feats.keypoints[m0[ok]], axis=1)
                correct[method] = int((err < 3.0).sum())
                totals[method] += correct[method]
            assert correct["clahe"] > correct["none"], (name, spoil.__name__, correct)
    # measured on Zen 3: 1775 -> 2318 (astronaut night 500 -> 537, coffee night 154 -> 469)
    assert totals["clahe"] > 1.2 * totals["none"], totals
