"""Is the rendered benchmark a real localization problem? Measurements for docs/benchmark.md.

For every query (up to ``--per-condition`` per condition) and its nearest reference image (closest camera
centre whose optical axis is within 45°), ALIKED + LightGlue matches are checked against the ground
truth: a match is an inlier when the query keypoint, back-projected with the query's rendered depth and
reprojected with the GT poses and intrinsics, lands within ``--threshold`` px of the reference keypoint
and is visible there (depth agrees). Dynamic keypoints are those on human/vehicle pixels of the GT labels
(the thesis's Table 10.10 statistic).

    python benchmarks/bench_synth.py DATASET [--preset small]   # generates DATASET first if missing
"""

from __future__ import annotations

import argparse
import logging
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from semloc.datasets.base import ImageRecord, LocalizationDataset
from semloc.datasets.synth import load_synth_dataset, read_depth, read_labels
from semloc.features.base import ExtractorConfig, Features, build_extractor
from semloc.geometry import project
from semloc.io.images import read_image
from semloc.matching.base import MatcherConfig, build_matcher
from semloc.semantics.cityscapes import group_label_ids

logger = logging.getLogger("bench_synth")


def nearest_reference(query: ImageRecord, refs: list[ImageRecord], max_angle: float = 45.0) -> ImageRecord:
    centers = np.array([r.pose.center for r in refs])
    axes = np.array([r.pose.R[2] for r in refs])
    cos = axes @ query.pose.R[2]
    dist = np.linalg.norm(centers - query.pose.center, axis=1)
    dist[cos < np.cos(np.radians(max_angle))] = np.inf
    return refs[int(np.argmin(dist))]


def gt_inliers(
    fq: Features,
    fr: Features,
    m0: np.ndarray,
    q: ImageRecord,
    r: ImageRecord,
    dq: np.ndarray,
    dr: np.ndarray,
    threshold: float,
) -> np.ndarray:
    """Boolean mask over the matched query keypoints: consistent with the true geometry."""
    idx = np.nonzero(m0 >= 0)[0]
    if len(idx) == 0:
        return np.zeros(0, bool)
    kq, kr = fq.keypoints[idx].astype(np.float64), fr.keypoints[m0[idx]].astype(np.float64)
    h, w = dq.shape
    ui = np.clip(np.round(kq[:, 0]).astype(int), 0, w - 1)
    vi = np.clip(np.round(kq[:, 1]).astype(int), 0, h - 1)
    z = dq[vi, ui].astype(np.float64)
    K = q.camera.K()
    rays = np.stack([(kq[:, 0] - K[0, 2]) / K[0, 0], (kq[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(kq))], 1)
    X = q.pose.inverse().transform(rays * z[:, None])
    uv, zr = project(r.camera, r.pose, X)
    ur = np.clip(np.round(uv[:, 0]).astype(int), 0, w - 1)
    vr = np.clip(np.round(uv[:, 1]).astype(int), 0, h - 1)
    seen = dr[vr, ur].astype(np.float64)
    visible = (z > 0) & (zr > 0) & (seen > 0) & (np.abs(seen - zr) < 0.05 * zr + 0.1)
    return visible & (np.linalg.norm(uv - kr, axis=1) < threshold)


def dynamic_groups(feats: Features, labels: np.ndarray) -> dict[str, int]:
    h, w = labels.shape
    u = np.clip(np.round(feats.keypoints[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.round(feats.keypoints[:, 1]).astype(int), 0, h - 1)
    lab = labels[v, u]
    human = np.isin(lab, group_label_ids("human"))
    vehicle = np.isin(lab, group_label_ids("vehicle"))
    return {"total": len(lab), "human": int(human.sum()), "vehicle": int(vehicle.sum())}


def run(ds: LocalizationDataset, keypoints: int, per_condition: int, threshold: float, resize: int) -> dict:
    # the aliked-n16 / lightglue-aliked presets with the requested size
    extractor = build_extractor(
        ExtractorConfig(model="aliked", variant="aliked-n16", max_keypoints=keypoints, resize_max=resize, nms_radius=2)
    )
    matcher = build_matcher(MatcherConfig(model="lightglue", features="aliked"))
    cache: dict[str, Features] = {}
    t_extract, n_extract, t_match, n_match = 0.0, 0, 0.0, 0

    def features(rec: ImageRecord) -> Features:
        nonlocal t_extract, n_extract
        if rec.name not in cache:
            t = time.perf_counter()
            cache[rec.name] = extractor(read_image(ds.image_dir / rec.name))
            t_extract += time.perf_counter() - t
            n_extract += 1
        return cache[rec.name]

    by_cond: dict[str, list[ImageRecord]] = defaultdict(list)
    for q in ds.queries:
        by_cond[q.condition].append(q)
    rows, kp_rows = {}, {}
    for cond in sorted(by_cond):
        qs = by_cond[cond]
        pick = [qs[int(i)] for i in np.linspace(0, len(qs) - 1, min(per_condition, len(qs)))]
        inl, nm, dist = [], [], []
        stats = {"images": 0, "total": 0, "human": 0, "vehicle": 0}
        for q in pick:
            r = nearest_reference(q, ds.references)
            fq, fr = features(q), features(r)
            t = time.perf_counter()
            m0, _ = matcher(fq, fr)
            t_match += time.perf_counter() - t
            n_match += 1
            mask = gt_inliers(fq, fr, m0, q, r, read_depth(ds, q.name), read_depth(ds, r.name), threshold)
            inl.append(int(mask.sum()))
            nm.append(int((m0 >= 0).sum()))
            dist.append(float(np.linalg.norm(q.pose.center - r.pose.center)))
            g = dynamic_groups(fq, read_labels(ds, q.name))
            stats["images"] += 1
            for k in ("total", "human", "vehicle"):
                stats[k] += g[k]
        rows[cond] = {
            "queries": len(pick),
            "inliers_mean": float(np.mean(inl)),
            "inliers_median": float(np.median(inl)),
            "matches_mean": float(np.mean(nm)),
            "distance_mean": float(np.mean(dist)),
            "inlier_ratio": float(np.sum(inl) / max(np.sum(nm), 1)),
        }
        kp_rows[cond] = stats
        logger.info("%s: %s", cond, rows[cond])
    # references used as pairs: the map side of the table
    ref_stats = {"images": 0, "total": 0, "human": 0, "vehicle": 0}
    for rec in ds.references:
        if rec.name in cache:
            g = dynamic_groups(cache[rec.name], read_labels(ds, rec.name))
            ref_stats["images"] += 1
            for k in ("total", "human", "vehicle"):
                ref_stats[k] += g[k]
    kp_rows["reference (day)"] = ref_stats
    return {
        "inliers": rows,
        "keypoints": kp_rows,
        "s_per_extract": t_extract / max(n_extract, 1),
        "s_per_match": t_match / max(n_match, 1),
    }


def print_tables(res: dict) -> None:
    print(
        "\n| condition | queries | GT inliers (mean) | GT inliers (median) | matches (mean) | inlier ratio | distance to ref (m) |"
    )
    print("|---|---|---|---|---|---|---|")
    for cond, r in res["inliers"].items():
        print(
            f"| {cond} | {r['queries']} | {r['inliers_mean']:.0f} | {r['inliers_median']:.0f} | {r['matches_mean']:.0f} "
            f"| {r['inlier_ratio']:.2f} | {r['distance_mean']:.1f} |"
        )
    print(
        "\n| images | condition | keypoints total | static | dynamic | avg/img total | avg/img static | avg/img dynamic "
        "| dynamic share | major dynamic group |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    tot = {"images": 0, "total": 0, "human": 0, "vehicle": 0}
    for cond, s in res["keypoints"].items():
        _row(cond, s)
        for k in tot:
            tot[k] += s[k]
    _row("all", tot)
    print(f"\nALIKED {res['s_per_extract']:.2f} s/image, LightGlue {res['s_per_match']:.2f} s/pair")


def _row(name: str, s: dict) -> None:
    n = max(s["images"], 1)
    dyn = s["human"] + s["vehicle"]
    static = s["total"] - dyn
    major = "vehicle" if s["vehicle"] >= s["human"] else "human"
    share = dyn / max(s["total"], 1)
    print(
        f"| {s['images']} | {name} | {s['total']} | {static} | {dyn} | {s['total'] / n:.0f} | {static / n:.0f} "
        f"| {dyn / n:.0f} | {100 * share:.1f}% | {major} |"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--preset", default="small", help="generate this preset into DATASET if it is missing")
    ap.add_argument("--keypoints", type=int, default=1024)
    ap.add_argument("--resize", type=int, default=640)
    ap.add_argument("--per-condition", type=int, default=10)
    ap.add_argument("--threshold", type=float, default=3.0, help="GT reprojection threshold in pixels")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    if not (args.dataset / "dataset.json").exists():
        from semloc.synth import generate_benchmark

        t = time.perf_counter()
        rep = generate_benchmark(args.preset, args.dataset)
        print(
            f"generated {rep.frames_rendered} frames in {time.perf_counter() - t:.0f} s "
            f"({rep.seconds_per_frame:.2f} s/frame rendering, world {rep.seconds_world:.1f} s)"
        )
    ds = load_synth_dataset(args.dataset)
    print(f"{ds.name}: {len(ds.references)} references, {len(ds.queries)} queries, conditions {ds.conditions()}")
    print_tables(run(ds, args.keypoints, args.per_condition, args.threshold, args.resize))


if __name__ == "__main__":
    main()
