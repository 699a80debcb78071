"""Ray overhead: the tiny benchmark's pipeline with the local executor, then on a local Ray with
2 workers, per stage: seconds, Ray − local, and that difference's share of the Ray time.

    python benchmarks/ray_overhead.py                            # synth-tiny preset + NN matching (tests' config)
    python benchmarks/ray_overhead.py --set features.model=sift --set features.variant= ...

Both runs start from empty output folders under OUTPUT (default outputs/ray-overhead); the benchmark
images are generated (or reused) under OUTPUT/benchmark-tiny. Ray is started once before the Ray run
(its start-up time is reported on its own line) with 2 CPUs, a 200 MB object store and its session
files under OUTPUT/ray-session; the pipeline then uses it (``executor.kind=ray``, no address) with
one CPU (one torch thread) per worker. The local run uses ``--local-threads`` torch threads (default 1,
as each worker: then results must be identical, and the ideal Ray time of a distributed stage is
the local time ÷ workers; overhead = Ray − ideal).
Prints a markdown table for docs/benchmarks.md and whether poses, features and matches are identical.
"""

from __future__ import annotations

import argparse
import logging
import platform
import resource
import shutil
import time
from pathlib import Path

import h5py
import numpy as np

#: the test suite's tiny run (tests/conftest.py TINY_RUN_OVERRIDES): ALIKED-n16 + mutual NN
DEFAULT_OVERRIDES = ["matching.model=nn", "matching.features=", "matching.mutual=true"]
STAGES = ("features", "reference_matches", "mapping", "query_pairs", "query_matches", "localization")


def _same_store(a: Path, b: Path) -> bool:
    from semloc.io.h5 import list_entries

    if sorted(list_entries(a)) != sorted(list_entries(b)):
        return False
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        for key in list_entries(a):
            for name in fa[key]:
                if not np.array_equal(fa[key][name][()], fb[key][name][()]):
                    return False
    return True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--output", type=Path, default=Path("outputs/ray-overhead"))
    parser.add_argument("--set", dest="overrides", action="append", default=None, metavar="KEY=VALUE")
    parser.add_argument("--workers", type=int, default=2, help="Ray workers (one CPU each)")
    parser.add_argument(
        "--local-threads", type=int, default=1, help="torch threads of the local run (1: same as each worker)"
    )
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S"
    )

    import ray
    import torch

    from semloc.pipeline.presets import build_pipeline_config
    from semloc.pipeline.run import run_pipeline
    from semloc.synth import demo_dataset

    overrides = DEFAULT_OVERRIDES if args.overrides is None else args.overrides
    dataset = demo_dataset("tiny", args.output / "benchmark-tiny")
    for name in ("local", "ray", "ray-session"):
        shutil.rmtree(args.output / name, ignore_errors=True)
    torch.set_num_threads(args.local_threads)
    conf = build_pipeline_config(None, overrides, base="synth-tiny")
    t0 = time.perf_counter()
    local = run_pipeline(dataset, conf, args.output / "local")
    local_total = time.perf_counter() - t0
    local_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    peaks: dict[str, str] = {}

    class _Peaks(logging.Handler):  # the executor logs its workers' peak memory after each stage
        def emit(self, record: logging.LogRecord) -> None:
            msg = record.getMessage()
            if "peak memory" in msg:
                peaks[msg.split(":")[0]] = msg.rsplit("peak memory ", 1)[1]

    logging.getLogger("semloc.runtime.ray_executor").addHandler(_Peaks())
    t0 = time.perf_counter()
    ray.init(
        num_cpus=args.workers,
        object_store_memory=200 * 1024 * 1024,
        _temp_dir=str((args.output / "ray-session").resolve()),
        include_dashboard=False,
        log_to_driver=False,
    )
    ray_start = time.perf_counter() - t0
    try:
        ray_conf = build_pipeline_config(
            None,
            overrides + ["executor.kind=ray", f"executor.num_workers={args.workers}", "executor.num_cpus=1"],
            base="synth-tiny",
        )
        t0 = time.perf_counter()
        remote = run_pipeline(dataset, ray_conf, args.output / "ray")
        ray_total = time.perf_counter() - t0
    finally:
        ray.shutdown()

    ls, rs = local.stage_seconds(), remote.stage_seconds()
    print(
        f"\nmachine: {platform.machine()}, {platform.processor() or 'cpu'}, {__import__('os').cpu_count()} cores; "
        f"date {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; config synth-tiny + {' '.join(overrides)}"
    )
    print(f"local: {args.local_threads} torch threads; Ray: {args.workers} workers × 1 CPU\n")
    ideal_note = "local ÷ workers" if args.local_threads == 1 else "local (threads differ: no ideal)"
    print(f"| stage | local s | Ray s | ideal Ray s ({ideal_note}) | Ray − ideal s | overhead share of Ray time |")
    print("|---|---:|---:|---:|---:|---:|")
    for st in STAGES:
        a, b = ls.get(st, 0.0), rs.get(st, 0.0)
        ideal = a if (st == "mapping" or args.local_threads != 1) else a / args.workers
        share = (b - ideal) / b if b > 0 else 0.0
        where = " (on the driver, both)" if st == "mapping" else ""
        print(f"| {st}{where} | {a:.1f} | {b:.1f} | {ideal:.1f} | {b - ideal:+.1f} | {share:.0%} |")
    print(f"| Ray start (ray.init, 2 CPUs) | – | {ray_start:.1f} | 0 | {ray_start:+.1f} | – |")
    print(f"| total (pipeline + Ray start) | {local_total:.1f} | {ray_total + ray_start:.1f} | | | |")
    same_poses = local.poses.read_text() == remote.poses.read_text()
    same = {
        st: _same_store(local.stages[st].outputs[out], remote.stages[st].outputs[out])
        for st, out in (("features", "features"), ("reference_matches", "matches"), ("query_matches", "matches"))
    }
    print(f"local run's peak memory (this process): {local_rss:.0f} MiB")
    print("Ray workers' peak memory per stage: " + ", ".join(f"{k} {v}" for k, v in peaks.items()))
    print(f"\nidentical: poses {same_poses}, " + ", ".join(f"{k} {v}" for k, v in same.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
