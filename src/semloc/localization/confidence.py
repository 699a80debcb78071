"""A calibrated confidence for a pose: the probability that it is within (0.5 m, 5°) of the truth.

A logistic model of four numbers every estimate has — ``log(inliers)``, the inlier ratio,
``log10`` of the rotation uncertainty (degrees) and ``log10`` of the position uncertainty over the
scene depth (:mod:`semloc.localization.uncertainty`) — fit (:func:`fit_confidence`, Newton's
method with a small ridge term) on the poses of a rendered benchmark run and stored as the
packaged table ``confidence.json`` with its provenance (dataset, seed, date, the run's settings)
and its calibration table (predicted vs observed per bin). ``benchmarks/fit_confidence.py``
produces it; docs/ownplace.md shows the table.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from functools import lru_cache
from importlib import resources
from typing import Any

import numpy as np

TABLE = "confidence.json"
#: the feature names, in the order of the table's coefficients (after the intercept)
FEATURES = ("log_inliers", "inlier_ratio", "log10_rotation_uncertainty_deg", "log10_position_uncertainty_ratio")
#: uncertainties are clipped to this range before the logarithm (0 and inf stay finite)
_CLIP = (1e-6, 1e3)


def features(num_inliers: int, inlier_ratio: float, rotation_deg: float, position_ratio: float) -> np.ndarray:
    """The model's inputs of one pose estimate (``FEATURES`` order)."""
    lo, hi = _CLIP
    return np.array(
        [
            math.log(max(int(num_inliers), 1)),
            float(min(max(inlier_ratio, 0.0), 1.0)),
            math.log10(min(max(rotation_deg, lo), hi)) if math.isfinite(rotation_deg) else math.log10(hi),
            math.log10(min(max(position_ratio, lo), hi)) if math.isfinite(position_ratio) else math.log10(hi),
        ]
    )


@lru_cache(maxsize=1)
def load_table() -> dict[str, Any] | None:
    """The packaged fit (coefficients, provenance, calibration table); None before one was fit."""
    path = resources.files("semloc.localization").joinpath(TABLE)
    if not path.is_file():
        return None
    return json.loads(path.read_text())


def _sigmoid(z: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.clip(z, -50, 50)))


def predict(X: np.ndarray, coef: Sequence[float], mean: Sequence[float], scale: Sequence[float]) -> np.ndarray:
    """Probabilities of the logistic model for (N, 4) features (standardised by ``mean``/``scale``)."""
    Z = (np.atleast_2d(X) - np.asarray(mean)) / np.asarray(scale)
    c = np.asarray(coef, np.float64)
    return _sigmoid(c[0] + Z @ c[1:])


def pose_confidence(num_inliers: int, inlier_ratio: float, rotation_deg: float, position_ratio: float) -> float | None:
    """The calibrated probability that an estimate with these numbers is within (0.5 m, 5°) (None
    without a packaged fit)."""
    t = load_table()
    if t is None:
        return None
    x = features(num_inliers, inlier_ratio, rotation_deg, position_ratio)
    return round(float(predict(x, t["coef"], t["mean"], t["scale"])[0]), 4)


def fit_confidence(X: np.ndarray, y: np.ndarray, ridge: float = 1e-2, iterations: int = 50) -> dict[str, Any]:
    """Logistic regression of ``y`` (1 = within the threshold) on the (N, 4) features ``X``
    (standardised; intercept not penalised) → {coef, mean, scale}."""
    X = np.asarray(X, np.float64)
    y = np.asarray(y, np.float64)
    if len(X) < 10 or y.min() == y.max():
        raise ValueError(
            f"fit_confidence: need at least 10 samples of both outcomes, got {len(X)} ({int(y.sum())} positive)"
        )
    mean, scale = X.mean(0), X.std(0)
    scale[scale < 1e-9] = 1.0
    A = np.hstack([np.ones((len(X), 1)), (X - mean) / scale])
    w = np.zeros(A.shape[1])
    penalty = np.diag([0.0] + [ridge * len(X)] * (A.shape[1] - 1))
    for _ in range(iterations):
        p = _sigmoid(A @ w)
        grad = A.T @ (p - y) + penalty @ w
        H = (A * (p * (1 - p))[:, None]).T @ A + penalty + 1e-9 * np.eye(A.shape[1])
        step = np.linalg.solve(H, grad)
        w -= step
        if np.abs(step).max() < 1e-10:
            break
    return {"coef": w.tolist(), "mean": mean.tolist(), "scale": scale.tolist()}


def calibration_table(
    p: np.ndarray, y: np.ndarray, edges: Sequence[float] = (0, 0.2, 0.4, 0.6, 0.8, 0.9, 1.0)
) -> list[dict]:
    """Per confidence bin: count, mean predicted confidence, observed share within the threshold."""
    rows = []
    p, y = np.asarray(p, np.float64), np.asarray(y, np.float64)
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        sel = (p >= lo) & ((p < hi) if hi < 1.0 else (p <= hi))
        if sel.any():
            rows.append(
                {
                    "bin": [lo, hi],
                    "count": int(sel.sum()),
                    "predicted": round(float(p[sel].mean()), 3),
                    "observed": round(float(y[sel].mean()), 3),
                }
            )
    return rows
