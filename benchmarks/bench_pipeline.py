"""Pipeline benchmark: the synthetic benchmark end to end, per-stage time, throughput, memory, recall.

    python benchmarks/bench_pipeline.py                      # small benchmark, synth-small preset
    python benchmarks/bench_pipeline.py --preset full        # the full benchmark (synth-small pipeline preset)
    python benchmarks/bench_pipeline.py --preset tiny --set matching.model=nn --set matching.features=

The benchmark images are generated (or reused) under OUTPUT/benchmark-PRESET; the pipeline runs
into OUTPUT/run-PRESET (finished stages are reused: pass --fresh to time everything again).
Prints a markdown table for docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import logging
import platform
import resource
import shutil
import sys
import time
from pathlib import Path


def _peak_rss_mb() -> float:
    """Peak resident memory of this process and its finished children (MiB; ru_maxrss is KiB on Linux)."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(own, kids) / 1024.0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="small", choices=["tiny", "small", "full"])
    parser.add_argument("--output", type=Path, default=Path("outputs/demo"))
    parser.add_argument("--config", help="pipeline YAML or preset name (default synth-small / synth-tiny)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--fresh", action="store_true", help="delete the previous run folder first")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S"
    )

    from semloc.evaluation.evaluate import format_recall_table
    from semloc.pipeline.presets import build_pipeline_config
    from semloc.pipeline.run import run_pipeline
    from semloc.synth import demo_dataset

    t0 = time.perf_counter()
    dataset = demo_dataset(args.preset, args.output / f"benchmark-{args.preset}")
    t_generate = time.perf_counter() - t0
    base = "synth-tiny" if args.preset == "tiny" else "synth-small"
    conf = build_pipeline_config(args.config, args.overrides, base=base)
    run_dir = args.output / "run"  # the same folder as `semloc demo --output OUTPUT`: they share every stage
    if args.fresh and run_dir.exists():
        shutil.rmtree(run_dir)
    result = run_pipeline(dataset, conf, run_dir)

    sec = result.stage_seconds()
    n_q, n_r = len(dataset.queries), len(dataset.references)
    extract = sec.get("features", 0.0)
    query_side = extract * n_q / (n_q + n_r) + sec["query_pairs"] + sec["query_matches"] + sec["localization"]
    rows = [
        ("extract", extract),
        ("retrieval", sec["query_pairs"]),
        ("match (reference pairs)", sec["reference_matches"]),
        ("match (query pairs)", sec["query_matches"]),
        ("triangulate", sec["mapping"]),
        ("localize", sec["localization"]),
    ]
    model = __import__("json").loads((result.stages["mapping"].dir / "stats.json").read_text())
    print()
    print(f"## Pipeline: synth-{args.preset} ({n_r} references, {n_q} queries), config {result.run_dir.name}")
    print(
        f"machine: {platform.machine()} {platform.system()}, python {sys.version.split()[0]}, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}"
    )
    print(
        f"features {conf.features.model} {conf.features.variant} {conf.features.max_keypoints} kp @ {conf.features.resize_max} px, "
        f"matcher {conf.matching.model}, {conf.reference_pairs.num_pairs} reference pairs, top-{conf.retrieval.num_loc} {conf.retrieval.method}"
    )
    print()
    print("| stage | seconds |")
    print("|---|---|")
    for name, value in rows:
        print(f"| {name} | {value:.1f} |")
    print(f"| total (pipeline) | {sum(sec.values()):.1f} |")
    print()
    print(f"- benchmark generation/reuse: {t_generate:.1f} s")
    print(f"- localization only: {60.0 * n_q / max(sec['localization'], 1e-9):.0f} queries/min")
    print(
        f"- query side (extract share + retrieval + matching + localization): {60.0 * n_q / max(query_side, 1e-9):.1f} queries/min"
    )
    print(f"- peak memory (max RSS): {_peak_rss_mb():.0f} MiB")
    print(
        f"- model: {model['num_points3D']} points, mean track length {model['mean_track_length']:.2f}, "
        f"mean reprojection error {model['mean_reprojection_error']:.2f} px"
    )
    cached = [n for n in result.skipped]
    if cached:
        print(f"- stages reused from an earlier run (their recorded times are shown): {', '.join(cached)}")
    print()
    if result.metrics is not None:
        print(format_recall_table(result.metrics))
    return 0


if __name__ == "__main__":
    sys.exit(main())
