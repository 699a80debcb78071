"""Image masking (thesis Chapter 8): black out the pixels of chosen groups before feature extraction.

    transform = MaskImages(masks_path, ["human", "vehicle"])
    extract(image_dir, conf, out, names=names, image_transform=transform)

Masked pixels become 0 (black), as in the thesis. The transform reads the masks file lazily and
keeps it open; it is picklable-free and meant for one process.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from semloc.semantics.masks import MaskReader


def apply_mask(image: np.ndarray, mask: np.ndarray, fill: float = 0.0) -> np.ndarray:
    """Copy of ``image`` (H×W or H×W×C) with the pixels where ``mask`` is set replaced by ``fill``."""
    if mask.shape != image.shape[:2]:
        raise ValueError(f"mask shape {mask.shape} does not match image shape {image.shape[:2]}")
    out = image.copy()
    out[mask] = fill
    return out


class MaskImages:
    """``image_transform(name, image)`` for :func:`semloc.features.extract.extract`."""

    def __init__(self, masks_path: str | Path, groups: Iterable[str], names: Iterable[str] | None = None):
        self.masks_path = Path(masks_path)
        self.groups = list(groups)
        self.names = set(names) if names is not None else None  # images to mask (None = all)
        self._reader = MaskReader(self.masks_path)

    def __call__(self, name: str, image: np.ndarray) -> np.ndarray:
        if not self.groups or (self.names is not None and name not in self.names):
            return image
        mask = self._reader.union(name, self.groups)
        if mask.shape != image.shape[:2]:
            raise ValueError(
                f"masks of {name!r} in {self.masks_path} are {mask.shape[1]}×{mask.shape[0]} px but the image is "
                f"{image.shape[1]}×{image.shape[0]}: masks must be made from the same images"
            )
        return apply_mask(image, mask)

    def close(self) -> None:
        self._reader.close()
