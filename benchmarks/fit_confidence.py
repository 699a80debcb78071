"""Fit the calibrated pose confidence (``src/semloc/localization/confidence.json``) on a rendered benchmark.

    PYTHONPATH=src python benchmarks/fit_confidence.py --benchmark /tmp/tiny-s0 /tmp/tiny-s1 --output /tmp/conf-run

Renders each benchmark first when its folder holds none (``semloc.synth``, ``--preset``, the seed
from a ``-sN`` folder suffix, else 0), runs the pipeline on each (the synth preset with ALIKED and
mutual nearest-neighbour matching, as the tests' tiny run) with the success rule's uncertainty
thresholds switched off (every PnP pose
with ``min_inliers`` inliers is kept, so each can be judged), labels each pose 1 when it is within
(0.5 m, 5°) of the ground truth, fits the logistic model of :mod:`semloc.localization.confidence`
on (log inliers, inlier ratio, log10 rotation uncertainty, log10 position uncertainty ratio), and
writes the table with its provenance (dataset, seed, date, settings) and a predicted-vs-observed
calibration table (on the fitting poses, and 2-fold cross-validated). ``--table`` is where it goes
(default: the packaged file).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
from pathlib import Path

import numpy as np

from semloc.localization.confidence import FEATURES, calibration_table, features, fit_confidence, predict

TABLE = Path(__file__).resolve().parents[1] / "src" / "semloc" / "localization" / "confidence.json"
#: the preset's ALIKED features, mutual nearest-neighbour matching (cheap on a CPU)
SETTINGS = [
    "matching.model=nn",
    "matching.features=",
    "matching.mutual=true",
    "mapping.num_threads=1",
    "localization.max_rotation_uncertainty_deg=1e9",
    "localization.max_position_uncertainty_ratio=1e9",
]
THRESHOLD = (0.5, 5.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--benchmark", type=Path, nargs="+", required=True, help="rendered benchmark folder(s)")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--output", type=Path, required=True, help="parent of the pipeline run folders")
    ap.add_argument("--table", type=Path, default=TABLE)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")

    from semloc.config import replace
    from semloc.datasets.synth import load_synth_dataset
    from semloc.geometry import Pose, pose_error
    from semloc.pipeline import run_pipeline
    from semloc.pipeline.presets import pipeline_preset
    from semloc.synth import generate_benchmark

    settings = [*SETTINGS, f"seed={args.seed}"]
    conf = replace(pipeline_preset(f"synth-{args.preset}"), settings)
    X, y, num_queries, seeds = [], [], 0, []
    for bench in args.benchmark:
        bench_seed = int(bench.name.rsplit("-s", 1)[1]) if "-s" in bench.name else 0
        seeds.append(bench_seed)
        if not (bench / "config.yaml").exists():
            generate_benchmark(args.preset, bench, seed=bench_seed)
        dataset = load_synth_dataset(bench)
        num_queries += len(dataset.queries)
        result = run_pipeline(dataset, conf, args.output / bench.name)
        truth = {q.name: q.pose for q in dataset.queries}
        for line in result.log.read_text().splitlines():
            rec = json.loads(line)
            if rec["fallback"] or rec["rotation_uncertainty_deg"] is None or truth.get(rec["name"]) is None:
                continue
            dt_m, dr = pose_error(Pose.from_qt(rec["qvec"], rec["tvec"]), truth[rec["name"]])
            ratio = rec["num_inliers"] / max(rec["num_correspondences"], 1)
            unc = (rec["rotation_uncertainty_deg"], rec["position_uncertainty_ratio"])
            X.append(features(rec["num_inliers"], ratio, *unc))
            y.append(float(dt_m < THRESHOLD[0] and dr < THRESHOLD[1]))
    X_arr, y_arr = np.array(X), np.array(y)
    model = fit_confidence(X_arr, y_arr)
    p = predict(X_arr, model["coef"], model["mean"], model["scale"])
    # 2-fold cross-validation (alternate poses): calibration on poses the fit did not see
    p_cv = np.empty(len(y_arr))
    for k in range(2):
        test = np.arange(len(y_arr)) % 2 == k
        m = fit_confidence(X_arr[~test], y_arr[~test])
        p_cv[test] = predict(X_arr[test], m["coef"], m["mean"], m["scale"])
    table = {
        "model": "logistic",
        "features": list(FEATURES),
        **model,
        "threshold": {"position_m": THRESHOLD[0], "rotation_deg": THRESHOLD[1]},
        "provenance": {
            "dataset": f"rendered benchmark '{args.preset}' (semloc.synth, seeds {seeds}), {num_queries} queries",
            "pipeline": f"synth-{args.preset} preset with {settings}",
            "seed": args.seed,
            "date": dt.date.today().isoformat(),
            "script": "benchmarks/fit_confidence.py",
            "poses": len(y_arr),
            "within_threshold": int(y_arr.sum()),
        },
        "calibration": calibration_table(p, y_arr),
        "calibration_cross_validated": calibration_table(p_cv, y_arr),
    }
    args.table.write_text(json.dumps(table, indent=2) + "\n")
    print(f"{len(y_arr)} poses, {int(y_arr.sum())} within {THRESHOLD}; table: {args.table}")
    print("| confidence bin | poses | mean predicted | observed (fit) | observed (2-fold CV, predicted) |")
    print("|---|---|---|---|---|")
    cv = {tuple(r["bin"]): r for r in table["calibration_cross_validated"]}
    for r in table["calibration"]:
        c = cv.get(tuple(r["bin"]), {})
        print(
            f"| {r['bin'][0]:.1f}–{r['bin'][1]:.1f} | {r['count']} | {r['predicted']:.3f} | {r['observed']:.3f} | "
            f"{c.get('observed', float('nan')):.3f} ({c.get('count', 0)} poses, {c.get('predicted', float('nan')):.3f}) |"
        )


if __name__ == "__main__":
    main()
