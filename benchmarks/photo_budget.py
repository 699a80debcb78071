"""One photo on a map, step by step: the measured time of each step of `Map.localize` beside the
time the CPU needs at its float32 peak for the arithmetic of the learned steps (the compute bound).

    python benchmarks/photo_budget.py --map LUND_MAP --photo tests/data/lund_door/images/DSC_0006.JPG
    python benchmarks/photo_budget.py --map SMALL_MAP --small-dir SMALL --small-queries 5 --threads 2

Every photo is localized with `Map.localize` in this process, after one warm-up localization of the
first photo; the record's `timings` give decode, features, retrieval, matching and pose. The FLOPs
are then counted (`semloc.runtime.flops.count_flops`: torch's `FlopCounterMode` and the CPU's fused
attention, which it does not count) on the same inputs: the map's extractor on the photo
and the map's matcher on every map image the localization matched (all retrieved ones, or with
progressive localization those it needed). Compute-bound time = FLOPs ÷ peak
(`semloc.runtime.precision.cpu_peak`: threads × 2 FMA × SIMD lanes × 2 × clock). Retrieval and the
pose (PnP + LO-RANSAC in pycolmap) are shown measured only: their FLOPs are not counted, and both
are small. torchvision's `deform_conv2d` (ALIKED) is not counted either, so the bound is a lower
bound. The table gives the median over the photos; "images matched" is the mean.
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys
from pathlib import Path

STEPS = ("decode", "features", "retrieval", "matching", "pose")


def _photos(args: argparse.Namespace) -> list[tuple[str, Path, dict | None]]:
    photos: list[tuple[str, Path, dict | None]] = [(p.name, p, None) for p in args.photo]
    if args.small_dir:
        from semloc.map.api import camera_dict
        from semloc.synth import demo_dataset

        dataset = demo_dataset("small", args.small_dir)
        photos += [
            (q.name, Path(dataset.image_dir) / q.name, camera_dict(q.camera))
            for q in dataset.queries[: args.small_queries]
        ]
    if not photos:
        raise SystemExit("photo_budget.py: give --photo or --small-dir")
    return photos


def measure(map_dir: Path, photos: list[tuple[str, Path, dict | None]]) -> list[dict]:
    """Per photo: the record's step timings, the FLOPs of its features and of its matched pairs."""
    from semloc.io.features import as_stored
    from semloc.io.images import read_image
    from semloc.map import Map
    from semloc.runtime.flops import count_flops

    the_map = Map.load(map_dir)
    name, path, intrinsics = photos[0]
    the_map.localize(path, intrinsics=intrinsics, name=name)  # warm-up: first calls allocate and load
    rows = []
    for name, path, intrinsics in photos:
        res = the_map.localize(path, intrinsics=intrinsics, name=name)
        image = read_image(path)
        extracted = []  # the features, extracted once while their FLOPs are counted
        extract_flops = count_flops(lambda: extracted.append(the_map.extractor(image)))
        feats = as_stored(extracted[0], the_map.conf.features.as_half)
        match_flops = sum(
            count_flops(lambda ref=ref: the_map.matcher(feats, the_map.reference_features(ref))) for ref in res.matched
        )
        rows.append(
            {
                "name": name,
                "success": res.success,
                "timings": res.timings,
                "matched": len(res.matched),
                "flops": {"features": extract_flops, "matching": match_flops},
            }
        )
        logging.getLogger("photo_budget").info(
            "%s: %s, %.2f s, %d images matched",
            name,
            "localized" if res.success else "failed",
            res.timings["total"],
            len(res.matched),
        )
    return rows


def table(label: str, rows: list[dict], peak) -> list[str]:
    """Markdown rows: per step the median measured time, GFLOP, compute bound and their ratio."""
    out = []
    bound_total = 0.0
    for step in STEPS:
        measured = statistics.median(r["timings"].get(step, 0.0) for r in rows)
        flops = [r["flops"].get(step) for r in rows]
        if flops[0] is None:
            out.append(f"| {label} | {step} | {measured:.3f} | — | — | — |")
            continue
        f = statistics.median(flops)
        bound = peak.bound_seconds(f)
        bound_total += bound
        out.append(f"| {label} | {step} | {measured:.3f} | {f / 1e9:.1f} | {bound:.3f} | {measured / bound:.1f}× |")
    total = statistics.median(r["timings"]["total"] for r in rows)
    matched = statistics.mean(r["matched"] for r in rows)
    localized = sum(r["success"] for r in rows)
    out.append(
        f"| {label} | **photo** ({localized}/{len(rows)} localized, {matched:.2f} images matched) | "
        f"**{total:.3f}** | | **{bound_total:.3f}** | {total / bound_total:.1f}× |"
    )
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--map", type=Path, required=True)
    parser.add_argument("--photo", type=Path, action="append", default=[], help="a photo (repeatable; EXIF camera)")
    parser.add_argument("--small-dir", type=Path, help="the small benchmark: its first --small-queries queries")
    parser.add_argument("--small-queries", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--label", default="", help="the map's name in the table (default: the folder name)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")

    from semloc.runtime.threads import apply_thread_policy

    apply_thread_policy(args.threads)
    from semloc.runtime.precision import cpu_peak

    rows = measure(args.map, _photos(args))
    peak = cpu_peak(args.threads)
    print(f"\nCPU: {peak.describe()}\n")
    print("| map | step | measured (s) | GFLOP | compute-bound (s) | measured ÷ bound |")
    print("|---|---|---:|---:|---:|---:|")
    print("\n".join(table(args.label or args.map.name, rows, peak)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
