"""Issue 22: runtime caches in their place, ALIKED on ONNX Runtime / OpenVINO, LightGlue with fused
scaled-dot-product attention — each against the torch path on real photos."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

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
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "f.h5").is_file()
    assert sorted(p.name for p in system_tmp.iterdir()) == []
    assert (cache / "torchinductor").is_dir()  # where it went instead
