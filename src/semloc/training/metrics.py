"""Detector metrics: mean average precision against ground-truth points (thesis Table 9.1) and
repeatability under a known homography (thesis Table 9.2)."""

from __future__ import annotations

from dataclasses import dataclass
from dataclasses import field as dc_field

import numpy as np
from scipy.spatial import cKDTree

from semloc.training.homographies import inside, warp_points


def match_detections(pred: np.ndarray, scores: np.ndarray, gt: np.ndarray, dist: float) -> np.ndarray:
    """Greedy, best score first: each prediction is a true positive if an unused ground-truth point
    lies within ``dist`` px. Returns a bool array aligned with ``pred``."""
    tp = np.zeros(len(pred), bool)
    if len(pred) == 0 or len(gt) == 0:
        return tp
    d = np.linalg.norm(pred[:, None, :] - gt[None, :, :], axis=-1)
    used = np.zeros(len(gt), bool)
    for i in np.argsort(-scores, kind="stable"):
        cand = np.where(~used & (d[i] <= dist))[0]
        if len(cand):
            j = cand[np.argmin(d[i, cand])]
            used[j] = True
            tp[i] = True
    return tp


@dataclass
class APAccumulator:
    """Collects detections of many images; :meth:`value` is the dataset-level average precision
    (area under the precision–recall curve as the score threshold sweeps)."""

    dist: float = 2.0
    scores: list[np.ndarray] = dc_field(default_factory=list)
    tps: list[np.ndarray] = dc_field(default_factory=list)
    n_gt: int = 0

    def add(self, pred: np.ndarray, scores: np.ndarray, gt: np.ndarray) -> None:
        pred = np.asarray(pred, np.float64).reshape(-1, 2)
        gt = np.asarray(gt, np.float64).reshape(-1, 2)
        scores = np.asarray(scores, np.float64).reshape(-1)
        self.scores.append(scores)
        self.tps.append(match_detections(pred, scores, gt, self.dist))
        self.n_gt += len(gt)

    def curve(self) -> tuple[np.ndarray, np.ndarray]:
        """(precision, recall) at every rank of the pooled detections."""
        if not self.scores:
            return np.zeros(0), np.zeros(0)
        scores = np.concatenate(self.scores)
        tps = np.concatenate(self.tps)
        order = np.argsort(-scores, kind="stable")
        tp_cum = np.cumsum(tps[order])
        precision = tp_cum / np.arange(1, len(order) + 1)
        recall = tp_cum / max(self.n_gt, 1)
        return precision, recall

    def value(self) -> float:
        precision, recall = self.curve()
        if len(precision) == 0 or self.n_gt == 0:
            return 0.0
        # step integral: precision at each rank times the recall it adds
        d_recall = np.diff(np.concatenate([[0.0], recall]))
        return float(np.sum(precision * d_recall))


def repeatability(
    kp0: np.ndarray,
    kp1: np.ndarray,
    H: np.ndarray,
    size0: tuple[int, int],
    size1: tuple[int, int],
    dist: float = 3.0,
) -> float:
    """Share of points seen in both images that are re-detected within ``dist`` px (SuperPoint's
    definition): points are kept only where their warp lands inside the other image, and
    ``(correct0 + correct1) / (n0 + n1)``. ``H`` maps image 0 to image 1; sizes are (w, h)."""
    kp0 = np.asarray(kp0, np.float64).reshape(-1, 2)
    kp1 = np.asarray(kp1, np.float64).reshape(-1, 2)
    w0 = warp_points(H, kp0)
    w1 = warp_points(np.linalg.inv(H), kp1)
    keep0 = inside(w0, *size1)
    keep1 = inside(w1, *size0)
    a, b = w0[keep0], kp1[keep1]  # both in image 1
    n = len(a) + len(b)
    if n == 0:
        return 0.0
    if len(a) == 0 or len(b) == 0:
        return 0.0
    d_ab, _ = cKDTree(b).query(a)
    d_ba, _ = cKDTree(a).query(b)
    return float(((d_ab <= dist).sum() + (d_ba <= dist).sum()) / n)
