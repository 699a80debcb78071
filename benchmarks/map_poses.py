"""Poses of `Map.localize` on the Lund door map and the `small` map, to compare two versions of the code.

    python benchmarks/map_poses.py --output outputs/map-poses --save before.json      # with the old code
    python benchmarks/map_poses.py --output outputs/map-poses --compare before.json   # with the new code

Maps are built once under OUTPUT (the Lund door photos without DSC_0006.JPG; the `small` references
with the synth-small preset) and reused, so both runs localize against the same map files and only
the localization path differs. Every Lund door photo (with its COLMAP calibration, or its EXIF focal
length with ``--lund-exif``) and the first ``--small-queries`` small queries (intrinsics given) are
localized in this process. ``--compare`` prints the largest position (map
units) and rotation (degrees) differences per map and exits non-zero when one exceeds the tolerance
(1e-9 / 1e-6 by default) or a query's success flag differs.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
LUND = ROOT / "tests" / "data" / "lund_door"
LUND_HELD_OUT = "DSC_0006.JPG"

logger = logging.getLogger("map_poses")


def lund_map(out: Path, calibrated: bool) -> tuple[Path, list[tuple[str, Path, dict | None]]]:
    from semloc.datasets.colmap import load_colmap
    from semloc.map import build_map
    from semloc.map.api import camera_dict

    map_dir = out / "map-lund-door"
    ds = load_colmap(LUND / "images", LUND / "colmap")
    if not (map_dir / "manifest.json").exists():
        refs = [r for r in ds.references if r.name != LUND_HELD_OUT]
        build_map(LUND / "images", replace(ds, references=refs), map_dir, overwrite=True)
    return map_dir, [
        (r.name, LUND / "images" / r.name, camera_dict(r.camera) if calibrated else None) for r in ds.references
    ]


def small_map(out: Path, small_dir: Path | None, num_queries: int) -> tuple[Path, list[tuple[str, Path, dict | None]]]:
    from semloc.map import build_map
    from semloc.map.api import camera_dict
    from semloc.synth import demo_dataset

    dataset = demo_dataset("small", small_dir or out / "benchmark-small")
    map_dir = out / "map-small"
    if not (map_dir / "manifest.json").exists():
        build_map(dataset.image_dir, replace(dataset, queries=[]), map_dir, preset="synth-small", overwrite=True)
    return map_dir, [
        (q.name, Path(dataset.image_dir) / q.name, camera_dict(q.camera)) for q in dataset.queries[:num_queries]
    ]


def localize_all(map_dir: Path, photos: list[tuple[str, Path, dict | None]]) -> dict[str, dict]:
    from semloc.map import Map

    the_map = Map.load(map_dir)
    out = {}
    for name, path, intrinsics in photos:
        t0 = time.perf_counter()
        res = the_map.localize(path, intrinsics=intrinsics, name=name)
        out[name] = {
            "success": res.success,
            "qvec": res.qvec,
            "tvec": res.tvec,
            "num_inliers": res.num_inliers,
            "seconds": time.perf_counter() - t0,
        }
    return out


def _rotation_deg(q0: list[float], q1: list[float]) -> float:
    """The angle between two rotations from the chord between their unit quaternions (0 for equal ones,
    where ``acos`` of a rounded dot product gives ~1e-6°)."""
    a = np.asarray(q0, dtype=float) / np.linalg.norm(q0)
    b = np.asarray(q1, dtype=float) / np.linalg.norm(q1)
    if float(np.dot(a, b)) < 0:
        b = -b
    return math.degrees(4 * math.asin(min(1.0, float(np.linalg.norm(a - b)) / 2)))


def _center(q: list[float], t: list[float]) -> np.ndarray:
    from semloc.geometry import Pose

    return Pose.from_qt(q, t).center


def compare(before: dict, after: dict, tol_m: float, tol_deg: float) -> bool:
    ok = True
    print("| map | photos | success differs | max position diff | max rotation diff (deg) | inliers differ |")
    print("|---|---:|---:|---:|---:|---:|")
    for label in sorted(before):
        b, a = before[label], after.get(label, {})
        flips = [n for n in b if n not in a or b[n]["success"] != a[n]["success"]]
        both = [n for n in b if n in a and b[n]["success"] and a[n]["success"]]
        dpos = max(
            (
                float(np.linalg.norm(_center(b[n]["qvec"], b[n]["tvec"]) - _center(a[n]["qvec"], a[n]["tvec"])))
                for n in both
            ),
            default=0.0,
        )
        drot = max((_rotation_deg(b[n]["qvec"], a[n]["qvec"]) for n in both), default=0.0)
        inl = sum(1 for n in both if b[n]["num_inliers"] != a[n]["num_inliers"])
        print(f"| {label} | {len(b)} | {len(flips)} | {dpos:.3g} | {drot:.3g} | {inl} |")
        ok &= not flips and dpos <= tol_m and drot <= tol_deg
    return ok


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--output", type=Path, default=Path("outputs/map-poses"))
    parser.add_argument("--small-dir", type=Path, help="an already generated small benchmark")
    parser.add_argument("--small-queries", type=int, default=20)
    parser.add_argument("--skip-small", action="store_true")
    parser.add_argument(
        "--lund-exif",
        action="store_true",
        help="localize the Lund photos from their EXIF focal length (the camera estimation then moves the "
        "poses between versions that estimate differently) instead of the COLMAP calibration",
    )
    parser.add_argument("--save", type=Path, help="write the poses to this JSON file")
    parser.add_argument("--compare", type=Path, help="compare with poses saved earlier")
    parser.add_argument("--tol-m", type=float, default=1e-9)
    parser.add_argument("--tol-deg", type=float, default=1e-6)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    args.output.mkdir(parents=True, exist_ok=True)
    cases = [("lund_door", *lund_map(args.output, calibrated=not args.lund_exif))]
    if not args.skip_small:
        cases.append(("small", *small_map(args.output, args.small_dir, args.small_queries)))
    poses = {label: localize_all(map_dir, photos) for label, map_dir, photos in cases}
    for label, rows in poses.items():
        secs = [r["seconds"] for r in rows.values()]
        logger.info(
            "%s: %d photos, %d localized, median %.2f s",
            label,
            len(rows),
            sum(r["success"] for r in rows.values()),
            float(np.median(secs)),
        )
    if args.save:
        args.save.write_text(json.dumps(poses, indent=1))
    if args.compare:
        return 0 if compare(json.loads(args.compare.read_text()), poses, args.tol_m, args.tol_deg) else 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
