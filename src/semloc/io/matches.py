"""The matches layout in memory (hloc's ``matches0``): one function, shared by the matches files
(:mod:`semloc.io.h5`), the on-demand matcher and the in-memory localizer. No file access here."""

from __future__ import annotations

import numpy as np


def matches0_to_pairs(m0: np.ndarray) -> np.ndarray:
    """``matches0`` (for each keypoint of image 0 its index in image 1, or -1) → (M, 2) int64
    (index in image 0, index in image 1) pairs."""
    m0 = np.asarray(m0).astype(np.int64, copy=False)
    idx0 = np.flatnonzero(m0 >= 0)
    return np.stack([idx0, m0[idx0]], -1)
