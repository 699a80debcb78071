"""Retrieval index at scale: build time, query time, memory and recall@k of the faiss indexes.

For each reference count (default 10k / 100k / 1M) it makes unit-norm descriptors (``random``:
Gaussian, no structure, the hard case for an approximate index; ``clustered``: views of 1000 places,
closer to real global descriptors), builds the exact, IVF and HNSW indexes of
:mod:`semloc.retrieval.index` with the default settings, searches ``--queries`` queries (new noisy views
of references) and reports per index: build seconds, query milliseconds per query, the index's size
(its serialised bytes, what it holds in memory), the process's peak RSS so far and recall@k against the
exact index; plus the numpy ``top_k`` of semloc 0.1 for comparison up to ``--numpy-max`` references.
``--map MAP`` adds a row set on a map's real reference descriptors (references as their own queries).
Prints a Markdown table; nothing is asserted. Heavy at 1M: run it niced on an otherwise idle machine.

    python benchmarks/bench_faiss.py [--sizes 10000 100000 1000000] [--dim 256] [--queries 1000] [--k 50]
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from semloc.io.h5 import list_entries
from semloc.map.store import GLOBAL_DIR, RETRIEVAL_META
from semloc.retrieval import RetrievalConfig, read_global_descriptors
from semloc.retrieval.index import build_index, faiss_module
from semloc.retrieval.retrieve import top_k
from semloc.runtime.threads import apply_thread_policy


def unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def make_data(kind: str, n: int, dim: int, num_queries: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(references n×dim, queries): unit vectors; queries are noisy copies of random references."""
    rng = np.random.default_rng(seed)
    refs = np.empty((n, dim), np.float32)
    places = rng.standard_normal((1000, dim)).astype(np.float32) if kind == "clustered" else None
    for start in range(0, n, 100_000):  # in blocks: no float64 copy of a 1M×G matrix
        m = min(100_000, n - start)
        noise = rng.standard_normal((m, dim), dtype=np.float32)
        block = noise if places is None else places[rng.integers(0, len(places), m)] + 0.7 * noise
        refs[start : start + m] = unit(block)
    picks = rng.choice(n, num_queries, replace=False)
    queries = unit(refs[picks] + 0.05 * rng.standard_normal((num_queries, dim), dtype=np.float32))
    return refs, queries


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def index_mb(index, folder: Path) -> float:
    path = folder / "index.faiss"
    faiss_module().write_index(index.index, str(path))
    size = path.stat().st_size / 2**20
    path.unlink()
    return size


def recall(found: np.ndarray, truth: np.ndarray) -> float:
    k = truth.shape[1]
    return float(np.mean([len(set(a[a >= 0]) & set(b)) / k for a, b in zip(found, truth)]))


def bench_one(data: str, refs: np.ndarray, queries: np.ndarray, k: int, args, folder: Path) -> list[dict]:
    n = len(refs)
    rows = []
    truth = None
    for kind in ("exact", "ivf", "hnsw"):
        if kind == "hnsw" and n > args.hnsw_max:
            rows.append({"data": data, "refs": n, "index": "hnsw", "note": f"skipped (> {args.hnsw_max} refs)"})
            continue
        conf = RetrievalConfig(index=kind, seed=0)
        t0 = time.perf_counter()
        index = build_index(refs, conf)
        build_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        _, ids = index.search(queries, k)
        query_ms = (time.perf_counter() - t0) * 1000 / len(queries)
        if kind == "exact":
            truth = ids
        params = {k_: v for k_, v in vars(index.params).items() if v and k_ not in ("kind", "seed")}
        rows.append(
            {
                "data": data,
                "refs": n,
                "index": kind + (" " + ", ".join(f"{a}={b}" for a, b in params.items()) if params else ""),
                "build_s": build_s,
                "query_ms": query_ms,
                "index_mb": index_mb(index, folder),
                "peak_rss_mb": peak_rss_mb(),
                "recall": recall(ids, truth) if truth is not None else float("nan"),
            }
        )
        print(json.dumps(rows[-1]), flush=True)
        del index
    if n <= args.numpy_max:
        names = [str(i) for i in range(n)]
        qnames = [f"q{i}" for i in range(len(queries))]
        t0 = time.perf_counter()
        pairs = top_k(queries, refs, k, qnames, names)
        query_ms = (time.perf_counter() - t0) * 1000 / len(queries)
        ids = np.array([int(r) for _, r in pairs]).reshape(len(queries), k)
        rows.append(
            {
                "data": data,
                "refs": n,
                "index": "numpy top_k (0.1)",
                "build_s": 0.0,
                "query_ms": query_ms,
                "index_mb": refs.nbytes / 2**20,
                "peak_rss_mb": peak_rss_mb(),
                "recall": recall(ids, truth),
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    return rows


def table(rows: list[dict], k: int) -> str:
    out = [
        f"| data | references | index | build s | query ms/query | index MB | peak RSS MB | recall@{k} vs exact |",
        "|---|---:|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        if "note" in r:
            out.append(f"| {r['data']} | {r['refs']:,} | {r['index']} | {r['note']} | | | | |")
            continue
        out.append(
            f"| {r['data']} | {r['refs']:,} | {r['index']} | {r['build_s']:.1f} | {r['query_ms']:.2f} | "
            f"{r['index_mb']:.0f} | {r['peak_rss_mb']:.0f} | {r['recall']:.3f} |"
        )
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    ap.add_argument("--dim", type=int, default=256, help="descriptor size (256: a PCA-whitened VLAD)")
    ap.add_argument("--queries", type=int, default=1000)
    ap.add_argument("--k", type=int, default=50)
    ap.add_argument("--data", nargs="+", default=["random", "clustered"], choices=["random", "clustered"])
    ap.add_argument("--hnsw-max", type=int, default=100_000, help="skip HNSW above this many references")
    ap.add_argument("--numpy-max", type=int, default=100_000, help="time numpy top_k up to this many references")
    ap.add_argument("--map", type=Path, help="also a map folder's real reference descriptors")
    ap.add_argument("--threads", type=int, default=0, help="thread policy count (0: available cores)")
    args = ap.parse_args()
    policy = apply_thread_policy(args.threads or None)
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.sizes:
            for data in args.data:
                refs, queries = make_data(data, n, args.dim, args.queries, seed=n)
                rows += bench_one(data, refs, queries, args.k, args, Path(tmp))
                del refs, queries
        if args.map is not None:
            meta = json.loads((args.map / GLOBAL_DIR / RETRIEVAL_META).read_text())
            descriptors = args.map / GLOBAL_DIR / meta["global_descriptors"]
            refs = read_global_descriptors(descriptors, sorted(list_entries(descriptors)))
            rows += bench_one(f"map {args.map.name}", refs, refs, min(args.k, len(refs) - 1), args, Path(tmp))
    faiss = faiss_module()
    print(
        f"\nfaiss {faiss.__version__}, {policy.threads} thread(s), dim {args.dim}, {args.queries} queries, "
        f"k={args.k}, python {platform.python_version()}\n"
    )
    print(table(rows, args.k))


if __name__ == "__main__":
    main()
