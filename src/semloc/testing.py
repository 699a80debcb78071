"""Test and benchmark data: real photos (scikit-image's bundled images) with known homographies.

Used by the test suite and ``benchmarks/``; importable so users can check a new extractor the same way.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def skimage_photo(name: str) -> np.ndarray:
    """A bundled scikit-image photo as float32 RGB in [0, 1] (no download: shipped with the package)."""
    from skimage import data

    img = getattr(data, name)()
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    img = img[..., :3]
    return (img.astype(np.float32) / 255.0) if img.dtype == np.uint8 else img.astype(np.float32)


def random_homography(width: int, height: int, rng: np.random.Generator, strength: float = 0.15) -> np.ndarray:
    """A moderate random homography: jitter the four corners by up to ``strength`` of the size."""
    src = np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], np.float32)
    jitter = rng.uniform(-strength, strength, size=(4, 2)) * np.array([width, height]) * 0.5
    dst = (src + jitter).astype(np.float32)
    return cv2.getPerspectiveTransform(src, dst).astype(np.float64)


def photometric(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Brightness/contrast/gamma change plus mild noise."""
    gain = rng.uniform(0.7, 1.3)
    bias = rng.uniform(-0.08, 0.08)
    gamma = rng.uniform(0.8, 1.25)
    out = np.clip(img * gain + bias, 0, 1) ** gamma
    out = out + rng.normal(0, 0.01, size=out.shape)
    return np.clip(out, 0, 1).astype(np.float32)


def homography_pair(
    name: str = "astronaut", seed: int = 0, size: tuple[int, int] = (640, 480), strength: float = 0.15
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(image0, image1, H) with ``x1 ~ H @ x0``; image1 is warped and photometrically changed."""
    rng = np.random.default_rng(seed)
    img = cv2.resize(skimage_photo(name), size, interpolation=cv2.INTER_AREA)
    H = random_homography(size[0], size[1], rng, strength)
    warped = cv2.warpPerspective(img, H, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return img, photometric(warped, rng), H


def warp_points(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    pts_h = np.concatenate([pts, np.ones((len(pts), 1))], 1) @ H.T
    return pts_h[:, :2] / pts_h[:, 2:3]


def match_precision(kp0: np.ndarray, kp1: np.ndarray, matches: np.ndarray, H: np.ndarray, thresh: float = 3.0) -> float:
    """Share of matches (M×2 indices) whose keypoint in image 1 is within ``thresh`` px of H·kp0."""
    if len(matches) == 0:
        return 0.0
    proj = warp_points(H, kp0[matches[:, 0]].astype(np.float64))
    err = np.linalg.norm(proj - kp1[matches[:, 1]], axis=1)
    return float(np.mean(err <= thresh))


def save_png(path: str | Path, img: np.ndarray) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arr = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8) if img.dtype != np.uint8 else img
    if arr.ndim == 3:
        arr = cv2.cvtColor(arr, cv2.COLOR_RGB2BGR)
    cv2.imwrite(str(path), arr)
    return path


#: SIFT at 320 px (512 keypoints, grayscale) + nearest-neighbour matching: the cheapest learned-model-free
#: features for a whole pipeline on the tiny benchmark (seconds per run, no network); `--set` overrides
SIFT_NN_FEATURES = [
    "features.model=sift",
    "features.variant=",
    "features.max_keypoints=512",
    "features.resize_max=320",
    "features.grayscale=true",
    "features.remove_borders=0",
    "matching.model=nn",
    "matching.features=",
    "mapping.num_threads=1",
]
#: the same with Lowe's ratio test (0.8) on the nearest neighbours
SIFT_NN_RATIO = [*SIFT_NN_FEATURES, "matching.ratio_threshold=0.8"]

#: a cheap map of the Lund door photos (tests, benchmarks and figure scripts): OpenCV SIFT at full size
#: (2048 keypoints, grayscale), mutual nearest neighbours with the ratio test, 4 retrieved images
LUND_SIFT_MAP = [
    "features.model=sift",
    "features.variant=",
    "features.max_keypoints=2048",
    "features.resize_max=0",
    "features.grayscale=true",
    "matching.model=nn",
    "matching.features=",
    "matching.ratio_threshold=0.8",
    "matching.mutual=true",
    "retrieval.num_loc=4",
    "retrieval.num_clusters=32",
    "mapping.num_threads=1",
]


def with_overrides(base: list[str], *changes: str) -> list[str]:
    """``base`` (``key=value`` overrides) with the keys of ``changes`` replaced by theirs."""
    keys = {c.split("=", 1)[0] for c in changes}
    return [kv for kv in base if kv.split("=", 1)[0] not in keys] + list(changes)


def strip_exif(src: str | Path, dst: str | Path) -> Path:
    """Copy a JPEG without its APP1 (EXIF/XMP) segments, as a photo that passed through a messenger or
    a web upload arrives; the compressed image data is untouched."""
    data = Path(src).read_bytes()
    if data[:2] != b"\xff\xd8":
        raise ValueError(f"{src}: not a JPEG")
    out, i = bytearray(b"\xff\xd8"), 2
    while i < len(data):
        if data[i] != 0xFF:
            raise ValueError(f"{src}: broken JPEG segment at byte {i}")
        marker = data[i + 1]
        if marker == 0xDA:  # start of scan: the rest is image data
            out += data[i:]
            break
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        if marker != 0xE1:
            out += data[i : i + 2 + length]
        i += 2 + length
    Path(dst).write_bytes(bytes(out))
    return Path(dst)
