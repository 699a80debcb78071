"""Image loading: formats, bit depths, alpha, EXIF orientation, and bad files (alone and in a batch)."""

from __future__ import annotations

import logging

import cv2
import h5py
import numpy as np
import pytest
from PIL import Image, ImageOps

from semloc.cli import main as cli_main
from semloc.features.base import ExtractorConfig
from semloc.features.extract import ExtractionFailed, extract
from semloc.io.exif import orient_array
from semloc.io.h5 import list_entries
from semloc.io.images import ImageReadError, image_size, list_images, read_image
from semloc.testing import skimage_photo

ORIENTATION = 0x0112


@pytest.fixture(scope="module")
def photo_u8() -> np.ndarray:
    """A real 96×64 RGB photo as uint8."""
    img = cv2.resize(skimage_photo("coffee"), (96, 64), interpolation=cv2.INTER_AREA)
    return np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)


def _save_with_orientation(path, arr: np.ndarray, orientation: int) -> None:
    img = Image.fromarray(arr)
    exif = img.getexif()
    exif[ORIENTATION] = orientation
    img.save(path, exif=exif, quality=95)


# -- formats and bit depths -------------------------------------------------------------------
def test_png_rgb_exact(tmp_path, photo_u8):
    Image.fromarray(photo_u8).save(tmp_path / "a.png")
    img = read_image(tmp_path / "a.png")
    assert img.dtype == np.float32 and img.shape == (64, 96, 3)
    np.testing.assert_allclose(img, photo_u8 / 255.0, atol=1e-6)


def test_jpeg_rgb(tmp_path, photo_u8):
    Image.fromarray(photo_u8).save(tmp_path / "a.jpg", quality=95)
    img = read_image(tmp_path / "a.jpg")
    assert img.shape == (64, 96, 3) and 0 <= img.min() and img.max() <= 1
    assert np.abs(img - photo_u8 / 255.0).mean() < 0.03


def test_grayscale_png_as_rgb_and_gray(tmp_path, photo_u8):
    gray = cv2.cvtColor(photo_u8, cv2.COLOR_RGB2GRAY)
    Image.fromarray(gray).save(tmp_path / "g.png")
    rgb = read_image(tmp_path / "g.png")
    assert rgb.shape == (64, 96, 3)
    np.testing.assert_array_equal(rgb[..., 0], rgb[..., 2])
    g = read_image(tmp_path / "g.png", grayscale=True)
    assert g.shape == (64, 96)
    np.testing.assert_allclose(g, gray / 255.0, atol=1e-6)


def test_rgb_to_grayscale(tmp_path, photo_u8):
    Image.fromarray(photo_u8).save(tmp_path / "a.png")
    g = read_image(tmp_path / "a.png", grayscale=True)
    expected = (photo_u8 / 255.0) @ np.array([0.299, 0.587, 0.114])
    np.testing.assert_allclose(g, expected, atol=1e-5)


def test_rgba_composited_over_black(tmp_path, photo_u8):
    alpha = np.zeros(photo_u8.shape[:2], np.uint8)
    alpha[:, 32:64] = 128
    alpha[:, 64:] = 255
    Image.fromarray(np.dstack([photo_u8, alpha])).save(tmp_path / "a.png")
    img = read_image(tmp_path / "a.png")
    assert img.shape == (64, 96, 3)
    assert img[:, :32].max() == 0.0  # fully transparent → black
    np.testing.assert_allclose(img[:, 64:], photo_u8[:, 64:] / 255.0, atol=1e-6)
    np.testing.assert_allclose(img[:, 32:64], photo_u8[:, 32:64] / 255.0 * 128 / 255.0, atol=1e-6)


def test_palette_png(tmp_path, photo_u8):
    Image.fromarray(photo_u8).convert("P", palette=Image.Palette.ADAPTIVE).save(tmp_path / "p.png")
    img = read_image(tmp_path / "p.png")
    assert img.shape == (64, 96, 3)
    assert np.abs(img - photo_u8 / 255.0).mean() < 0.05


def test_16bit_gray_keeps_precision(tmp_path):
    rng = np.random.default_rng(0)
    values = rng.integers(0, 65536, size=(40, 50), dtype=np.uint16)
    cv2.imwrite(str(tmp_path / "g16.png"), values)
    img = read_image(tmp_path / "g16.png", grayscale=True)
    np.testing.assert_allclose(img, values / 65535.0, atol=1e-7)
    # a dark 16-bit image (all values <= 255) must not be mistaken for an 8-bit one
    cv2.imwrite(str(tmp_path / "dark16.png"), (values % 200).astype(np.uint16))
    dark = read_image(tmp_path / "dark16.png", grayscale=True)
    np.testing.assert_allclose(dark, (values % 200) / 65535.0, atol=1e-7)


@pytest.mark.parametrize("channels", [3, 4])
def test_16bit_colour_keeps_precision(tmp_path, channels):
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 65536, size=(30, 40, 3), dtype=np.uint16)
    rgb[0, 0] = (1000, 1001, 1002)  # differences an 8-bit decode would erase
    if channels == 4:
        pixels = np.dstack([rgb, np.full((30, 40), 65535, np.uint16)])
        cv2.imwrite(str(tmp_path / "c16.png"), cv2.cvtColor(pixels, cv2.COLOR_RGBA2BGRA))
    else:
        cv2.imwrite(str(tmp_path / "c16.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    img = read_image(tmp_path / "c16.png")
    assert img.shape == (30, 40, 3)
    np.testing.assert_allclose(img, rgb / 65535.0, atol=1e-7)
    assert len(np.unique(img[0, 0])) == 3


# -- EXIF orientation -------------------------------------------------------------------------
@pytest.mark.parametrize("orientation,rotate", [(6, -1), (8, 1), (3, 2)])
def test_exif_orientation_applied(tmp_path, photo_u8, orientation, rotate):
    path = tmp_path / f"o{orientation}.jpg"
    _save_with_orientation(path, photo_u8, orientation)
    stored = np.asarray(Image.open(path).convert("RGB"))  # pixels as stored, orientation ignored
    img = read_image(path)
    expected = np.rot90(stored, rotate) / 255.0
    assert img.shape == expected.shape
    np.testing.assert_allclose(img, expected, atol=1e-6)
    assert image_size(path) == (img.shape[1], img.shape[0])
    if orientation in (6, 8):
        assert img.shape[:2] == (96, 64)  # portrait after rotation


def test_features_of_rotated_jpeg_are_in_displayed_pixels(tmp_path, photo_u8):
    root = tmp_path / "imgs"
    root.mkdir()
    _save_with_orientation(root / "r.jpg", photo_u8, 6)
    out = extract(root, SIFT_SMALL, tmp_path / "f.h5")
    with h5py.File(out) as fh:
        np.testing.assert_array_equal(fh["r.jpg/image_size"][()], [64, 96])  # (w, h) as displayed
        kpts = fh["r.jpg/keypoints"][()]
    assert len(kpts) > 0 and kpts[:, 0].max() <= 63 and kpts[:, 1].max() <= 95


def test_orient_matches_pil_for_all_orientations():
    arr = np.arange(5 * 7 * 3, dtype=np.uint8).reshape(5, 7, 3)
    for orientation in range(1, 9):
        img = Image.fromarray(arr)
        img.getexif()[ORIENTATION] = orientation  # the cached Exif that exif_transpose reads
        expected = np.asarray(ImageOps.exif_transpose(img))
        np.testing.assert_array_equal(orient_array(arr, orientation), expected, err_msg=f"orientation {orientation}")


# -- bad files --------------------------------------------------------------------------------
def _bad_files(root, photo_u8) -> dict[str, bytes]:
    Image.fromarray(photo_u8).save(root / "_ok.jpg", quality=90)
    good_jpeg = (root / "_ok.jpg").read_bytes()
    Image.fromarray(photo_u8).save(root / "_ok.png")
    good_png = (root / "_ok.png").read_bytes()
    (root / "_ok.jpg").unlink()
    (root / "_ok.png").unlink()
    return {
        "garbage.jpg": np.random.default_rng(0).integers(0, 256, 2000, dtype=np.uint8).tobytes(),
        "truncated.jpg": good_jpeg[: len(good_jpeg) // 2],
        "truncated.png": good_png[: len(good_png) // 2],
        "empty.png": b"",
    }


def test_corrupt_files_raise_naming_the_file(tmp_path, photo_u8):
    for name, data in _bad_files(tmp_path, photo_u8).items():
        path = tmp_path / name
        path.write_bytes(data)
        with pytest.raises(ImageReadError) as info:
            read_image(path)
        assert info.value.path == path
        assert str(path) in str(info.value)
    with pytest.raises(ImageReadError, match="does not exist"):
        read_image(tmp_path / "missing.png")


def test_list_images(tmp_path, photo_u8):
    (tmp_path / "sub" / "deeper").mkdir(parents=True)
    for name in ["b.png", "a.JPG", "sub/c.jpeg", "sub/deeper/d.png"]:
        Image.fromarray(photo_u8).save(tmp_path / name, format="PNG")
    (tmp_path / "notes.txt").write_text("not an image")
    assert list_images(tmp_path) == ["a.JPG", "b.png", "sub/c.jpeg", "sub/deeper/d.png"]
    with pytest.raises(FileNotFoundError):
        list_images(tmp_path / "nope")


@pytest.fixture()
def mixed_folder(tmp_path, photo_u8):
    """Three good images and four bad ones."""
    root = tmp_path / "images"
    root.mkdir()
    for name, data in _bad_files(root, photo_u8).items():
        (root / name).write_bytes(data)
    for i in range(3):
        Image.fromarray(np.roll(photo_u8, 7 * i, axis=1)).save(root / f"good{i}.png")
    return root


SIFT_SMALL = ExtractorConfig(model="sift", max_keypoints=200, resize_max=0, grayscale=True, remove_borders=0)


def test_batch_goes_on_and_lists_failures(mixed_folder, tmp_path):
    out = tmp_path / "feats.h5"
    with pytest.raises(ExtractionFailed) as info:
        extract(mixed_folder, SIFT_SMALL, out)
    bad = {"garbage.jpg", "truncated.jpg", "truncated.png", "empty.png"}
    assert set(info.value.failures) == bad
    for name in bad:
        assert name in str(info.value)
    assert sorted(list_entries(out)) == ["good0.png", "good1.png", "good2.png"]


def test_strict_stops_at_first_failure(mixed_folder, tmp_path):
    out = tmp_path / "feats.h5"
    with pytest.raises(ImageReadError) as info:
        extract(mixed_folder, SIFT_SMALL, out, strict=True)
    assert info.value.path.name == "empty.png"  # names are processed in sorted order
    with h5py.File(out) as fh:  # nothing after the failure was processed
        assert "good0.png" not in fh and "truncated.png" not in fh


@pytest.mark.parametrize("strict", [False, True])
def test_cli_nonzero_and_names_file(mixed_folder, tmp_path, caplog, strict):
    args = ["extract", "--images", str(mixed_folder), "--output", str(tmp_path / "f.h5"), "--preset", "sift"]
    args += ["--set", "max_keypoints=100", "--set", "resize_max=0"] + (["--strict"] if strict else [])
    with caplog.at_level(logging.ERROR):
        rc = cli_main(args)
    assert rc != 0
    assert "empty.png" in caplog.text
    if not strict:
        assert "truncated.jpg" in caplog.text and "garbage.jpg" in caplog.text
