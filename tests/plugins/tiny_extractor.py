"""A whole extractor plug-in in one file (used by tests/test_core.py): corners of a coarse grid with
the grey values around them as descriptors. Registering it is all it takes to use it everywhere."""

from __future__ import annotations

import numpy as np

from semloc.features.base import EXTRACTORS, Extractor


@EXTRACTORS.register("tiny-grid")
class TinyGrid(Extractor):
    """Grid points every ``options['step']`` pixels; 5×5 grey patch descriptors (25-D)."""

    uses = ("options",)
    descriptor_dim = 25
    family = "tiny-grid"

    def _extract(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        grey = image.mean(axis=2) if image.ndim == 3 else image
        step = int(self.conf.options.get("step", 16))
        h, w = grey.shape
        ys, xs = np.mgrid[step : h - step : step, step : w - step : step]
        kpts = np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float32)
        patches = np.stack([grey[y - 2 : y + 3, x - 2 : x + 3].ravel() for x, y in kpts.astype(int)])
        patches = patches - patches.mean(axis=1, keepdims=True)
        desc = patches / (np.linalg.norm(patches, axis=1, keepdims=True) + 1e-6)
        scores = np.abs(patches).mean(axis=1)
        return kpts, scores, desc
