"""Retrieval benchmark: speed of the vocabulary, VLAD / NetVLAD aggregation and top-k search, and
retrieval recall on real photos (homography-warped copies among distractors) or on a dataset.

    python benchmarks/bench_retrieval.py                     # timings + photo retrieval
    python benchmarks/bench_retrieval.py --dataset DIR --features FEATS.h5 [--d 5 --theta 20]

Prints markdown tables. Nothing here is asserted; tests/test_retrieval.py holds the checks.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def _timed(fn, repeat: int = 1) -> float:
    t0 = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t0) / repeat


def bench_speed(dim: int = 128, k: int = 64) -> None:
    import torch

    from semloc.retrieval.netvlad import NetVLAD
    from semloc.retrieval.retrieve import top_k
    from semloc.retrieval.vlad import PCAWhitening, kmeans, normalize_vlad, vlad_residuals

    rng = np.random.default_rng(0)
    print("| step | size | seconds |\n|---|---|---|")
    for n in (25_000, 100_000):
        x = rng.normal(size=(n, dim)).astype(np.float32)
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        print(f"| k-means (25 it, k-means++) | {n}×{dim}, K={k} | {_timed(lambda: kmeans(x, k, 25, 0)):.2f} |")
    centroids, _ = kmeans(x[:20_000], k, 10, 0)
    desc = x[:2048]
    t = _timed(lambda: normalize_vlad(vlad_residuals(desc, centroids)), 20)
    print(f"| VLAD per image | 2048×{dim} | {t:.4f} |")
    layer = NetVLAD.from_vocabulary(centroids, 50.0).eval()
    with torch.no_grad():
        t = _timed(lambda: normalize_vlad(layer.aggregate(torch.from_numpy(desc)[None]).numpy()[0]), 20)
    print(f"| NetVLAD per image | 2048×{dim} | {t:.4f} |")
    g = k * dim
    refs = rng.normal(size=(4000, g)).astype(np.float32)
    queries = rng.normal(size=(1000, g)).astype(np.float32)
    rn, qn = [f"r{i}" for i in range(len(refs))], [f"q{i}" for i in range(len(queries))]
    print(f"| top-50 search | 1000 q × 4000 refs, G={g} | {_timed(lambda: top_k(queries, refs, 50, qn, rn)):.2f} |")
    pca = PCAWhitening.fit(refs[:2000], 256)
    print(f"| PCA fit | 2000×{g} → 256 | {_timed(lambda: PCAWhitening.fit(refs[:2000], 256)):.2f} |")
    print(f"| PCA apply | 1000×{g} | {_timed(lambda: pca(queries)):.3f} |")


PHOTOS = [
    "astronaut",
    "coffee",
    "chelsea",
    "rocket",
    "camera",
    "brick",
    "grass",
    "gravel",
    "coins",
    "page",
    "clock",
    "text",
    "moon",
    "horse",
    "cat",
    "eagle",
]


def bench_photos(tmp: Path) -> None:
    from semloc.features.extract import extract
    from semloc.features.presets import extractor_preset
    from semloc.io.pairs import read_pairs
    from semloc.retrieval import RetrievalConfig, retrieve
    from semloc.testing import homography_pair, save_png

    images = tmp / "images"
    names = []
    for i, name in enumerate(PHOTOS):
        try:
            img0, img1, _ = homography_pair(name, seed=i, size=(480, 360), strength=0.25)
        except Exception:  # a photo missing from this scikit-image version
            continue
        save_png(images / f"db/{name}.png", img0)
        save_png(images / f"query/{name}.png", img1)
        names.append(name)
    feats = extract(images, extractor_preset("sift", {"max_keypoints": 1024, "resize_max": 0}), tmp / "f.h5")
    refs, queries = [f"db/{n}.png" for n in names], [f"query/{n}.png" for n in names]
    print(f"\n{len(names)} photos, SIFT 1024 kp, homography strength 0.25\n")
    print("| method | K | PCA | recall@1 | recall@5 | seconds |\n|---|---|---|---|---|---|")
    for method in ("vlad", "netvlad"):
        for k, pca in ((16, 0), (64, 0), (64, 8)):
            conf = RetrievalConfig(method=method, num_clusters=k, pca_dim=pca, num_loc=5)
            t0 = time.perf_counter()
            pairs = read_pairs(retrieve(feats, refs, queries, conf, tmp / f"{method}-{k}-{pca}"))
            dt = time.perf_counter() - t0
            ranked: dict[str, list[str]] = {}
            for q, r in pairs:
                ranked.setdefault(q, []).append(r)
            hit = [
                ranked[q].index(q.replace("query/", "db/")) + 1 if q.replace("query/", "db/") in ranked[q] else 99
                for q in queries
            ]
            r1, r5 = np.mean([h <= 1 for h in hit]), np.mean([h <= 5 for h in hit])
            print(f"| {method} | {k} | {pca or '-'} | {100 * r1:.0f}% | {100 * r5:.0f}% | {dt:.1f} |")


def bench_dataset(root: Path, features: Path, d_m: float, theta: float, num_clusters: int, out: Path) -> None:
    from semloc.datasets import load_dataset
    from semloc.retrieval import RetrievalConfig, retrieval_recall, retrieve

    ds = load_dataset(root)
    refs = {r.name: r.pose for r in ds.references}
    queries = {q.name: q.pose for q in ds.queries}
    print(f"\n{ds.name}: {len(refs)} references, {len(queries)} queries; recall within {d_m} m / {theta}°\n")
    print("| method | condition | queries | R@1 | R@5 | R@10 | seconds |\n|---|---|---|---|---|---|---|")
    for method in ("vlad", "netvlad"):
        conf = RetrievalConfig(method=method, num_clusters=num_clusters, num_loc=10)
        t0 = time.perf_counter()
        pairs = retrieve(features, list(refs), list(queries), conf, out / method)
        dt = time.perf_counter() - t0
        for cond in ds.conditions() + ["all"]:
            sub = {q.name: q.pose for q in ds.queries if cond in ("all", q.condition)}
            rec = retrieval_recall(pairs, sub, refs, d_m, theta)
            print(
                f"| {method} | {cond} | {rec['num_queries']} | {100 * rec['recall@1']:.1f} | "
                f"{100 * rec['recall@5']:.1f} | {100 * rec['recall@10']:.1f} | {dt:.1f} |"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", type=Path, help="dataset folder (with GT poses) to measure retrieval recall on")
    parser.add_argument("--features", type=Path, help="features file of the dataset's images")
    parser.add_argument("--d", type=float, default=5.0, help="recall distance threshold (m)")
    parser.add_argument("--theta", type=float, default=20.0, help="recall angle threshold (degrees)")
    parser.add_argument("--num-clusters", type=int, default=64)
    parser.add_argument("--skip-speed", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        if not args.skip_speed:
            bench_speed()
        if args.dataset is not None:
            if args.features is None:
                parser.error("--dataset needs --features")
            bench_dataset(args.dataset, args.features, args.d, args.theta, args.num_clusters, Path(tmp))
        else:
            bench_photos(Path(tmp))


if __name__ == "__main__":
    main()
