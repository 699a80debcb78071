"""Extractors: coordinates in original pixels, knobs, shapes/dtypes, determinism; configs and CLI."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from semloc.cli import main as cli_main
from semloc.config import ConfigError, load_config
from semloc.features.base import EXTRACTORS, Extractor, ExtractorConfig, build_extractor
from semloc.features.extract import features_info, read_features
from semloc.features.presets import EXTRACTOR_PRESETS, extractor_preset
from semloc.io.h5 import list_entries
from semloc.runtime.precision import cpu_supports_bf16
from semloc.testing import save_png, skimage_photo

#: extractor → descriptor dimension of its default variant
DIMS = {"sift": 128, "aliked": 128, "disk": 128, "xfeat": 64}


@pytest.fixture(scope="module")
def photo() -> np.ndarray:
    """A real 640×480 photo, float32 RGB."""
    return cv2.resize(skimage_photo("astronaut"), (640, 480), interpolation=cv2.INTER_AREA)


@pytest.fixture(scope="module")
def small_photo(photo) -> np.ndarray:
    return cv2.resize(photo, (160, 120), interpolation=cv2.INTER_AREA)


def _conf(model: str, **kw) -> ExtractorConfig:
    base = dict(model=model, max_keypoints=512, resize_max=640, remove_borders=0, nms_radius=2)
    base.update(kw)
    return ExtractorConfig(**base)


@pytest.fixture(scope="module")
def extractions(photo) -> dict:
    """Per extractor: full-resolution features, and twice (two instances) at half resolution."""
    out = {}
    for model in DIMS:
        full = build_extractor(_conf(model))(photo)
        half_a = build_extractor(_conf(model, resize_max=320, max_keypoints=256))(photo)
        half_b = build_extractor(_conf(model, resize_max=320, max_keypoints=256))(photo)
        out[model] = (full, half_a, half_b)
    return out


# -- the base class's resize / coordinate mapping, exactly ------------------------------------
class _Centroid(Extractor):
    """One keypoint at the intensity centroid: invariant to area-preserving resampling."""

    name = "centroid"
    descriptor_dim = 1

    def _extract(self, image):
        g = image if image.ndim == 2 else image.mean(2)
        yy, xx = np.mgrid[0 : g.shape[0], 0 : g.shape[1]]
        return np.array([[(g * xx).sum() / g.sum(), (g * yy).sum() / g.sum()]]), np.ones(1), np.zeros((1, 1))


@pytest.mark.parametrize("resize_max,force", [(0, False), (32, False), (16, False), (50, False), (128, True)])
def test_base_maps_keypoints_to_original_pixels(resize_max, force):
    yy, xx = np.mgrid[0:48, 0:64].astype(np.float32)
    blob = np.exp(-((xx - 21.3) ** 2 + (yy - 17.7) ** 2) / (2 * 4.0**2)).astype(np.float32)
    feats = _Centroid(ExtractorConfig(resize_max=resize_max, resize_force=force, remove_borders=0))(blob)
    np.testing.assert_allclose(feats.keypoints[0], [21.3, 17.7], atol=2e-3)
    assert feats.image_size == (64, 48)


class _Grid(Extractor):
    """A keypoint on every pixel, score = x + y / 1000 (unique)."""

    name = "grid"
    descriptor_dim = 2

    def _extract(self, image):
        h, w = image.shape[:2]
        yy, xx = np.mgrid[0:h, 0:w]
        kpts = np.stack([xx.ravel(), yy.ravel()], 1).astype(np.float32)
        return kpts, kpts[:, 0] + kpts[:, 1] / 1000, kpts


def test_base_border_threshold_topk():
    image = np.zeros((30, 40), np.float32)
    feats = _Grid(ExtractorConfig(resize_max=0, remove_borders=3, max_keypoints=-1))(image)
    assert feats.keypoints[:, 0].min() == 3 and feats.keypoints[:, 0].max() == 36
    assert feats.keypoints[:, 1].min() == 3 and feats.keypoints[:, 1].max() == 26
    feats = _Grid(ExtractorConfig(resize_max=0, remove_borders=0, detection_threshold=35, max_keypoints=-1))(image)
    assert feats.scores.min() >= 35 and len(feats) == 5 * 30
    feats = _Grid(ExtractorConfig(resize_max=0, remove_borders=0, max_keypoints=7))(image)
    assert len(feats) == 7 and np.all(feats.keypoints[:, 0] == 39)  # the best scores
    np.testing.assert_array_equal(feats.descriptors, feats.keypoints)  # rows stay aligned


# -- every extractor --------------------------------------------------------------------------
@pytest.mark.parametrize("model", list(DIMS))
def test_shapes_dtypes_and_info(extractions, model):
    feats = extractions[model][0]
    n = len(feats)
    assert 100 < n <= 512
    assert feats.keypoints.dtype == np.float32 and feats.keypoints.shape == (n, 2)
    assert feats.scores.dtype == np.float32 and feats.scores.shape == (n,)
    assert feats.descriptors.dtype == np.float32 and feats.descriptors.shape == (n, DIMS[model])
    np.testing.assert_allclose(np.linalg.norm(feats.descriptors, axis=1), 1.0, atol=1e-3)
    assert feats.image_size == (640, 480)
    assert (
        (feats.keypoints >= 0).all() and (feats.keypoints[:, 0] <= 639).all() and (feats.keypoints[:, 1] <= 479).all()
    )
    info = build_extractor(_conf(model)).info()
    assert info["family"] == model and info["descriptor_dim"] == DIMS[model]


@pytest.mark.parametrize("model", list(DIMS))
def test_keypoints_in_original_pixels(extractions, model):
    """Extracting at half resolution gives keypoints where full resolution finds them."""
    full, half, _ = extractions[model]
    assert half.image_size == (640, 480)
    # they cover the whole original image (unscaled keypoints would sit in the top-left quarter)
    assert half.keypoints[:, 0].max() > 400 and half.keypoints[:, 1].max() > 300
    dist, idx = cKDTree(full.keypoints).query(half.keypoints)
    _, back = cKDTree(half.keypoints).query(full.keypoints)
    mutual = (back[idx] == np.arange(len(half))) & (dist < 3.0)
    assert mutual.mean() > 0.3, f"only {mutual.mean():.2f} of half-resolution keypoints re-found"
    offset = (full.keypoints[idx[mutual]] - half.keypoints[mutual]).mean(0)
    assert np.abs(offset).max() < 0.5, f"systematic offset {offset} px between resolutions"


@pytest.mark.parametrize("model", list(DIMS))
def test_deterministic(extractions, model):
    _, a, b = extractions[model]
    np.testing.assert_array_equal(a.keypoints, b.keypoints)
    np.testing.assert_array_equal(a.scores, b.scores)
    np.testing.assert_array_equal(a.descriptors, b.descriptors)


@pytest.mark.parametrize("model", list(DIMS))
def test_max_keypoints(small_photo, model):
    few = build_extractor(_conf(model, max_keypoints=40))(small_photo)
    every = build_extractor(_conf(model, max_keypoints=-1))(small_photo)
    if model == "sift":
        assert 20 <= len(few) <= 40
    else:
        assert len(few) == 40
    assert len(every) > 40
    assert every.scores.min() <= few.scores.min()


@pytest.mark.parametrize("model", ["aliked", "disk", "xfeat"])
def test_detection_threshold_and_grayscale(small_photo, model):
    top = build_extractor(_conf(model, max_keypoints=-1))(small_photo)
    threshold = float(np.quantile(top.scores, 0.7))
    kept = build_extractor(_conf(model, max_keypoints=-1, detection_threshold=threshold))(small_photo)
    assert 0 < len(kept) < len(top) and kept.scores.min() >= threshold
    gray = build_extractor(_conf(model, grayscale=True, max_keypoints=50))(small_photo)
    assert len(gray) == 50 and gray.descriptors.shape[1] == DIMS[model]


@pytest.mark.parametrize("model", list(DIMS))
@pytest.mark.parametrize("size", [(64, 64), (20, 24)])
def test_blank_and_tiny_images(model, size):
    blank = np.full((size[1], size[0], 3), 0.5, np.float32)
    feats = build_extractor(_conf(model, max_keypoints=30, resize_max=0))(blank)
    assert len(feats) <= 30 and feats.descriptors.shape == (len(feats), DIMS[model])
    assert feats.image_size == size


def test_nms_radius_changes_detections(small_photo):
    for model in ["aliked", "disk", "xfeat"]:
        tight = build_extractor(_conf(model, max_keypoints=-1, nms_radius=1))(small_photo)
        wide = build_extractor(_conf(model, max_keypoints=-1, nms_radius=5))(small_photo)
        assert len(wide) < len(tight), model
        if model != "aliked":  # ALIKED moves each maximum by a sub-pixel soft-argmax afterwards
            # local maxima on the pixel grid with window 2r+1 are more than r px apart
            dist = cKDTree(wide.keypoints).query(wide.keypoints, k=2)[0][:, 1]
            assert dist.min() > 5, model


@pytest.mark.parametrize("variant,dim", [("aliked-n32", 128), ("aliked-t16", 64), ("aliked-n16rot", 128)])
def test_aliked_variants(small_photo, variant, dim):
    ext = build_extractor(_conf("aliked", variant=variant, max_keypoints=60))
    feats = ext(small_photo)
    assert len(feats) == 60 and feats.descriptors.shape == (60, dim)
    assert ext.info()["variant"] == variant and ext.info()["descriptor_dim"] == dim


def test_aliked_default_variant_unknown_variant_and_cache():
    a = build_extractor(_conf("aliked"))
    b = build_extractor(_conf("aliked", variant="aliked-n16", max_keypoints=10))
    assert a.info()["variant"] == "aliked-n16"
    assert a.model is b.model  # loaded once per process and variant
    with pytest.raises(ConfigError, match="aliked-n64"):
        build_extractor(_conf("aliked", variant="aliked-n64"))


def test_sift_rootsift_and_options(small_photo):
    root = build_extractor(_conf("sift", max_keypoints=100))(small_photo)
    assert (root.descriptors >= 0).all()
    plain = build_extractor(_conf("sift", max_keypoints=100, options={"root": False}))(small_photo)
    np.testing.assert_allclose(root.keypoints, plain.keypoints)
    np.testing.assert_allclose(
        root.descriptors, np.sqrt(plain.descriptors / plain.descriptors.sum(1, keepdims=True)), atol=1e-5
    )
    with pytest.raises(ConfigError, match="contrast_treshold"):
        build_extractor(_conf("sift", options={"contrast_treshold": 0.1}))


def test_sift_keypoints_unbiased():
    """Gaussian blobs at known sub-pixel centres are found there (OpenCV's default is +0.25 px)."""
    yy, xx = np.mgrid[0:200, 0:240].astype(np.float32)
    centres = np.array(
        [
            (x + 0.3 * (i % 3 - 1), y + 0.3 * (j % 3 - 1))
            for i, x in enumerate(range(30, 220, 40))
            for j, y in enumerate(range(30, 180, 40))
        ]
    )
    img = sum(np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * 3.0**2)) for cx, cy in centres)
    img = (img * 0.8 + 0.08).astype(np.float32)
    feats = build_extractor(_conf("sift", max_keypoints=-1, resize_max=0))(img)
    dist, idx = cKDTree(feats.keypoints).query(centres)
    assert dist.max() < 0.1
    assert np.abs((feats.keypoints[idx] - centres).mean(0)).max() < 0.02


def test_registry_lists_extractors():
    assert {"sift", "aliked", "disk", "xfeat"} <= set(EXTRACTORS.names())


# -- configs: YAML + --set ---------------------------------------------------------------------
def test_config_yaml_and_overrides(tmp_path):
    path = tmp_path / "ext.yaml"
    path.write_text("model: disk\nmax_keypoints: 1000\ngrayscale: false\noptions: {a: 1}\n")
    conf = load_config(
        ExtractorConfig, path, ["max_keypoints=256", "grayscale=yes", "detection_threshold=1", "options.b=2"]
    )
    assert conf.model == "disk" and conf.max_keypoints == 256 and conf.grayscale is True
    assert isinstance(conf.detection_threshold, float) and conf.detection_threshold == 1.0
    assert conf.options == {"a": 1, "b": 2}


@pytest.mark.parametrize(
    "override,key",
    [
        ("max_keypoint=10", "max_keypoint"),
        ("max_keypoints=many", "max_keypoints"),
        ("grayscale=perhaps", "grayscale"),
        ("resize_max=2.5", "resize_max"),
        ("nms_radius", "nms_radius"),
    ],
)
def test_config_errors_name_the_key(override, key):
    with pytest.raises(ConfigError, match=key):
        load_config(ExtractorConfig, {}, [override])


def test_config_yaml_errors(tmp_path):
    (tmp_path / "bad.yaml").write_text("max_keypoints: [1, 2\n")
    with pytest.raises(ConfigError, match="bad.yaml"):
        load_config(ExtractorConfig, tmp_path / "bad.yaml")
    (tmp_path / "typo.yaml").write_text("max_kpts: 5\n")
    with pytest.raises(ConfigError, match="max_kpts"):
        load_config(ExtractorConfig, tmp_path / "typo.yaml")


def test_presets():
    for name in EXTRACTOR_PRESETS:
        conf = extractor_preset(name)
        assert conf.model in EXTRACTORS
    assert extractor_preset("aliked-n16", {"max_keypoints": 7}).max_keypoints == 7
    with pytest.raises(ConfigError, match="no-such"):
        extractor_preset("no-such")


# -- the CLI -----------------------------------------------------------------------------------
def test_cli_list(capsys):
    assert cli_main(["extract", "--list"]) == 0
    out = capsys.readouterr().out
    for name in ["aliked-n16", "aliked-n16-1024", "aliked-n32", "aliked-t16", "disk", "xfeat", "sift", "superpoint"]:
        assert name in out.split()


@pytest.fixture(scope="module")
def tiny_folder(tmp_path_factory, small_photo) -> object:
    root = tmp_path_factory.mktemp("tiny")
    save_png(root / "a.png", small_photo)
    save_png(root / "sub" / "b.png", np.ascontiguousarray(small_photo[:, ::-1]))
    return root


def test_cli_extract_default_preset_aliked(tiny_folder, tmp_path):
    out = tmp_path / "f.h5"
    assert cli_main(["extract", "--images", str(tiny_folder), "--output", str(out), "--preset", "aliked-n16"]) == 0
    info = features_info(out)
    assert info["extractor"] == "aliked" and info["variant"] == "aliked-n16" and info["descriptor_dim"] == 128
    feats = read_features(out, "sub/b.png")
    assert feats.descriptors.shape == (len(feats), 128) and feats.image_size == (160, 120)


def test_cli_config_and_set(tiny_folder, tmp_path):
    yaml_path = tmp_path / "c.yaml"
    yaml_path.write_text("resize_max: 100\nmax_keypoints: 80\n")
    out = tmp_path / "f.h5"
    rc = cli_main(
        [
            "extract",
            "--images",
            str(tiny_folder),
            "--output",
            str(out),
            "--preset",
            "sift",
            "--config",
            str(yaml_path),
            "--set",
            "max_keypoints=50",
        ]
    )
    assert rc == 0
    conf = features_info(out)["conf"]
    assert conf["resize_max"] == 100 and conf["max_keypoints"] == 50 and conf["grayscale"] is True
    assert len(read_features(out, "a.png")) <= 50


def test_cli_names_file(tiny_folder, tmp_path):
    (tmp_path / "names.txt").write_text("sub/b.png\n\n")
    out = tmp_path / "f.h5"
    rc = cli_main(
        [
            "extract",
            "--images",
            str(tiny_folder),
            "--output",
            str(out),
            "--preset",
            "sift",
            "--names",
            str(tmp_path / "names.txt"),
        ]
    )
    assert rc == 0 and list_entries(out) == ["sub/b.png"]


def test_cli_bad_key_is_an_error(tiny_folder, tmp_path, caplog):
    with caplog.at_level(logging.ERROR):
        rc = cli_main(
            [
                "extract",
                "--images",
                str(tiny_folder),
                "--output",
                str(tmp_path / "f.h5"),
                "--preset",
                "sift",
                "--set",
                "max_keypoint=5",
            ]
        )
    assert rc == 2 and "max_keypoint" in caplog.text
    assert not (tmp_path / "f.h5").exists()


@pytest.mark.parametrize(
    "model",
    [
        "aliked",
        pytest.param(
            "disk",
            marks=pytest.mark.skipif(
                not cpu_supports_bf16(), reason="DISK under emulated bf16 takes minutes (205 s at 160x128 on Zen 3)"
            ),
        ),
    ],
)
def test_descriptors_unit_length_under_bf16(photo, model):
    """bf16 autocast (native on AMX/AVX512-BF16 CPUs, emulated elsewhere: same numbers, slower) leaves
    the networks' descriptor norms off by up to ~0.4 %; the base class renormalises them in float32."""
    image = cv2.resize(photo, (320, 240), interpolation=cv2.INTER_AREA)
    extractor = build_extractor(_conf(model, max_keypoints=256, resize_max=320, precision="bfloat16"))
    assert extractor.precision == "bfloat16" and extractor.unit_descriptors
    feats = extractor(image)
    assert len(feats) > 50 and feats.descriptors.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(feats.descriptors, axis=1), 1.0, atol=1e-5)
