"""A global descriptor trained by semloc on one rendered city against VLAD, on cities it never saw.

The checkpoint comes from ``semloc train netvlad`` on a training city (its references and queries of
every condition with their known poses, ALIKED descriptors fixed); each held-out city is then
retrieved three ways from the same local features: VLAD with the ``synth-small`` settings (a
vocabulary of 32 words learned on that city's own references), NetVLAD's soft assignment on that same
vocabulary untrained (the control: what the soft assignment alone changes), and the trained
checkpoint. Prints recall@k per condition, for the issue's hard queries (night, fog, winter and every
walk) and for all, where a query counts as found at k when one of its k first references is a "good"
one (camera centre within ``--d`` metres, optical axes within ``--theta`` degrees: the thresholds of
``semloc diagnose``). The cost per image of each descriptor is in ``benchmarks/bench_retrieval.py``:

    semloc synth --preset small --seed 10 --output train10
    semloc extract --images train10/images --preset aliked-n16-640 --output train10.h5
    semloc train netvlad --set dataset=train10 --set features=train10.h5 --set output=netvlad.pth \\
        --set train.num_clusters=32 --set train.iterations=1000
    semloc extract --images small1/images --preset aliked-n16-640 --output small1.h5
    python benchmarks/trained_retrieval.py --checkpoint netvlad.pth --city small1 small1.h5 --output OUT

Caches go to OUTPUT/<city>/<method> (``semloc retrieve``'s files). Nothing here is asserted.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from fusion import is_hard
from semloc.datasets import load_dataset
from semloc.io.pairs import read_pairs
from semloc.retrieval.config import RetrievalConfig
from semloc.retrieval.recall import retrieval_recall
from semloc.retrieval.retrieve import retrieve
from semloc.runtime.threads import apply_thread_policy


def methods(checkpoint: Path, num_loc: int) -> dict[str, RetrievalConfig]:
    base = {"num_clusters": 32, "num_loc": num_loc}
    return {
        "vlad": RetrievalConfig(method="vlad", **base),
        "netvlad-untrained": RetrievalConfig(method="netvlad", **base),
        "trained": RetrievalConfig(method="checkpoint", checkpoint=str(checkpoint), **base),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, required=True, help="semloc train netvlad output (.pth)")
    ap.add_argument(
        "--city", nargs=2, action="append", required=True, metavar=("DATASET", "FEATURES"), help="repeatable"
    )
    ap.add_argument("--output", type=Path, required=True)
    ap.add_argument("--d", type=float, default=8.0, help="metres: a good reference's camera centre")
    ap.add_argument("--theta", type=float, default=35.0, help="degrees: a good reference's optical axis")
    ap.add_argument("--ks", type=int, nargs="+", default=[1, 5, 10, 30])
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    apply_thread_policy(None)
    ks = tuple(args.ks)
    print(f"good reference: within {args.d:g} m and {args.theta:g}°; checkpoint {args.checkpoint}\n")
    print("| city | method | subset | n | " + " | ".join(f"@{k}" for k in ks) + " |")
    print("|---|---|---|---:|" + "---:|" * len(ks))
    for root, features in args.city:
        ds = load_dataset(root)
        refs = {r.name: r.pose for r in ds.references}
        subsets = {
            "hard": [q for q in ds.queries if is_hard(q)],
            "other": [q for q in ds.queries if not is_hard(q)],
            "all": list(ds.queries),
        }
        for cond in ds.conditions():
            subsets[cond] = [q for q in ds.queries if q.condition == cond]
        for name, conf in methods(args.checkpoint, max(ks)).items():
            out = args.output / Path(root).name / name
            pairs = retrieve(Path(features), list(refs), [q.name for q in ds.queries], conf, out, images=ds.image_dir)
            flat = read_pairs(pairs)  # once for every subset
            for label, recs in subsets.items():
                rec = retrieval_recall(flat, {q.name: q.pose for q in recs}, refs, args.d, args.theta, ks)
                n = rec["num_queries"]
                cells = " | ".join(f"{round(rec[f'recall@{k}'] * n)}" for k in ks)
                print(f"| {Path(root).name} | {name} | {label} | {n} | {cells} |", flush=True)


if __name__ == "__main__":
    main()
