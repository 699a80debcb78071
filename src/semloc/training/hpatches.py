"""HPatches-layout image sequences: a reader, and a generator of an HPatches-like set from photos.

Layout (as in HPatches): one folder per sequence, ``i_*`` (illumination changes, identity
geometry) or ``v_*`` (viewpoint changes), each with ``1.ppm`` … ``6.ppm`` and text files
``H_1_2`` … ``H_1_6`` holding the 3×3 homography from image 1 to image k.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from semloc.io.atomic import atomic_path, atomic_write_text
from semloc.io.images import read_image
from semloc.training.data import EVALUATION_PHOTOS, skimage_gray
from semloc.training.homographies import HomographyConfig, sample_homography, warp_image

logger = logging.getLogger(__name__)


@dataclass
class Sequence:
    name: str
    kind: str  # "i" (illumination) or "v" (viewpoint)
    images: list[np.ndarray]  # grayscale float32, resized to the evaluation size
    homographies: list[np.ndarray]  # H from image 1 to image k (k = 2..6), in resized pixels


def _scale(sx: float, sy: float) -> np.ndarray:
    """Pixel-centre-preserving scaling: x' + .5 = (x + .5) s."""
    return np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]], np.float64)


def read_sequence(folder: Path, size: tuple[int, int] | None = (320, 240)) -> Sequence:
    """One sequence folder; images resized to ``size`` (w, h) with the homographies adapted."""
    kind = folder.name.split("_", 1)[0]
    if kind not in ("i", "v"):
        raise ValueError(f"{folder}: HPatches sequence names start with i_ or v_")
    images, scales = [], []
    for k in range(1, 7):
        path = next((folder / f"{k}{ext}" for ext in (".ppm", ".png", ".jpg") if (folder / f"{k}{ext}").exists()), None)
        if path is None:
            raise FileNotFoundError(f"{folder}: image {k}.ppm missing")
        img = read_image(path, grayscale=True)
        h, w = img.shape
        if size is not None:
            img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
            scales.append(_scale(size[0] / w, size[1] / h))
        else:
            scales.append(np.eye(3))
        images.append(img)
    Hs = []
    for k in range(2, 7):
        hp = folder / f"H_1_{k}"
        if not hp.is_file():
            raise FileNotFoundError(f"{folder}: homography file H_1_{k} missing")
        try:
            H = np.loadtxt(hp).reshape(3, 3)
        except ValueError as err:
            raise ValueError(f"{hp}: not a 3×3 matrix ({err})") from err
        Hs.append(scales[k - 1] @ H @ np.linalg.inv(scales[0]))
    return Sequence(folder.name, kind, images, Hs)


def read_hpatches(root: str | Path, size: tuple[int, int] | None = (320, 240)) -> list[Sequence]:
    """All ``i_*`` / ``v_*`` sequences under ``root`` (sorted)."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"HPatches folder not found: {root}")
    folders = sorted(p for p in root.iterdir() if p.is_dir() and p.name[:2] in ("i_", "v_"))
    if not folders:
        raise FileNotFoundError(f"{root}: no i_* or v_* sequence folders")
    return [read_sequence(f, size) for f in folders]


def _illumination(img: np.ndarray, rng: np.random.Generator, strength: float) -> np.ndarray:
    """A global + smooth spatially varying illumination change, gamma and sensor noise."""
    h, w = img.shape
    gain = np.exp(rng.uniform(-strength, strength))
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    direction = rng.normal(size=2)
    ramp = (xx / w - 0.5) * direction[0] + (yy / h - 0.5) * direction[1]
    out = img * gain * (1 + 0.6 * strength * ramp)
    out = np.clip(out, 0, 1) ** np.exp(rng.uniform(-0.5 * strength, 0.5 * strength))
    out = out + rng.normal(0, 0.01, out.shape)
    return np.clip(out, 0, 1).astype(np.float32)


def generate_hpatches_like(
    root: str | Path,
    photos: tuple[str, ...] | list[str] = EVALUATION_PHOTOS,
    seed: int = 0,
    size: tuple[int, int] = (320, 240),
    overwrite: bool = False,
) -> Path:
    """Write an ``i_<photo>`` and a ``v_<photo>`` sequence per scikit-image photo (seeded).

    Illumination sequences change brightness, gradient shading and gamma with growing strength;
    viewpoint sequences apply increasingly strong random homographies (plus mild illumination).
    Existing complete sequences are kept unless ``overwrite``.
    """
    root = Path(root)
    w, h = size
    for p, photo in enumerate(photos):
        base = cv2.resize(skimage_gray(photo), size, interpolation=cv2.INTER_AREA)
        for kind in ("i", "v"):
            folder = root / f"{kind}_{photo}"
            if not overwrite and (folder / "H_1_6").exists() and (folder / "6.ppm").exists():
                continue
            folder.mkdir(parents=True, exist_ok=True)
            rng = np.random.default_rng([seed, p, ord(kind)])
            _write_ppm(folder / "1.ppm", base)
            for k in range(2, 7):
                level = (k - 1) / 5
                if kind == "i":
                    H = np.eye(3)
                    img = _illumination(base, rng, 0.3 + 0.9 * level)
                else:
                    conf = HomographyConfig(
                        patch_ratio=0.8,
                        scale=(0.8, 1.0 + 0.4 * level),
                        rotation_deg=5 + 25 * level,
                        perspective=0.1 + 0.3 * level,
                        allow_border=True,
                    )
                    H = sample_homography(rng, w, h, conf)
                    img = _illumination(warp_image(base, H, size), rng, 0.15)
                _write_ppm(folder / f"{k}.ppm", img)
                atomic_write_text(
                    folder / f"H_1_{k}", "\n".join(" ".join(f"{v:.10e}" for v in row) for row in H) + "\n"
                )
    logger.info("HPatches-like set in %s (%d photos)", root, len(photos))
    return root


def _write_ppm(path: Path, gray: np.ndarray) -> None:
    arr = np.clip(gray * 255 + 0.5, 0, 255).astype(np.uint8)
    with atomic_path(path, suffix=".ppm") as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(arr, cv2.COLOR_GRAY2BGR)):
            raise OSError(f"cannot write {path}")
