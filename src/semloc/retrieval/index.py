"""Top-k search over reference global descriptors on faiss, and the faiss k-means of large vocabularies.

``build_index(descriptors, conf)`` makes a :class:`GlobalIndex` of the reference descriptors (N×G
float32) of the kind ``conf.index`` asks for:

* ``exact``: a flat inner-product index. Its top-k is the top-k of a full sort of the similarities
  (what :func:`semloc.retrieval.retrieve.top_k` does with numpy): faiss proposes candidates, they are
  re-scored in float64 and ordered by similarity, equal ones by reference order (so two copies of one
  descriptor come in reference order, which a float32 matrix product does not promise); the candidate list is
  widened until no reference outside it can beat the k-th (a bound on the float32 rounding of faiss's
  scores), so faiss's own ordering of near-ties never shows. numpy's float32 ``queries @ refs.T`` orders
  two references whose similarities agree to within its rounding (~1e-7) by that rounding; there the
  two can differ (never seen on the rendered benchmarks, where the pairs are identical).
* ``ivf``: inverted lists over a k-means of the references (seeded, reproducible); ``ivf_probe`` lists
  are scanned per query. Approximate.
* ``hnsw``: a navigable small-world graph. Approximate; its graph is built on several threads, so two
  builds of the same references may differ slightly (the stored index does not).
* ``auto``: ``exact`` below ``conf.approximate_from`` references, ``ivf`` from there: measured at 100k
  references (docs/benchmarks.md, "Retrieval index") it builds 2.6× faster than ``hnsw`` with the same
  recall (1.000 against 0.994 on clustered descriptors), and its build is reproducible.

``index.search(queries, k, exclude)`` returns (scores, ids), best first, ``-1`` where fewer than ``k``
references are found; ``exclude[i]`` is a reference a query must not retrieve (itself). ``save`` /
:func:`load_index` write and read the faiss file with a JSON sidecar saying what it is.

faiss runs its OpenMP loops on the thread count of :mod:`semloc.runtime.threads` (set on every call
into this module), so a retrieval never runs more threads than the rest of the process.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from semloc.errors import SemlocError
from semloc.io.atomic import atomic_path, atomic_write_text
from semloc.retrieval.config import RetrievalConfig
from semloc.runtime.threads import current_threads

logger = logging.getLogger(__name__)

#: the retrieval settings that shape the index, not the descriptors
INDEX_FIELDS = ("index", "approximate_from", "ivf_lists", "ivf_probe", "hnsw_m", "hnsw_ef_search")
#: the float32 unit roundoff: a float32 dot product of length G is within G·u·|q|·|r| of the exact one
_U32 = 2.0**-24
#: extra candidates fetched beyond k before re-scoring (exact index)
_MARGIN = 16
#: training points per inverted list the IVF k-means is given at most (its cost is linear in them)
_TRAIN_POINTS_PER_LIST = 64
#: Lloyd iterations of the IVF k-means (a coarse quantizer: faiss's own IVF training uses 10 too)
_IVF_KMEANS_ITERATIONS = 10
#: training points per inverted list that faiss wants at least
_MIN_POINTS_PER_LIST = 39


class RetrievalIndexError(SemlocError, RuntimeError):
    """A retrieval index file cannot be read or does not fit the descriptors; the message names the file."""


def faiss_module() -> Any:
    """The ``faiss`` module with its OpenMP thread count set to the process's thread policy."""
    try:
        import faiss
    except ImportError as exc:  # a core dependency; only a broken install gets here
        raise SemlocError("retrieval needs faiss: pip install faiss-cpu") from exc
    faiss.omp_set_num_threads(current_threads())
    return faiss


@dataclass(frozen=True)
class IndexParams:
    """The resolved kind and parameters of an index (``auto`` and the 0 = automatic values decided)."""

    kind: str
    ivf_lists: int = 0
    ivf_probe: int = 0
    hnsw_m: int = 0
    hnsw_ef_search: int = 0
    seed: int = 0


def resolve_params(num_refs: int, conf: RetrievalConfig) -> IndexParams:
    """The index a set of ``num_refs`` references gets under ``conf``."""
    kind = conf.index
    if kind == "auto":
        kind = "exact" if num_refs < conf.approximate_from else "ivf"
    if kind == "ivf":
        lists = conf.ivf_lists or int(round(4 * math.sqrt(num_refs)))
        lists = max(1, min(lists, num_refs // _MIN_POINTS_PER_LIST or 1))
        probe = conf.ivf_probe or max(16, lists // 8)
        return IndexParams("ivf", ivf_lists=lists, ivf_probe=min(probe, lists), seed=conf.seed)
    if kind == "hnsw":
        return IndexParams("hnsw", hnsw_m=conf.hnsw_m, hnsw_ef_search=conf.hnsw_ef_search)
    return IndexParams("exact")


def _as_matrix(x: np.ndarray, what: str) -> np.ndarray:
    x = np.ascontiguousarray(x, dtype=np.float32)
    if x.ndim != 2:
        raise RetrievalIndexError(f"{what}: expected an N×G matrix, got shape {x.shape}")
    return x


class GlobalIndex:
    """A faiss index over reference global descriptors (see the module docstring)."""

    def __init__(self, index: Any, params: IndexParams):
        self.index, self.params = index, params
        self._apply_search_params()

    @property
    def ntotal(self) -> int:
        return int(self.index.ntotal)

    @property
    def dim(self) -> int:
        return int(self.index.d)

    def _apply_search_params(self) -> None:
        if self.params.kind == "ivf":
            self.index.nprobe = self.params.ivf_probe
        elif self.params.kind == "hnsw":
            self.index.hnsw.efSearch = self.params.hnsw_ef_search

    def _vectors(self) -> np.ndarray:
        """The stored reference vectors of a flat index (a view, valid while the index lives)."""
        faiss = faiss_module()
        return faiss.rev_swig_ptr(self.index.get_xb(), self.ntotal * self.dim).reshape(self.ntotal, self.dim)

    def search(self, queries: np.ndarray, k: int, exclude: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(scores nq×k float32, ids nq×k int64) of each query's ``k`` most similar references, best first,
        ties by reference order; ``exclude[i] >= 0``: a reference query ``i`` never gets. Missing: -inf / -1."""
        queries = _as_matrix(queries, "queries")
        nq = len(queries)
        if nq and queries.shape[1] != self.dim:
            raise RetrievalIndexError(f"queries have {queries.shape[1]} dimensions, the index {self.dim}")
        if k < 1:
            raise RetrievalIndexError(f"k must be >= 1, got {k}")
        excl = np.full(nq, -1, np.int64) if exclude is None else np.asarray(exclude, np.int64).reshape(nq)
        scores = np.full((nq, k), -np.inf, np.float32)
        ids = np.full((nq, k), -1, np.int64)
        if nq == 0 or self.ntotal == 0:
            return scores, ids
        faiss_module()
        if self.params.kind == "exact":
            self._search_exact(queries, k, excl, scores, ids)
        else:
            self._search_approximate(queries, k, excl, scores, ids)
        return scores, ids

    def _search_approximate(
        self, queries: np.ndarray, k: int, excl: np.ndarray, scores: np.ndarray, ids: np.ndarray
    ) -> None:
        kk = min(self.ntotal, k + 1)
        dist, found = self.index.search(queries, kk)
        for i in range(len(queries)):
            keep = (found[i] >= 0) & (found[i] != excl[i])
            s, j = dist[i][keep], found[i][keep]
            order = np.lexsort((j, -s))[:k]
            scores[i, : len(order)], ids[i, : len(order)] = s[order], j[order]

    def _search_exact(self, queries: np.ndarray, k: int, excl: np.ndarray, scores: np.ndarray, ids: np.ndarray) -> None:
        refs = self._vectors()
        n, dim = refs.shape
        ref_max = float(np.sqrt(np.einsum("ij,ij->i", refs, refs).max()))
        q_norm = np.sqrt(np.einsum("ij,ij->i", queries, queries).astype(np.float64))
        # any float32 score is within tol of the exact inner product (twice: faiss's and the bound's slack)
        tol = 2.0 * dim * _U32 * q_norm * ref_max + 1e-30
        todo = np.arange(len(queries))
        kk = min(n, k + 1 + _MARGIN)
        while len(todo):
            dist, found = self.index.search(queries[todo], kk)
            again = []
            for row, i in enumerate(todo):
                cand = found[row][found[row] >= 0]
                # float64 similarities (exact to ~1e-16): equal ones are ties, broken by reference order
                exact = refs[cand].astype(np.float64) @ queries[i].astype(np.float64)
                keep = cand != excl[i]
                cand, exact = cand[keep], exact[keep]
                order = np.lexsort((cand, -exact))[:k]
                complete = kk >= n
                if not complete:
                    # a reference not proposed scored (in float32) at most the last proposal's score
                    kth = float(exact[order[-1]]) if len(order) == k else -np.inf
                    complete = bool(dist[row][-1] < kth - tol[i])
                if complete:
                    scores[i, : len(order)] = exact[order].astype(np.float32)
                    ids[i, : len(order)] = cand[order]
                else:
                    again.append(i)
            todo = np.asarray(again, np.int64)
            if len(todo):
                kk = min(n, 2 * kk)
                logger.debug("exact index: %d queries with near-ties at the k-th place; %d candidates", len(todo), kk)

    # -- files ------------------------------------------------------------------------------------

    def save(self, path: str | Path) -> Path:
        """Write the faiss index to ``path`` and its description to ``path`` + ``.json``; returns ``path``."""
        faiss = faiss_module()
        path = Path(path)
        with atomic_path(path, suffix=".faiss") as tmp:
            faiss.write_index(self.index, str(tmp))
        meta = {
            "format": "semloc-retrieval-index",
            "params": asdict(self.params),
            "ntotal": self.ntotal,
            "dim": self.dim,
            "faiss_version": faiss.__version__,
        }
        atomic_write_text(sidecar(path), json.dumps(meta, indent=2) + "\n")
        return path


def sidecar(path: Path) -> Path:
    """The JSON description beside an index file."""
    return path.with_name(path.name + ".json")


def build_index(descriptors: np.ndarray, conf: RetrievalConfig) -> GlobalIndex:
    """A :class:`GlobalIndex` over the reference ``descriptors`` (N×G) of the kind ``conf`` resolves to."""
    faiss = faiss_module()
    x = _as_matrix(descriptors, "reference descriptors")
    n, dim = x.shape
    params = resolve_params(n, conf)
    if params.kind == "ivf":
        quantizer = faiss.IndexFlatIP(dim)
        index = faiss.IndexIVFFlat(quantizer, dim, params.ivf_lists, faiss.METRIC_INNER_PRODUCT)
        index.cp.seed = params.seed
        index.cp.niter = _IVF_KMEANS_ITERATIONS
        # train on up to 64 references per list (faiss asks for at least 39), sampled with our seed
        cap = _TRAIN_POINTS_PER_LIST * params.ivf_lists
        sample = x if n <= cap else x[np.sort(np.random.default_rng(params.seed).choice(n, cap, replace=False))]
        index.train(sample)
        index.add(x)
        wrapped = GlobalIndex(index, params)
        wrapped._quantizer = quantizer  # type: ignore[attr-defined]  # the IVF index does not own it
        return wrapped
    if params.kind == "hnsw":
        index = faiss.IndexHNSWFlat(dim, params.hnsw_m, faiss.METRIC_INNER_PRODUCT)
        index.add(x)
        return GlobalIndex(index, params)
    index = faiss.IndexFlatIP(dim)
    index.add(x)
    return GlobalIndex(index, params)


def load_index(path: str | Path, expect_ntotal: int | None = None, expect_dim: int | None = None) -> GlobalIndex:
    """Read an index written by :meth:`GlobalIndex.save`; with ``expect_*``, check it fits the references."""
    faiss = faiss_module()
    path = Path(path)
    if not path.is_file():
        raise RetrievalIndexError(f"retrieval index {path} not found")
    try:
        meta = json.loads(sidecar(path).read_text())
        params = IndexParams(**meta["params"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise RetrievalIndexError(
            f"retrieval index description {sidecar(path)} is missing or unreadable: {exc}"
        ) from exc
    try:
        index = faiss.read_index(str(path))
    except RuntimeError as exc:
        raise RetrievalIndexError(f"retrieval index {path} is not a readable faiss index") from exc
    loaded = GlobalIndex(index, params)
    if expect_ntotal is not None and loaded.ntotal != expect_ntotal:
        raise RetrievalIndexError(f"retrieval index {path} holds {loaded.ntotal} references, expected {expect_ntotal}")
    if expect_dim is not None and loaded.dim != expect_dim:
        raise RetrievalIndexError(f"retrieval index {path} has {loaded.dim} dimensions, expected {expect_dim}")
    return loaded


def reference_index(
    refs: np.ndarray, descriptors_file: Path, ref_names: list[str], conf: RetrievalConfig, output_dir: Path
) -> tuple[GlobalIndex, Path]:
    """(index, its file) over ``refs`` (the descriptors of ``ref_names`` in ``descriptors_file``): reused from
    ``output_dir`` when one was built for the same descriptors, names and index settings, else built and saved
    as ``index-<kind>-<key>.faiss``."""
    params = resolve_params(len(refs), conf)
    blob = json.dumps([descriptors_file.name, ref_names, asdict(params)])
    path = Path(output_dir) / f"index-{params.kind}-{hashlib.sha1(blob.encode()).hexdigest()[:12]}.faiss"
    if path.exists() and sidecar(path).exists():
        logger.info("reusing retrieval index %s", path.name)
        return load_index(path, expect_ntotal=len(refs), expect_dim=refs.shape[1]), path
    t0 = time.perf_counter()
    index = build_index(refs, conf)
    index.save(path)
    logger.info("retrieval index %s: %d references, %.1f s", path.name, index.ntotal, time.perf_counter() - t0)
    return index, path


def pairs_from_index(
    index: GlobalIndex, queries: np.ndarray, k: int, query_names: list[str], ref_names: list[str], chunk: int = 1024
) -> list[tuple[str, str]]:
    """(query, reference) pairs of each query's ``k`` best references, best first, as
    :func:`semloc.retrieval.retrieve.top_k`: a query never retrieves an image of its own name."""
    if len(ref_names) != index.ntotal:
        raise RetrievalIndexError(f"the index holds {index.ntotal} references, {len(ref_names)} names given")
    ref_index = {n: i for i, n in enumerate(ref_names)}
    pairs: list[tuple[str, str]] = []
    for start in range(0, len(query_names), chunk):
        names = query_names[start : start + chunk]
        exclude = np.array([ref_index.get(n, -1) for n in names], np.int64)
        _, ids = index.search(queries[start : start + chunk], k, exclude)
        for qname, row in zip(names, ids):
            pairs.extend((qname, ref_names[j]) for j in row if j >= 0)
    return pairs


def kmeans_backend(conf: RetrievalConfig) -> str:
    """``numpy`` or ``faiss``: which k-means learns the vocabulary (``conf.kmeans``; ``auto`` keeps numpy
    while ``max_kmeans_descriptors`` × ``num_clusters`` is at most ``kmeans_faiss_from``)."""
    if conf.kmeans != "auto":
        return conf.kmeans
    return "numpy" if conf.max_kmeans_descriptors * conf.num_clusters <= conf.kmeans_faiss_from else "faiss"


def vocabulary_centroids(sample: np.ndarray, conf: RetrievalConfig) -> np.ndarray:
    """K×D centroids of the vocabulary k-means on ``sample`` with the backend :func:`kmeans_backend` picks."""
    if kmeans_backend(conf) == "faiss":
        return faiss_kmeans(sample, conf.num_clusters, conf.kmeans_iterations, conf.seed)
    from semloc.retrieval.vlad import kmeans

    return kmeans(sample, conf.num_clusters, conf.kmeans_iterations, conf.seed)[0]


def faiss_kmeans(x: np.ndarray, k: int, iterations: int, seed: int) -> np.ndarray:
    """K×D float32 centroids of a seeded faiss k-means (random initialisation, every point used)."""
    faiss = faiss_module()
    x = _as_matrix(x, "k-means sample")
    if len(x) < k:
        raise ValueError(f"k-means needs at least k={k} descriptors, got {len(x)}")
    km = faiss.Kmeans(
        x.shape[1], k, niter=iterations, seed=seed, max_points_per_centroid=max(1, -(-len(x) // k)), verbose=False
    )
    km.train(x)
    return np.ascontiguousarray(km.centroids, np.float32)
