"""Nearest-neighbour matching with optional mutual check, ratio test and distance threshold."""

from __future__ import annotations

import numpy as np
import torch

from semloc.matching.base import MATCHERS, Matcher


def nearest_neighbours(
    d0: np.ndarray,
    d1: np.ndarray,
    mutual: bool = True,
    ratio_threshold: float = 0.0,
    distance_threshold: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Match descriptor rows (L2-normalised or not) of ``d0`` to ``d1``.

    Returns ``(matches0, scores0)``; the score is the cosine-like similarity ``1 - dist²/2`` of
    L2-normalised descriptors (higher is better).
    """
    t0 = torch.from_numpy(np.ascontiguousarray(d0, np.float32))
    t1 = torch.from_numpy(np.ascontiguousarray(d1, np.float32))
    t0 = torch.nn.functional.normalize(t0, dim=1)
    t1 = torch.nn.functional.normalize(t1, dim=1)
    sim = t0 @ t1.T
    k = 2 if (ratio_threshold > 0 and t1.shape[0] > 1) else 1
    top_sim, top_idx = sim.topk(k, dim=1)
    dist = torch.sqrt(torch.clamp(2 - 2 * top_sim, min=0))
    m0 = top_idx[:, 0].clone()
    valid = torch.ones_like(m0, dtype=torch.bool)
    if k == 2:
        valid &= dist[:, 0] <= ratio_threshold * dist[:, 1]
    if distance_threshold > 0:
        valid &= dist[:, 0] <= distance_threshold
    if mutual:
        m1 = sim.argmax(dim=0)
        valid &= m1[m0] == torch.arange(len(m0))
    scores = top_sim[:, 0]
    m0[~valid] = -1
    return m0.numpy().astype(np.int32), torch.where(valid, scores, torch.zeros_like(scores)).numpy()


@MATCHERS.register("nn")
class NearestNeighbor(Matcher):
    """Mutual nearest neighbour with ratio test and/or distance threshold; any descriptor."""

    uses = ("mutual", "ratio_threshold", "distance_threshold")

    name = "nn"

    def _match(self, f0, f1):
        with torch.inference_mode():
            return nearest_neighbours(
                f0.descriptors,
                f1.descriptors,
                mutual=self.conf.mutual,
                ratio_threshold=self.conf.ratio_threshold,
                distance_threshold=self.conf.distance_threshold,
            )
