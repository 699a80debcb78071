"""Two sets of per-query records on one rendered city side by side: localized per condition and sequence.

Reads the ``.jsonl`` records that ``benchmarks/fusion.py`` and ``benchmarks/normalize.py`` write (one
object per query: ``name``, ``success``, ``qvec``, ``tvec``), judges every query at (0.5 m, 5°) against
the benchmark's ground truth and prints, for BEFORE and AFTER, the queries localized per condition, per
sequence, on the hard queries (night, fog, winter and every walk) and in all, with the queries won and
lost in each, then their names:

    python benchmarks/records_diff.py --benchmark small1 \\
        outputs/fusion-small1/aliked.jsonl outputs/fusion-small1-trained/aliked.jsonl
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from fusion import is_hard
from semloc.datasets import load_dataset
from semloc.geometry import Pose, pose_error


def localized(path: Path, gt: dict[str, Pose], d_m: float, deg: float) -> set[str]:
    ok = set()
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        rec = json.loads(line)
        if rec["name"] not in gt or not rec["success"] or not rec["qvec"]:
            continue
        dt, dr = pose_error(Pose.from_qt(rec["qvec"], rec["tvec"]), gt[rec["name"]])
        if dt <= d_m and dr <= deg:
            ok.add(rec["name"])
    return ok


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--benchmark", type=Path, required=True)
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    ap.add_argument("--d", type=float, default=0.5)
    ap.add_argument("--theta", type=float, default=5.0)
    args = ap.parse_args()
    ds = load_dataset(args.benchmark)
    gt = {q.name: q.pose for q in ds.queries if q.pose is not None}
    groups: dict[str, set[str]] = {}
    for q in ds.queries:
        groups.setdefault(q.condition, set()).add(q.name)
    for q in ds.queries:
        groups.setdefault(q.sequence, set()).add(q.name)
    groups["hard"] = {q.name for q in ds.queries if is_hard(q)}
    groups["all"] = set(gt)
    sides = {
        label: localized(p, gt, args.d, args.theta) for label, p in (("before", args.before), ("after", args.after))
    }
    print(f"{args.benchmark}: localized at ({args.d:g} m, {args.theta:g}°); before {args.before}, after {args.after}\n")
    print("| group | n | before | after | won | lost |\n|---|---:|---:|---:|---:|---:|")
    for name, members in groups.items():
        b, a = sides["before"] & members, sides["after"] & members
        print(f"| {name} | {len(members)} | {len(b)} | {len(a)} | {len(a - b)} | {len(b - a)} |")
    print(f"\nwon: {sorted(sides['after'] - sides['before'])}\nlost: {sorted(sides['before'] - sides['after'])}")


if __name__ == "__main__":
    main()
