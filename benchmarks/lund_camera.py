"""Localization error on the Lund door photos by where the camera comes from (leave-one-out).

    PYTHONPATH=src python benchmarks/lund_camera.py --work /tmp/lund-camera [--features sift|aliked]

For each of the 12 photos of tests/data/lund_door: a map of the other eleven (``semloc map build``
with the ground-truth poses; features and matches cached across folds), then the photo localized
with ``Map.localize`` five ways — the calibrated intrinsics given; EXIF as it is (``camera_mode
fixed``); EXIF refined (``refine``); EXIF removed and the focal length estimated (``estimate``);
EXIF removed and the default field of view kept (``fixed``). Prints a markdown table (median / max
position error in % of the median camera spacing, rotation error, focal-length error against the
calibrated 1217.69 px, success count) and writes every record to ``WORK/records.json``.
``--features aliked`` uses ALIKED + LightGlue (the map preset's default; slow on a CPU), ``--features
realtime`` the ``realtime`` preset (XFeat + LighterGlue).
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
from pathlib import Path

import numpy as np

from semloc.testing import LUND_SIFT_MAP, strip_exif

ROOT = Path(__file__).resolve().parents[1]
LUND = ROOT / "tests" / "data" / "lund_door"
NAMES = [f"DSC_{i:04d}.JPG" for i in range(1, 13)]
SIFT = LUND_SIFT_MAP
ALIKED = ["retrieval.num_loc=4", "retrieval.num_clusters=32", "mapping.num_threads=1"]
#: --features → (map preset, --set overrides)
SETTINGS = {"sift": ("default", SIFT), "aliked": ("default", ALIKED), "realtime": ("realtime", ALIKED)}
#: (label, EXIF kept, intrinsics given, camera_mode)
CASES = [
    ("intrinsics given", True, True, "fixed"),
    ("EXIF focal, fixed", True, False, "fixed"),
    ("EXIF focal, refined", True, False, "refine"),
    ("no EXIF, focal estimated", False, False, "estimate"),
    ("no EXIF, default field of view refined", False, False, "refine"),
    ("no EXIF, default field of view", False, False, "fixed"),
]


def fold_model(dst: Path, exclude: str) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    for f in ("cameras.txt", "points3D.txt"):
        shutil.copy(LUND / "colmap" / f, dst / f)
    lines = [ln for ln in (LUND / "colmap" / "images.txt").read_text().splitlines() if not ln.startswith("#")]
    out = [x for i in range(0, len(lines), 2) if lines[i].split()[-1] != exclude for x in (lines[i], "")]
    (dst / "images.txt").write_text("\n".join(out) + "\n")
    return dst


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--features", choices=sorted(SETTINGS), default="sift")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)

    from semloc.cli import main as cli
    from semloc.datasets.colmap import read_colmap_model
    from semloc.geometry import Pose, pose_error
    from semloc.map import Map

    cams, gt = read_colmap_model(LUND / "colmap")
    cam = cams[NAMES[0]]
    intrinsics = {"model": cam.model, "width": cam.width, "height": cam.height, "params": cam.params.tolist()}
    c = np.stack([p.center for p in gt.values()])
    d = np.linalg.norm(c[:, None] - c[None], axis=2)
    np.fill_diagonal(d, np.inf)
    spacing = float(np.median(d.min(1)))
    bare = args.work / "bare"
    bare.mkdir(parents=True, exist_ok=True)
    for n in NAMES:
        strip_exif(LUND / "images" / n, bare / n)
    preset, settings = SETTINGS[args.features]
    sets = ["--preset", preset, *[a for kv in settings for a in ("--set", kv)]]
    records: dict[str, dict[str, dict]] = {label: {} for label, *_ in CASES}
    for name in NAMES:
        fold = args.work / name.split(".")[0]
        map_dir = fold / "map"
        if not (map_dir / "manifest.json").exists():
            model = fold_model(fold / "model", name)
            rc = cli(["map", "build", "--images", str(LUND / "images"), "--colmap", str(model), "--output", str(map_dir),
                      "--cache", str(args.work / "cache"), "--overwrite", *sets])  # fmt: skip
            assert rc == 0, f"map build failed for {name}"
        m = Map.load(map_dir)
        for label, exif, given, mode in CASES:
            photo = (LUND / "images" / name) if exif else (bare / name)
            res = m.localize(photo, intrinsics=intrinsics if given else None, name=name, camera_mode=mode)
            rec = res.to_dict()
            if res.pose is not None:
                dt_m, dr = pose_error(res.pose, gt[name])
                rec["error"] = [dt_m, dr]
            else:
                p = Pose.identity()
                rec["error"] = [float(np.linalg.norm(p.center - gt[name].center)), 180.0]
            rec.pop("inliers")
            records[label][name] = rec
        print(name, {label: records[label][name]["error"] for label, *_ in CASES}, flush=True)
    (args.work / "records.json").write_text(json.dumps(records, indent=1))
    print(f"\nLund door, leave-one-out, {args.features}; median camera spacing {spacing:.4f} map units\n")
    print("| camera | localized | position error median / max (% of spacing) | rotation error median / max (°) "
          "| focal error median / max (%) | position uncertainty median (% of spacing) | confidence median |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for label, *_ in CASES:
        recs = list(records[label].values())
        ok = [r for r in recs if r["success"]]
        t = np.array([r["error"][0] for r in ok]) / spacing * 100 if ok else np.array([np.nan])
        rr = np.array([r["error"][1] for r in ok]) if ok else np.array([np.nan])
        f = np.array([abs(r["focal_length"] / cam.params[0] - 1) * 100 for r in ok]) if ok else np.array([np.nan])
        u = np.array([r["position_uncertainty"] or np.nan for r in ok]) / spacing * 100 if ok else np.array([np.nan])
        conf = np.array([r["confidence"] or 0.0 for r in ok]) if ok else np.array([np.nan])
        print(f"| {label} | {len(ok)}/{len(recs)} | {np.median(t):.2f} / {t.max():.2f} | {np.median(rr):.3f} / "
              f"{rr.max():.3f} | {np.median(f):.2f} / {f.max():.2f} | {np.nanmedian(u):.3f} | {np.median(conf):.2f} |")  # fmt: skip


if __name__ == "__main__":
    main()
