"""Where the pipeline's time goes: per stage, per model call, and (optionally) per torch op.

    python benchmarks/profile_pipeline.py --preset tiny                 # synth-tiny preset, fresh run
    python benchmarks/profile_pipeline.py --preset small --threads 2
    python benchmarks/profile_pipeline.py --preset tiny --set matching.model=nn --set matching.features=
    python benchmarks/profile_pipeline.py --preset tiny --torch-ops     # + top torch ops of one call

The pipeline runs fresh into OUTPUT/profile-PRESET-<time> (nothing reused) with timers wrapped
around the calls that do the work: the extractor and matcher calls (per model), feature reads,
HDF5 writes, retrieval, triangulation, correspondence gathering and PnP-RANSAC. Prints a stage
table, a call table (count, total, mean, share of the pipeline) and, with --torch-ops, the torch
profiler's top operators (self CPU time) for one extraction and one matcher call.
"""

from __future__ import annotations

import argparse
import functools
import logging
import os
import platform
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

_TOTALS: dict[str, float] = defaultdict(float)
_COUNTS: dict[str, int] = defaultdict(int)
_ACTIVE: list[str] = []


def _timed(label: str | Callable[..., str], fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn`` with its wall time added to ``label`` (nested timed calls are not double counted in
    the outer label's *self* share: the table shows inclusive times, like a profiler's cumulative)."""

    @functools.wraps(fn)
    def run(*args: Any, **kwargs: Any) -> Any:
        name = label(*args) if callable(label) else label
        t0 = time.perf_counter()
        _ACTIVE.append(name)
        try:
            return fn(*args, **kwargs)
        finally:
            _ACTIVE.pop()
            _TOTALS[name] += time.perf_counter() - t0
            _COUNTS[name] += 1

    return run


def _patch(owner: Any, attr: str, label: str | Callable[..., str]) -> None:
    setattr(owner, attr, _timed(label, getattr(owner, attr)))


def instrument() -> None:
    """Wrap the work-doing calls. Functions imported by name into a consumer module are patched
    where the consumer looks them up."""
    import importlib

    fbase = importlib.import_module("semloc.features.base")
    fextract = importlib.import_module("semloc.features.extract")
    loc = importlib.import_module("semloc.localization.core")
    stage = importlib.import_module("semloc.pipeline.localize")
    tri = importlib.import_module("semloc.reconstruction.triangulation")
    mbase = importlib.import_module("semloc.matching.base")
    h5 = importlib.import_module("semloc.io.h5")

    _patch(fbase.Extractor, "__call__", lambda self, *a: f"extract: {self.name} {getattr(self, 'precision', '')}")
    _patch(mbase.Matcher, "__call__", lambda self, *a: f"match: {self.name} {getattr(self, 'precision', '')}")
    _patch(fextract, "read_image", "io: read image")
    _patch(importlib.import_module("semloc.io.features").FeaturesFile, "read", "io: read features (matching)")
    _patch(h5.H5Store, "put", "io: HDF5 stage write")
    _patch(h5.H5Store, "commit", "io: HDF5 commit")
    _patch(loc, "gather_correspondences", "localize: gather 2D-3D")
    _patch(loc, "estimate_pose", "localize: PnP LO-RANSAC (pycolmap)")
    _patch(stage, "ReferenceModel", "localize: open model")
    import pycolmap

    _patch(pycolmap, "triangulate_points", "mapping: pycolmap triangulate_points")
    import semloc.retrieval as retrieval

    _patch(retrieval, "retrieve", "retrieval: retrieve (global descriptors + top-k)")
    _patch(tri, "_verify", "mapping: match verification")


def torch_ops(conf: Any, image_dir: Path, names: list[str], top: int) -> str:
    """Top torch ops (self CPU time) of one extraction and one matcher call on two images."""
    import torch
    from torch.profiler import ProfilerActivity, profile

    from semloc.features.base import build_extractor
    from semloc.io.images import read_image
    from semloc.matching.base import build_matcher

    extractor = build_extractor(conf.features)
    images = [read_image(image_dir / n, grayscale=False) for n in names[:2]]
    feats = [extractor(im) for im in images]  # warm-up
    out = []
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        extractor(images[0])
    out.append(f"### torch ops: one extraction ({conf.features.model}, {extractor.precision})\n")
    out.append(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=top))
    matcher = build_matcher(conf.matching)
    matcher.check(extractor.info())
    matcher(feats[0], feats[1])  # warm-up / build
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        matcher(feats[0], feats[1])
    out.append(f"\n### torch ops: one matcher call ({conf.matching.model}, {matcher.precision})\n")
    out.append(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=top))
    del torch
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="tiny", choices=["tiny", "small", "full"])
    parser.add_argument("--output", type=Path, default=Path("outputs/profile"))
    parser.add_argument("--benchmark", type=Path, help="benchmark folder (default OUTPUT/benchmark-PRESET)")
    parser.add_argument("--config", help="pipeline YAML or preset name (default synth-tiny / synth-small)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--threads", type=int, default=None, help="thread policy count (default: available cores)")
    parser.add_argument("--torch-ops", action="store_true", help="also profile torch ops of one call each")
    parser.add_argument("--top", type=int, default=12, help="rows of the torch-op tables")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")

    from semloc.runtime.threads import apply_thread_policy

    policy = apply_thread_policy(args.threads)

    from semloc.pipeline.presets import build_pipeline_config
    from semloc.pipeline.run import run_pipeline
    from semloc.synth import demo_dataset

    dataset = demo_dataset(args.preset, args.benchmark or args.output / f"benchmark-{args.preset}")
    base = "synth-tiny" if args.preset == "tiny" else "synth-small"
    conf = build_pipeline_config(args.config, args.overrides, base=base)
    instrument()
    run_dir = args.output / f"profile-{args.preset}-{time.strftime('%Y%m%d-%H%M%S')}"
    t0 = time.perf_counter()
    result = run_pipeline(dataset, conf, run_dir)
    wall = time.perf_counter() - t0

    sec = result.stage_seconds()
    n_q, n_r = len(dataset.queries), len(dataset.references)
    print(f"## Profile: synth-{args.preset} ({n_r} references, {n_q} queries), config {result.run_dir.name}")
    load = os.getloadavg()
    print(
        f"machine: {platform.machine()} {platform.processor() or ''} {policy.available} usable cores, "
        f"threads {policy.threads}, load average {load[0]:.1f}/{load[1]:.1f}/{load[2]:.1f}, "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}"
    )
    print(
        f"features {conf.features.model} {conf.features.variant} {conf.features.max_keypoints} kp @ "
        f"{conf.features.resize_max} px ({conf.features.precision}), matcher {conf.matching.model} "
        f"({conf.matching.precision})"
    )
    print()
    print("| stage | seconds | share |")
    print("|---|---:|---:|")
    for name, value in sec.items():
        print(f"| {name} | {value:.1f} | {100 * value / max(wall, 1e-9):.1f} % |")
    print(f"| total (wall) | {wall:.1f} | 100 % |")
    print()
    print("| call | count | total s | mean ms | share of wall |")
    print("|---|---:|---:|---:|---:|")
    for name in sorted(_TOTALS, key=lambda k: -_TOTALS[k]):
        total, count = _TOTALS[name], _COUNTS[name]
        print(f"| {name} | {count} | {total:.1f} | {1000 * total / count:.1f} | {100 * total / wall:.1f} % |")
    print()
    print("(inclusive times: a matcher call includes its own torch work; I/O rows overlap nothing else)")
    if args.torch_ops:
        names = [r.name for r in dataset.references[:2]]
        print()
        print(torch_ops(conf, Path(dataset.image_dir), names, args.top))
    return 0


if __name__ == "__main__":
    sys.exit(main())
