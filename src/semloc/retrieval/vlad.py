"""VLAD: k-means vocabulary, hard-assignment aggregation, normalisations and PCA whitening (numpy, float32).

VLAD (thesis Eq. 4.1-4.3): each local descriptor ``x`` is assigned to its nearest visual word ``c_i``
and the residuals ``x - c_i`` are summed per word, giving a K×D matrix. It is then

1. intra-normalised (each word's residual sum L2-normalised; Arandjelović & Zisserman, "All about VLAD"),
2. power-normalised (``sign(v) |v|^a``; Jégou et al.) and
3. L2-normalised as one K·D vector,

and optionally PCA-projected and whitened (Jégou & Chum, "Negative evidences...") then L2-normalised again.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TypedDict

import numpy as np

logger = logging.getLogger(__name__)

_EPS = 1e-12


def normalize_local(desc: np.ndarray, mode: str) -> np.ndarray:
    """Local descriptors N×D → float32, ``l2``-normalised, ``rootsift`` (L1 + sqrt) or unchanged (``none``)."""
    desc = np.asarray(desc, np.float32)
    if mode == "none" or len(desc) == 0:
        return desc
    if mode == "rootsift":
        desc = np.sqrt(np.abs(desc) / np.maximum(np.abs(desc).sum(1, keepdims=True), _EPS)) * np.sign(desc)
        return desc.astype(np.float32)
    if mode == "l2":
        return desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), _EPS)
    raise ValueError(f"unknown local descriptor normalisation {mode!r}")


def squared_norms(x: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", x, x)


def squared_distances(x: np.ndarray, c: np.ndarray, x_sq: np.ndarray | None = None) -> np.ndarray:
    """N×K squared Euclidean distances (float32, clipped at 0); ``x_sq`` = precomputed squared norms of x."""
    x_sq = squared_norms(x) if x_sq is None else x_sq
    d2 = (x @ (-2.0 * c).T) + x_sq[:, None] + squared_norms(c)[None]
    return np.maximum(d2, 0.0)


def nearest(x: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Index of the nearest centroid for each row of x (``||x||²`` does not change the argmin)."""
    return (x @ (-2.0 * c).T + squared_norms(c)[None]).argmin(1)


def cluster_sums(x: np.ndarray, assign: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(K×D sums of the rows of x per cluster, K counts), via a sparse one-hot product."""
    import scipy.sparse as sp

    n = len(x)
    onehot = sp.csr_matrix((np.ones(n, np.float32), (assign, np.arange(n))), shape=(k, n))
    return np.asarray(onehot @ x, np.float32), np.bincount(assign, minlength=k)


def _kmeanspp(x: np.ndarray, k: int, rng: np.random.Generator, x_sq: np.ndarray) -> np.ndarray:
    """k-means++ seeding (D² sampling)."""
    centers = np.empty((k, x.shape[1]), np.float32)
    centers[0] = x[rng.integers(len(x))]
    closest = squared_distances(x, centers[:1], x_sq)[:, 0]
    for i in range(1, k):
        total = float(closest.sum())
        if total <= 0:  # fewer distinct points than clusters
            idx = int(rng.integers(len(x)))
        else:
            idx = int(np.searchsorted(np.cumsum(closest, dtype=np.float64), rng.random() * total))
            idx = min(idx, len(x) - 1)
        centers[i] = x[idx]
        closest = np.minimum(closest, squared_distances(x, centers[i : i + 1], x_sq)[:, 0])
    return centers


def kmeans(x: np.ndarray, k: int, iterations: int = 25, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Seeded k-means (k-means++ init, Lloyd iterations) → (centroids K×D float32, assignment N).

    Deterministic for a given input and seed. An empty cluster is re-seeded with the point farthest
    from its centroid.
    """
    x = np.ascontiguousarray(x, np.float32)
    if len(x) < k:
        raise ValueError(f"k-means needs at least k={k} descriptors, got {len(x)}")
    rng = np.random.default_rng(seed)
    x_sq = squared_norms(x)
    centers = _kmeanspp(x, k, rng, x_sq)
    assign = np.full(len(x), -1)
    for it in range(iterations):
        new_assign = nearest(x, centers)
        sums, counts = cluster_sums(x, new_assign, k)
        empty = np.flatnonzero(counts == 0)
        if len(empty):
            own = squared_distances(x, centers, x_sq)[np.arange(len(x)), new_assign]
            far = np.argsort(-own, kind="stable")[: len(empty)]
            new_assign[far] = empty
        centers = (sums / np.maximum(counts, 1)[:, None]).astype(np.float32)
        if len(empty):
            centers[empty] = x[far]
        if np.array_equal(new_assign, assign):
            logger.debug("k-means converged after %d iterations", it + 1)
            break
        assign = new_assign
    return centers, assign


def soft_assignment_alpha(x: np.ndarray, centers: np.ndarray, ratio: float = 100.0) -> float:
    """The NetVLAD initialisation of alpha: on average the nearest word gets ``ratio`` times the weight of
    the second nearest, i.e. ``alpha = ln(ratio) / mean(d2_second - d2_first)``."""
    if len(centers) < 2:
        return 1.0
    d2 = np.sort(squared_distances(np.asarray(x, np.float32), centers), axis=1)
    gap = float(np.mean(d2[:, 1] - d2[:, 0]))
    return float(np.log(ratio) / max(gap, 1e-6))


def vlad_residuals(desc: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """Hard-assignment VLAD (Eq. 4.1): K×D sums of residuals of each descriptor to its nearest word."""
    k, d = centers.shape
    if len(desc) == 0:
        return np.zeros((k, d), np.float32)
    sums, counts = cluster_sums(desc, nearest(desc, centers), k)
    return sums - counts.astype(np.float32)[:, None] * centers


def normalize_vlad(v: np.ndarray, intra_norm: bool = True, power: float = 0.5) -> np.ndarray:
    """B×K×D (or K×D) residual sums → B×(K·D) (or K·D) descriptors: intra, power, then L2 normalisation."""
    v = np.asarray(v, np.float32)
    single = v.ndim == 2
    if single:
        v = v[None]
    if intra_norm:
        v = v / np.maximum(np.linalg.norm(v, axis=2, keepdims=True), _EPS)
    v = v.reshape(len(v), -1)
    if power != 1.0:
        v = np.sign(v) * np.abs(v) ** power
    v = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), _EPS)
    return v[0] if single else v


def _top_components(xc: np.ndarray, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """(dim×G principal directions, their variances) of centred data, largest first.

    Solves the smaller of the two eigenproblems: the n×n Gram matrix when there are fewer samples
    than dimensions (the usual case for VLAD: a few thousand references, 8192 dimensions).
    """
    from scipy.linalg import eigh

    n, g = xc.shape
    if n <= g:
        w, u = eigh(xc @ xc.T, subset_by_index=[n - dim, n - 1])
        w, u = w[::-1], u[:, ::-1]
        w = np.maximum(w, 1e-12)
        vt = (xc.T @ u / np.sqrt(w)).T
    else:
        w, v = eigh(xc.T @ xc, subset_by_index=[g - dim, g - 1])
        w, vt = np.maximum(w[::-1], 1e-12), v[:, ::-1].T
    return vt, w / max(n - 1, 1)


class PCAArrays(TypedDict):
    """The arrays of a :class:`PCAWhitening` as stored in its ``.npz`` file."""

    mean: np.ndarray
    components: np.ndarray
    variances: np.ndarray
    whiten: np.ndarray


@dataclass
class PCAWhitening:
    """PCA projection (optionally whitened) learned on reference descriptors; output L2-normalised."""

    mean: np.ndarray  # (G,)
    components: np.ndarray  # (d, G), rows are principal directions
    variances: np.ndarray  # (d,)
    whiten: bool = True

    @classmethod
    def fit(cls, x: np.ndarray, dim: int, whiten: bool = True) -> PCAWhitening:
        x = np.asarray(x, np.float64)
        n, g = x.shape
        max_dim = min(n - 1, g)
        if max_dim < 1:
            raise ValueError(f"PCA needs at least 2 reference descriptors, got {n}")
        if dim > max_dim:
            logger.warning("pca_dim %d > %d (references - 1 or descriptor size): using %d", dim, max_dim, max_dim)
            dim = max_dim
        mean = x.mean(0)
        vt, variances = _top_components(x - mean, dim)
        # deterministic sign: largest-magnitude entry of each component positive
        signs = np.sign(vt[np.arange(len(vt)), np.abs(vt).argmax(1)])
        vt = vt * signs[:, None]
        return cls(mean.astype(np.float32), vt.astype(np.float32), variances.astype(np.float32), whiten)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        y = (np.asarray(x, np.float32) - self.mean) @ self.components.T
        if self.whiten:
            # regularise tiny variances (the last components of few references) to the median
            floor = max(float(np.median(self.variances)) * 1e-3, _EPS)
            y = y / np.sqrt(np.maximum(self.variances, floor))
        return y / np.maximum(np.linalg.norm(y, axis=-1, keepdims=True), _EPS)

    def to_arrays(self) -> PCAArrays:
        return {
            "mean": self.mean,
            "components": self.components,
            "variances": self.variances,
            "whiten": np.array(self.whiten),
        }

    @classmethod
    def from_arrays(cls, data) -> PCAWhitening:
        return cls(data["mean"], data["components"], data["variances"], bool(data["whiten"]))
