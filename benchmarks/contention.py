"""Two LightGlue processes at once against one alone, without and with semloc's thread policy.

    python benchmarks/contention.py --features RUN/features/<hash>/features.h5 --pairs 6
    python benchmarks/contention.py --pairs 6                 # random keypoints instead of real features

Each measurement starts fresh worker processes that build LightGlue (ALIKED weights), warm up, and
match --pairs pairs, reporting seconds per pair. "before" is a worker as semloc ran before the
policy: no thread variables (torch's default pool of one thread per core, OpenMP's default
spin-waiting); "after" calls semloc.runtime.threads.apply_thread_policy() before torch loads (threads from
the affinity mask / cgroup quota, passive waiting). The table gives the time per pair alone, two at
once, and the share of the alone speed each of the two keeps (a fair share on a machine with as
many cores as one process uses is 50 %). Other jobs on the machine distort all of it: compare the
columns of one invocation, not numbers across invocations.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

CLEAR = (
    "OMP_NUM_THREADS",
    "MKL_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "OMP_WAIT_POLICY",
    "GOMP_SPINCOUNT",
    "KMP_BLOCKTIME",
    "SEMLOC_THREADS",
)


def worker(args: argparse.Namespace) -> int:
    if args.policy == "after":
        from semloc.runtime.threads import apply_thread_policy

        apply_thread_policy(None, import_libraries=False)
    import h5py
    import numpy as np
    import torch

    from semloc.features.base import Features
    from semloc.matching.base import MatcherConfig, build_matcher

    rng = np.random.default_rng(0)
    feats: list[Features] = []
    if args.features:
        with h5py.File(args.features, "r") as fh:
            names: list[str] = []
            fh.visit(lambda n: names.append(n.rsplit("/", 1)[0]) if n.endswith("/keypoints") else None)
            for n in sorted(names)[: args.pairs + 1]:
                g = fh[n]
                feats.append(
                    Features(g["keypoints"][()], g["scores"][()], g["descriptors"][()].T, tuple(g["image_size"][()]))
                )
    while len(feats) < args.pairs + 1:
        d = rng.normal(size=(1024, 128)).astype(np.float32)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        feats.append(Features(rng.uniform(0, [640, 480], (1024, 2)), np.ones(1024), d, (640, 480)))
    matcher = build_matcher(MatcherConfig(model="lightglue", features="aliked", precision="float32"))
    matcher(feats[0], feats[1])  # build + warm-up
    if args.start_at:
        time.sleep(max(0.0, args.start_at - time.time()))  # start the timed part together
    t0 = time.perf_counter()
    for i in range(args.pairs):
        matcher(feats[i], feats[i + 1])
    sec = (time.perf_counter() - t0) / args.pairs
    print(json.dumps({"s_per_pair": sec, "threads": torch.get_num_threads()}))
    return 0


def _run(policy: str, copies: int, args: argparse.Namespace) -> list[dict]:
    env = {k: v for k, v in os.environ.items() if k not in CLEAR}
    cmd = [sys.executable, __file__, "--worker", "--policy", policy, "--pairs", str(args.pairs)]
    if args.features:
        cmd += ["--features", str(args.features)]
    start_at = time.time() + args.startup  # every copy loads torch and LightGlue before this
    procs = [
        subprocess.Popen([*cmd, "--start-at", str(start_at)], env=env, stdout=subprocess.PIPE, text=True)
        for _ in range(copies)
    ]
    out = []
    for p in procs:
        stdout, _ = p.communicate()
        if p.returncode != 0:
            raise RuntimeError(f"worker failed ({p.returncode})")
        out.append(json.loads(stdout.strip().splitlines()[-1]))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--features", type=Path, help="a features.h5 with ALIKED features (default: random)")
    parser.add_argument("--pairs", type=int, default=6)
    parser.add_argument("--startup", type=float, default=90.0, help="seconds allowed for workers to load")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--policy", choices=["before", "after"], default="after", help=argparse.SUPPRESS)
    parser.add_argument("--start-at", type=float, default=0.0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        return worker(args)

    load0 = os.getloadavg()[0]
    rows = {}
    for policy in ("before", "after"):
        alone = _run(policy, 1, args)[0]
        two = _run(policy, 2, args)
        rows[policy] = (alone, two)
    load1 = os.getloadavg()[0]
    print(
        f"## Two LightGlue processes vs one ({args.pairs} pairs each, {'real' if args.features else 'random'} features)"
    )
    print(
        f"{os.cpu_count()} logical cores, affinity {len(os.sched_getaffinity(0))}, load average {load0:.1f} before / "
        f"{load1:.1f} after (other jobs included), {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}"
    )
    print()
    print("| | threads | alone s/pair | two at once s/pair (each) | share of alone speed kept |")
    print("|---|---:|---:|---:|---:|")
    for policy, (alone, two) in rows.items():
        each = [t["s_per_pair"] for t in two]
        share = alone["s_per_pair"] / max(each)
        print(
            f"| {policy} policy | {alone['threads']} | {alone['s_per_pair']:.2f} | "
            f"{' / '.join(f'{t:.2f}' for t in each)} | {100 * share:.0f} % |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
