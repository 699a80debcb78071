"""Real training images for homographic adaptation and SuperPoint: scikit-image's bundled photos,
the synthetic benchmark's images (with their Cityscapes label images) and any user folder.

Every source image yields ``crops_per_image`` deterministic crops of the training size (seeded),
each a :class:`TrainingImage` with a stable key (``skimage/camera#0``, ``<folder>/<name>#1``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import overload

import cv2
import numpy as np

from semloc.config import field
from semloc.io.images import list_images, read_image

logger = logging.getLogger(__name__)

#: Cityscapes labelIds of the dynamic groups (thesis Ch. 9): human 24–25, vehicle 26–33
DYNAMIC_LABEL_IDS: tuple[int, ...] = (24, 25, 26, 27, 28, 29, 30, 31, 32, 33)

#: scikit-image photos used for training (disjoint from :data:`EVALUATION_PHOTOS`)
TRAINING_PHOTOS: tuple[str, ...] = (
    "camera",
    "chelsea",
    "moon",
    "page",
    "text",
    "brick",
    "grass",
    "gravel",
    "immunohistochemistry",
    "hubble_deep_field",
    "retina",
    "horse",
    "colorwheel",
    "cell",
    "checkerboard",
)
#: scikit-image photos reserved for the HPatches-like evaluation set
EVALUATION_PHOTOS: tuple[str, ...] = ("astronaut", "coffee", "rocket", "clock", "coins", "stereo_motorcycle")


@dataclass
class ImageSourceConfig:
    height: int = field(240, help="height of the training crops")
    width: int = field(320, help="width of the training crops")
    crops_per_image: int = field(4, help="random crops per source image")
    skimage_photos: list[str] = field(list(TRAINING_PHOTOS), help="bundled scikit-image photos to use")
    folders: list[str] = field([], help="image folders (e.g. the benchmark's images, MS-COCO)")
    label_folders: list[str] = field(
        [], help="per folder: Cityscapes labelIds PNGs with the same relative names ('' = none)"
    )
    seed: int = field(0, help="seed of the crops")


@dataclass
class TrainingImage:
    key: str
    image: np.ndarray  # H×W float32 grayscale [0, 1]
    labels: np.ndarray | None  # H×W int labelIds or None


def skimage_gray(name: str) -> np.ndarray:
    """A bundled scikit-image photo as float32 grayscale (no download)."""
    from skimage import data

    img = getattr(data, name)()
    if isinstance(img, tuple):  # stereo_motorcycle: (left, right, disparity)
        img = img[0]
    img = np.asarray(img)
    if img.ndim == 3:
        img = img[..., :3].astype(np.float32)
        img = img @ np.array([0.299, 0.587, 0.114], np.float32)
    img = img.astype(np.float32)
    return img / 255.0 if img.max() > 1.0 else img


def random_crop(
    image: np.ndarray, labels: np.ndarray | None, size: tuple[int, int], rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray | None]:
    """Resize so the crop covers 50–100 % of the short side, then crop ``size`` (h, w) at random."""
    h, w = size
    ih, iw = image.shape[:2]
    base = max(h / ih, w / iw)
    scale = base * rng.uniform(1.0, max(1.0, min(2.0, min(ih / h, iw / w))))
    nh, nw = max(h, int(round(ih * scale))), max(w, int(round(iw * scale)))
    img = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    y0, x0 = int(rng.integers(0, nh - h + 1)), int(rng.integers(0, nw - w + 1))
    img = img[y0 : y0 + h, x0 : x0 + w]
    lab = None
    if labels is not None:
        lab = cv2.resize(labels.astype(np.uint8), (nw, nh), interpolation=cv2.INTER_NEAREST)[y0 : y0 + h, x0 : x0 + w]
    return np.ascontiguousarray(img, np.float32), lab


def _read_labels(path: Path) -> np.ndarray:
    lab = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if lab is None:
        raise FileNotFoundError(f"cannot read label image {path}")
    return lab if lab.ndim == 2 else lab[..., 0]


def list_sources(conf: ImageSourceConfig) -> list[tuple[str, Callable[[], tuple[np.ndarray, np.ndarray | None]]]]:
    """(source name, loader) for every source image; loaders return (gray image, labelIds or None)."""
    sources: list[tuple[str, Callable]] = []
    for name in conf.skimage_photos:
        sources.append((f"skimage/{name}", lambda n=name: (skimage_gray(n), None)))
    labels = list(conf.label_folders) + [""] * (len(conf.folders) - len(conf.label_folders))
    for folder, label_folder in zip(conf.folders, labels):
        root = Path(folder)
        for rel in list_images(root):

            def load(r=rel, root=root, lf=label_folder):
                img = read_image(root / r, grayscale=True)
                lab = None
                if lf:
                    lab_path = Path(lf) / Path(r).with_suffix(".png")
                    lab = _read_labels(lab_path)
                    if lab.shape[:2] != img.shape[:2]:
                        raise ValueError(
                            f"label image {lab_path} is {lab.shape[:2]}, image {root / r} is {img.shape[:2]}"
                        )
                return img, lab

            sources.append((f"{root.name}/{rel}", load))
    return sources


def training_images(conf: ImageSourceConfig) -> list[TrainingImage]:
    """All crops of all sources (deterministic in ``conf.seed``)."""
    out = []
    for s, (name, load) in enumerate(list_sources(conf)):
        image, labels = load()
        for k in range(conf.crops_per_image):
            rng = np.random.default_rng([conf.seed, s, k])
            img, lab = random_crop(image, labels, (conf.height, conf.width), rng)
            out.append(TrainingImage(f"{name}#{k}", img, lab))
    return out


@overload
def dynamic_mask(labels: np.ndarray, ids: tuple[int, ...] = ...) -> np.ndarray: ...
@overload
def dynamic_mask(labels: None, ids: tuple[int, ...] = ...) -> None: ...
@overload
def dynamic_mask(labels: np.ndarray | None, ids: tuple[int, ...] = ...) -> np.ndarray | None: ...
def dynamic_mask(labels: np.ndarray | None, ids: tuple[int, ...] = DYNAMIC_LABEL_IDS) -> np.ndarray | None:
    """Boolean mask of the dynamic classes in a labelIds image (None without labels)."""
    if labels is None:
        return None
    return np.isin(labels, ids)
