"""Speed against recall: the `exhaustive` baseline and a faster configuration, in one invocation.

    python benchmarks/speed.py --preset tiny                       # synth-tiny, exhaustive vs fast
    python benchmarks/speed.py --preset small --threads 2
    python benchmarks/speed.py --preset tiny --benchmark data/tiny7 # another city (semloc synth --seed 7)
    python benchmarks/speed.py --preset tiny --configs exhaustive,fast --set retrieval.num_loc=5

Each configuration is an overlay preset (src/semloc/presets/<name>.yaml) on the benchmark's base
preset (synth-tiny / synth-small). Both pipelines run into one folder, so stages they share (the
features, retrieval) run once and are reused by the second; a stage reused from an earlier
invocation shows the time it took when it ran (marked "reused"). Pass --fresh to time everything
again. Prints per-stage wall time, the query side's queries/min, and recall per condition at
(0.25 m, 2°), (0.5 m, 5°), (5 m, 10°), plus the speed-up and the recall differences.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import shutil
import sys
import time
from pathlib import Path

STAGES = ("features", "query_pairs", "reference_matches", "mapping", "query_matches", "localization")


def _query_side(sec: dict[str, float], n_q: int, n_r: int) -> float:
    """Seconds the query side costs: its share of extraction, retrieval, query matching, localization."""
    extract = sec.get("features", 0.0) * n_q / max(n_q + n_r, 1)
    return extract + sec.get("query_pairs", 0.0) + sec.get("query_matches", 0.0) + sec.get("localization", 0.0)


def _row_from_result(path: Path, n_q: int, n_r: int) -> dict:
    """A configuration's row from an earlier ``run_pipeline`` result.json (its recorded stage times)."""
    res = json.loads(path.read_text())
    sec = {k: float(v["seconds"]) for k, v in res["stages"].items()}
    loc = res.get("localization", {})
    return {
        "seconds": sec,
        "reused": [k for k, v in res["stages"].items() if v.get("skipped")],
        "total": round(sum(sec.values()), 2),
        "wall_this_run": None,
        "query_side_s": round(_query_side(sec, n_q, n_r), 2),
        "queries_per_min": round(60.0 * n_q / max(_query_side(sec, n_q, n_r), 1e-9), 2),
        "recall": res["metrics"]["recall"],
        "labels": res["metrics"]["threshold_labels"],
        "precision": loc.get("precision", "float32 (before precision was logged)"),
        "mean_matched": loc.get("mean_matched"),
        "num_early_stops": loc.get("num_early_stops"),
        "model_points": res["model"]["num_points3D"],
        "from": str(path),
    }


def _load_dataset(preset: str, benchmark: Path):
    from semloc.datasets.synth import load_synth_dataset
    from semloc.synth import demo_dataset

    if (benchmark / "dataset.json").exists():
        return load_synth_dataset(benchmark)
    return demo_dataset(preset, benchmark)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="tiny", choices=["tiny", "small", "full"])
    parser.add_argument("--benchmark", type=Path, help="benchmark folder (default OUTPUT/benchmark-PRESET)")
    parser.add_argument("--output", type=Path, default=Path("outputs/speed"))
    parser.add_argument("--configs", default="exhaustive,fast", help="overlay presets, the first is the baseline")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--fresh", action="store_true", help="delete the run folder first")
    parser.add_argument("--run-dir", type=Path, help="pipeline folder (default OUTPUT/run-DATASET-PRESET)")
    parser.add_argument("--json", type=Path, help="also write the numbers here")
    parser.add_argument(
        "--baseline",
        action="append",
        default=[],
        metavar="NAME=RESULT_JSON",
        help="take configuration NAME from an earlier run's runs/<hash>/result.json instead of running it "
        "(for a loaded machine; say so when you report it)",
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")

    from semloc.runtime.threads import apply_thread_policy

    policy = apply_thread_policy(args.threads)

    from semloc.pipeline.presets import build_pipeline_config
    from semloc.pipeline.run import run_pipeline

    dataset = _load_dataset(args.preset, args.benchmark or args.output / f"benchmark-{args.preset}")
    base = "synth-tiny" if args.preset == "tiny" else "synth-small"
    run_dir = args.run_dir or args.output / f"run-{dataset.name}-{args.preset}"
    if args.fresh and run_dir.exists():
        shutil.rmtree(run_dir)
    n_q, n_r = len(dataset.queries), len(dataset.references)
    rows: dict[str, dict] = {}
    earlier = dict(b.split("=", 1) for b in args.baseline)
    load_before = os.getloadavg()
    for name in args.configs.split(","):
        if name in earlier:
            rows[name] = _row_from_result(Path(earlier[name]), n_q, n_r)
            continue
        conf = build_pipeline_config(name, args.overrides, base)
        t0 = time.perf_counter()
        result = run_pipeline(dataset, conf, run_dir)
        wall = time.perf_counter() - t0
        sec = result.stage_seconds()
        loc = json.loads((result.stages["localization"].dir / "summary.json").read_text())
        rows[name] = {
            "seconds": {k: round(v, 2) for k, v in sec.items()},
            "reused": result.skipped,
            "total": round(sum(sec.values()), 2),
            "wall_this_run": round(wall, 2),
            "query_side_s": round(_query_side(sec, n_q, n_r), 2),
            "queries_per_min": round(60.0 * n_q / max(_query_side(sec, n_q, n_r), 1e-9), 2),
            "recall": result.metrics["recall"] if result.metrics else {},
            "labels": result.metrics["threshold_labels"] if result.metrics else [],
            "precision": loc.get("precision", ""),
            "mean_matched": loc.get("mean_matched"),
            "num_early_stops": loc.get("num_early_stops"),
            "model_points": json.loads((result.stages["mapping"].dir / "stats.json").read_text())["num_points3D"],
        }
    load_after = os.getloadavg()

    names = list(rows)
    for n in names:
        if rows[n].get("from"):
            print(f"({n}: stage times recorded by an earlier run, {rows[n]['from']})")
    print(f"## Speed: synth-{args.preset} `{dataset.name}` ({n_r} references, {n_q} queries), base preset {base}")
    print(
        f"machine: {platform.machine()}, {policy.available} usable cores, thread policy {policy.threads}, "
        f"load average {load_before[0]:.1f} before / {load_after[0]:.1f} after, "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}"
    )
    print()
    print("| stage (s) | " + " | ".join(names) + " |")
    print("|---|" + "---:|" * len(names))
    for stage in STAGES:
        cells = []
        for n in names:
            if stage not in rows[n]["seconds"]:
                cells.append("— (not run)")
                continue
            mark = " (reused)" if stage in rows[n]["reused"] else ""
            cells.append(f"{rows[n]['seconds'][stage]:.1f}{mark}")
        print(f"| {stage} | " + " | ".join(cells) + " |")
    print("| **total** | " + " | ".join(f"**{rows[n]['total']:.1f}**" for n in names) + " |")
    print("| query side, queries/min | " + " | ".join(f"{rows[n]['queries_per_min']:.1f}" for n in names) + " |")
    print("| matcher precision | " + " | ".join(rows[n]["precision"] or "-" for n in names) + " |")
    print(
        "| retrieved images matched per query | "
        + " | ".join("-" if rows[n]["mean_matched"] is None else f"{rows[n]['mean_matched']:.2f}" for n in names)
        + " |"
    )
    print("| model points | " + " | ".join(str(rows[n]["model_points"]) for n in names) + " |")
    base_name = names[0]
    for n in names[1:]:
        print(
            f"\n{n} vs {base_name}: {rows[base_name]['total'] / max(rows[n]['total'], 1e-9):.2f}x faster whole "
            f"pipeline, query side {rows[n]['queries_per_min'] / max(rows[base_name]['queries_per_min'], 1e-9):.2f}x"
        )
    print()
    labels = rows[base_name]["labels"]
    conds = sorted(c for c in rows[base_name]["recall"] if c != "all") + ["all"]
    header = ["condition"] + [f"{n} {lab}" for lab in labels for n in names]
    print("| " + " | ".join(header) + " |")
    print("|---|" + "---:|" * (len(header) - 1))
    for c in conds:
        cells = [f"{100 * rows[n]['recall'][c][lab]:.1f}" for lab in labels for n in names]
        print(f"| {c} | " + " | ".join(cells) + " |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
