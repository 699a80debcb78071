"""Issue 22: runtime caches in their place, ALIKED on ONNX Runtime / OpenVINO, LightGlue with fused
scaled-dot-product attention — each against the torch path on real photos."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from semloc.config import ConfigError
from semloc.features.base import ExtractorConfig, build_extractor, extractor_key
from semloc.features.compiled import runtime_available, weights_hash
from semloc.io.images import read_image
from semloc.matching.base import MatcherConfig, build_matcher, matcher_key
from semloc.matching.lightglue import ATTENTIONS, FusedCrossAttention
from semloc.testing import save_png, skimage_photo

SRC = str(Path(__file__).resolve().parents[1] / "src")


# -- caches ------------------------------------------------------------------------------------
@pytest.mark.slow  # an interpreter that imports torch and runs ALIKED (~10 s alone)
def test_cli_leaves_the_system_temp_folder_empty(tmp_path):
    """``semloc extract`` with ALIKED imports torchvision, which imports torch._dynamo, whose import
    makes torch's inductor cache folder — by default ``<TMPDIR>/torchinductor_<user>``. semloc routes it
    (and the other library caches) under its own cache folder, ``$SEMLOC_CACHE_DIR`` here."""
    system_tmp, cache, images = tmp_path / "tmp", tmp_path / "cache", tmp_path / "images"
    system_tmp.mkdir()
    images.mkdir()
    save_png(images / "a.png", cv2.resize(skimage_photo("astronaut"), (160, 120), interpolation=cv2.INTER_AREA))
    env = {k: v for k, v in os.environ.items() if k not in ("TORCHINDUCTOR_CACHE_DIR", "TRITON_CACHE_DIR")}
    env.update(TMPDIR=str(system_tmp), TEMP=str(system_tmp), TMP=str(system_tmp), SEMLOC_CACHE_DIR=str(cache))
    env.update(PYTHONPATH=SRC, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "semloc.cli", "-q", "extract", "--images", str(images)]
    cmd += ["--output", str(tmp_path / "f.h5"), "--preset", "aliked-n16", "--set", "resize_max=160"]
    cmd += ["--set", "runtime=auto"]  # where a runtime is installed: its ONNX export and session too
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "f.h5").is_file()
    assert sorted(p.name for p in system_tmp.iterdir()) == []
    assert (cache / "torchinductor").is_dir()  # where it went instead
    assert list((cache / "onnx").glob("*.onnx")) or not any(map(runtime_available, ("onnxruntime", "openvino")))


# -- ALIKED on ONNX Runtime / OpenVINO -----------------------------------------------------------
LUND = Path(__file__).parent / "data" / "lund_door" / "images"  # origin and licence: tests/data/lund_door/README.md


def _aliked(runtime: str) -> ExtractorConfig:
    return ExtractorConfig(model="aliked", max_keypoints=512, resize_max=320, runtime=runtime, precision="float32")


@pytest.fixture(scope="module")
def door_photo() -> np.ndarray:
    return read_image(LUND / "DSC_0001.JPG")


@pytest.mark.slow  # one ONNX export per runtime test session (~10 s) and three extractions
@pytest.mark.parametrize("runtime", ["onnxruntime", "openvino"])
def test_aliked_runtime_agrees_with_torch(door_photo, runtime, tmp_path_factory, monkeypatch):
    pytest.importorskip(runtime)
    cache = tmp_path_factory.mktemp("semloc-cache")
    monkeypatch.setenv("SEMLOC_CACHE_DIR", str(cache))
    reference = build_extractor(_aliked("torch"))(door_photo)
    extractor = build_extractor(_aliked(runtime))
    assert extractor.runtime == runtime and extractor.info()["runtime"] == runtime
    feats = extractor(door_photo)
    assert len(feats) == len(reference) > 300
    dist, idx = cKDTree(feats.keypoints).query(reference.keypoints)
    assert dist.max() < 0.1, f"keypoints up to {dist.max():.3f} px from the torch path"
    cosine = (reference.descriptors * feats.descriptors[idx]).sum(1)
    assert cosine.min() > 0.999
    # the export is cached under the user's cache folder, named by the packaged weights' hash
    (onnx,) = (cache / "onnx").glob("*.onnx")
    assert onnx.name.startswith(f"aliked-n16-{weights_hash('aliked-n16')}-")
    assert extractor_key(_aliked(runtime))["runtime"] == runtime and "runtime" not in extractor_key(_aliked("torch"))


def test_aliked_auto_falls_back_to_torch_without_runtimes(door_photo, monkeypatch):
    """With neither package importable (a None entry in sys.modules makes ``import`` raise ImportError),
    ``auto`` runs torch and says so; naming a missing runtime is a one-line config error."""
    small = cv2.resize(door_photo, (160, 240), interpolation=cv2.INTER_AREA)
    for package in ("onnxruntime", "openvino"):
        monkeypatch.setitem(sys.modules, package, None)
    assert not runtime_available("onnxruntime") and not runtime_available("openvino")
    auto = build_extractor(_aliked("auto"))
    assert auto.runtime == "torch" and auto.info()["runtime"] == "torch"
    assert "runtime" not in extractor_key(_aliked("auto"))
    a, b = auto(small), build_extractor(_aliked("torch"))(small)
    np.testing.assert_array_equal(a.keypoints, b.keypoints)
    with pytest.raises(ConfigError, match="openvino is not installed"):
        build_extractor(_aliked("openvino"))
    with pytest.raises(ConfigError, match="runs on torch only"):
        build_extractor(ExtractorConfig(model="disk", runtime="onnxruntime"))


# -- LightGlue with fused cross-attention ---------------------------------------------------------
@pytest.mark.slow  # two extractions and four LightGlue passes on real photos (~10 s under load)
def test_lightglue_sdpa_cross_attention_matches_like_einsum():
    """options.attention=sdpa swaps in semloc's FusedCrossAttention on the packaged weights: on two
    Lund door photos, with adaptive depth and point pruning on, the matches are the packaged
    einsum path's (identical on this pair; the bar is 99 % of either's matches identical)."""
    ex = build_extractor(ExtractorConfig(model="aliked", max_keypoints=512, resize_max=320, precision="float32"))
    f0, f1 = ex(read_image(LUND / "DSC_0001.JPG")), ex(read_image(LUND / "DSC_0002.JPG"))
    out = {}
    for attention in ATTENTIONS:
        conf = MatcherConfig(
            model="lightglue", features="aliked", precision="float32", options={"attention": attention}
        )
        matcher = build_matcher(conf)
        matcher.check({"family": "aliked", "descriptor_dim": 128})
        fused = [isinstance(layer.cross_attn, FusedCrossAttention) for layer in matcher.net.transformers]
        assert all(fused) if attention == "sdpa" else not any(fused)
        out[attention] = matcher._match(f0, f1)
        assert matcher_key(conf)["options"] == {"attention": attention}
    (m_e, s_e), (m_s, s_s) = out["einsum"], out["sdpa"]
    either, same = (m_e >= 0) | (m_s >= 0), (m_e >= 0) & (m_e == m_s)
    assert (m_e >= 0).sum() > 100 and same.sum() >= 0.99 * either.sum()
    np.testing.assert_allclose(s_s[same], s_e[same], atol=1e-3)
    assert "options" not in matcher_key(MatcherConfig(model="lightglue", features="aliked"))
    with pytest.raises(ConfigError, match="options.attention"):
        build_matcher(MatcherConfig(model="lightglue", features="aliked", options={"attention": "flash"}))
