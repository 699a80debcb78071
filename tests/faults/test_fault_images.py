"""Case 4: odd images (1x1 with ALIKED, under 17 px with DISK, a 14000x14000 PNG) do not abort a run.

Too-small images get zero keypoints (logged with the reason); an image over the pixel limit
(``features.max_pixels``) is a per-image failure: the others are extracted, one summary line at the
end, ``semloc extract`` exits 1 (some images failed, docs/reliability.md)."""

from __future__ import annotations

import logging
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from semloc.cli import main
from semloc.features.extract import read_features
from semloc.io.h5 import list_entries
from semloc.testing import save_png, skimage_photo

pytestmark = pytest.mark.faults


def _photos(root: Path, n: int = 2, size: tuple[int, int] = (128, 96)) -> list[str]:
    names = []
    for i, name in enumerate(["astronaut", "coffee", "chelsea"][:n]):
        img = cv2.resize(skimage_photo(name), size, interpolation=cv2.INTER_AREA)
        save_png(root / f"good{i}.png", img)
        names.append(f"good{i}.png")
    return names


def write_huge_png(path: Path, width: int = 14000, height: int = 14000) -> Path:
    """A valid grayscale PNG of width x height black pixels, streamed (a few hundred KB on disk)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    comp = zlib.compressobj(9)
    row = b"\0" * (width + 1)  # filter byte + pixels
    idat = b"".join(comp.compress(row) for _ in range(height)) + comp.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b""))
    return path


def _extract(caplog, images: Path, out: Path, preset: str, *sets: str) -> tuple[int, list[str]]:
    argv = ["extract", "--images", str(images), "--output", str(out), "--preset", preset]
    for s in ("resize_max=0", "max_keypoints=256", *sets):
        argv += ["--set", s]
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        rc = main(argv)
    return rc, [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]


@pytest.mark.parametrize(
    ("preset", "small"),
    [("aliked-n16", [(1, 1), (1, 40)]), ("disk", [(1, 1), (16, 16), (16, 64), (64, 12)])],
)
def test_images_too_small_for_the_model_get_zero_keypoints(tmp_path, caplog, preset, small):
    images = tmp_path / "images"
    images.mkdir()
    good = _photos(images)
    tiny = []
    for w, h in small:
        save_png(images / f"tiny_{w}x{h}.png", np.full((h, w, 3), 0.5, np.float32))
        tiny.append(f"tiny_{w}x{h}.png")
    if preset == "disk":  # 17 px is enough for DISK: it runs (no skip)
        save_png(images / "edge_17x40.png", cv2.resize(skimage_photo("camera"), (17, 40))[..., None].repeat(3, 2))
    rc, messages = _extract(caplog, images, tmp_path / "f.h5", preset)
    assert rc == 0, messages
    stored = set(list_entries(tmp_path / "f.h5"))
    assert set(good + tiny) <= stored
    for name in tiny:
        assert len(read_features(tmp_path / "f.h5", name)) == 0
        assert any(name in m and "smaller than" in m for m in messages), messages
    for name in good:
        assert len(read_features(tmp_path / "f.h5", name)) > 20
    if preset == "disk":
        assert not any("edge_17x40" in m for m in messages)


def test_a_decompression_bomb_is_a_per_image_failure(tmp_path, caplog):
    images = tmp_path / "images"
    images.mkdir()
    good = _photos(images, 3)
    write_huge_png(images / "huge.png")
    out = tmp_path / "f.h5"
    rc, messages = _extract(caplog, images, out, "sift")
    assert rc == 1  # documented: some images failed, the others were extracted
    assert sorted(list_entries(out)) == good
    errors = [m for m in messages if "huge.png" in m]
    assert any("14000x14000" in m and "max_pixels" in m for m in errors), messages
    summary = messages[-1]
    assert "\n" not in summary and "1 of 4 image(s) failed" in summary and "huge.png" in summary
    # the rerun only retries the failed image and keeps the rest
    before = {n: read_features(out, n).keypoints.copy() for n in good}
    rc, messages = _extract(caplog, images, out, "sift")
    assert rc == 1 and messages[-1].startswith("1 of 1 image(s) failed")
    assert all(np.array_equal(read_features(out, n).keypoints, before[n]) for n in good)


def test_the_pixel_limit_is_configurable(tmp_path, caplog):
    images = tmp_path / "images"
    images.mkdir()
    _photos(images, 2, size=(128, 96))  # 12288 pixels each
    save_png(images / "small.png", cv2.resize(skimage_photo("coffee"), (64, 48)))  # 3072 pixels
    rc, messages = _extract(caplog, images, tmp_path / "f.h5", "sift", "max_pixels=5000")
    assert rc == 1
    assert list_entries(tmp_path / "f.h5") == ["small.png"]
    assert "2 of 3 image(s) failed" in messages[-1]
    rc, messages = _extract(caplog, images, tmp_path / "g.h5", "sift", "max_pixels=0")
    assert rc == 2 and "max_pixels" in messages[-1]
