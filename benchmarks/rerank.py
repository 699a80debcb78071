"""What re-ranking the retrieved images costs per query (``localization.rerank``, issue 26).

    python benchmarks/rerank.py --result RUN/runs/<hash>/result.json --queries 24 --threads 2
    python benchmarks/rerank.py --result ... --baseline EXHAUSTIVE/runs/<hash>/result.json

``--result`` is a finished run made with ``localization.rerank: true`` (e.g. ``--set
retrieval.num_loc=30 --set localization.progressive=true --set localization.cascade=nn --set
localization.rerank=true --set localization.rerank_keep=10 --set localization.cascade_accept=false``).
For its first ``--queries`` queries the re-ranking step alone is timed on this machine, from the run's
own features, model and retrieval lists: the cheap matcher on every retrieved image and a PnP-RANSAC
on each image's correspondences (the configured matcher answers nothing here, so the rest of the
localization costs no matching). From the run's log: the images the configured matcher matched per
query and its seconds per query. With ``--baseline`` (an ``exhaustive`` run of the same benchmark) its
matched images and query-side seconds per query are printed beside them. Nothing is written.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import statistics
import sys
import time
from pathlib import Path


def _log(run) -> list[dict]:
    path = run.file("log")
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _seconds_per_query(run, n: int) -> float:
    """The query side's matching + localization seconds per query of a run."""
    stages = run.stages
    return sum(float(stages[s]["seconds"]) for s in ("query_matches", "localization") if s in stages) / max(n, 1)


class _Timed:
    """A match function that adds up the seconds it spends."""

    def __init__(self, fn):
        self.fn, self.seconds, self.calls = fn, 0.0, 0

    def __call__(self, query: str, reference: str):
        t0 = time.perf_counter()
        out = self.fn(query, reference)
        self.seconds += time.perf_counter() - t0
        self.calls += 1
        return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--result", type=Path, required=True, help="runs/<hash>/result.json of a rerank run")
    parser.add_argument("--baseline", type=Path, help="runs/<hash>/result.json of an exhaustive run")
    parser.add_argument("--queries", type=int, default=24)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    if args.threads:
        os.environ["OMP_NUM_THREADS"] = str(args.threads)
    import numpy as np
    import torch

    from semloc.config import from_dict
    from semloc.localization import LocalizationConfig
    from semloc.localization.model import ReferenceModel
    from semloc.matching.base import MatcherConfig
    from semloc.matching.on_demand import OnDemandMatcher
    from semloc.pipeline.diagnose import RunFolder, load_run_dataset
    from semloc.pipeline.localize import _query_inputs, localize_record, retrieved_by_query

    if args.threads:
        torch.set_num_threads(args.threads)
    run = RunFolder(args.result.parent)
    import yaml

    conf = from_dict(
        LocalizationConfig, yaml.safe_load((args.result.parent / "config.yaml").read_text())["localization"]
    )
    if not conf.rerank:
        raise SystemExit(f"{args.result}: localization.rerank is off in this run")
    features = run.stage_output("features", "features")
    model = ReferenceModel(run.stage_output("mapping", "model"))
    retrieved = retrieved_by_query(run.retrieval_pairs())
    dataset = load_run_dataset(run)
    queries = [q for q in dataset.queries if q.name in retrieved][: args.queries]
    cheap_conf = {"model": conf.cascade, **conf.cascade_options}
    empty = np.zeros((0, 2), np.int64)
    total, cheap_s, n_images = [], [], []
    with OnDemandMatcher(from_dict(MatcherConfig, cheap_conf), features, features) as nn:
        for q in queries:
            timed = _Timed(nn)
            inputs = _query_inputs(features, q.name, conf.weighted)
            t0 = time.perf_counter()
            localize_record(
                q, retrieved[q.name], model, inputs, lambda a, b: empty, conf, int(run.summary["seed"]), cascade=timed
            )
            total.append(time.perf_counter() - t0)
            cheap_s.append(timed.seconds)
            n_images.append(timed.calls)
    log = _log(run)
    print(f"## Re-ranking cost: {args.result}")
    print(
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, torch threads {torch.get_num_threads()}"
    )
    print(f"{len(queries)} queries timed, {statistics.mean(n_images):.1f} retrieved images each\n")
    print("| step | s/query (mean) | s/query (median) |")
    print("|---|---:|---:|")
    pnp = [t - c for t, c in zip(total, cheap_s, strict=True)]
    for label, xs in (
        ("cheap matcher on every retrieved image", cheap_s),
        ("PnP per image", pnp),
        ("re-ranking", total),
    ):
        print(f"| {label} | {statistics.mean(xs):.3f} | {statistics.median(xs):.3f} |")
    print()
    print("| run | queries | images matched by the configured matcher / query | matching + localization s/query |")
    print("|---|---:|---:|---:|")
    runs = [("rerank (this run)", run, log)]
    if args.baseline:
        base = RunFolder(args.baseline.parent)
        runs.append(("baseline", base, _log(base)))
    for label, res, lg in runs:
        m = statistics.mean(len(r["matched"]) for r in lg) if lg else 0.0
        print(f"| {label} | {len(lg)} | {m:.2f} | {_seconds_per_query(res, len(lg)):.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
