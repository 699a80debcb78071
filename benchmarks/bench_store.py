"""H5Store commit cost: total bytes written for N entries committed every K, against the final file.

Every entry is staged (one deflated .npz), packed into a shard at each commit and copied into the
final .h5 once at close, so the ratio stays near 3 whatever N is (the 0.1.0 store copied the whole
file at every commit: N/K copies, quadratic). Prints a Markdown table; nothing is asserted.

    python benchmarks/bench_store.py [--entries 10000] [--commit-every 500]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from semloc.io.h5 import H5Store, list_entries


def features_entry(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    return {
        "keypoints": rng.uniform(0, 1024, (n, 2)).astype(np.float32),
        "descriptors": rng.normal(size=(128, n)).astype(np.float16),
        "scores": rng.uniform(size=n).astype(np.float32),
        "image_size": np.array([1024, 768], np.int32),
    }


def matches_entry(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    m = rng.integers(0, n, n).astype(np.int32)
    m[rng.uniform(size=n) < 0.6] = -1
    s = rng.uniform(size=n).astype(np.float32)
    s[m < 0] = 0
    return {"matches0": m, "matching_scores0": s}


def run(kind: str, entries: int, commit_every: int, keypoints: int, root: Path) -> dict[str, float]:
    rng = np.random.default_rng(0)
    make = features_entry if kind == "features" else matches_entry
    path = root / f"{kind}-{entries}-{commit_every}.h5"
    t0 = time.perf_counter()
    store = H5Store(path, commit_every=commit_every, producer={"stage": "bench", "kind": kind})
    with store:
        for i in range(entries):
            key = f"img{i:06d}.jpg" if kind == "features" else f"q{i:06d}.jpg/r{i:06d}.jpg"
            store.put(key, make(rng, keypoints))
    seconds = time.perf_counter() - t0
    assert len(list_entries(path)) == entries
    size = path.stat().st_size
    return {"written": store.bytes_written, "final": size, "ratio": store.bytes_written / size, "seconds": seconds}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--entries", type=int, default=10_000)
    parser.add_argument("--commit-every", type=int, default=500)
    parser.add_argument("--keypoints", type=int, default=512, help="keypoints per features entry / matches per pair")
    args = parser.parse_args()
    print("| entries | kind | commit every | bytes written | final file | written / final | seconds |")
    print("|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for kind in ("features", "matches"):
            for entries in sorted({args.entries // 10, args.entries}):
                r = run(kind, entries, args.commit_every, args.keypoints, Path(tmp))
                print(
                    f"| {entries} | {kind} | {args.commit_every} | {r['written'] / 1e6:.1f} MB | {r['final'] / 1e6:.1f} MB "
                    f"| {r['ratio']:.2f} | {r['seconds']:.1f} |"
                )


if __name__ == "__main__":
    main()
