"""A map built from a benchmark's references + ``semloc localize`` over its queries vs ``semloc run``.

Runs ``semloc run`` on the rendered benchmark (stages cached in OUTPUT/run), then ``semloc map build
--poses --cameras`` from the references only and ``semloc localize`` over every query with the same
preset, and prints the recall of both (and the largest pose difference between them):

    semloc synth --preset small --output bench-small
    python benchmarks/map_vs_run.py --dataset bench-small --preset synth-small --output outputs/map-vs-run

Extra ``--set key=value`` overrides go to both. The test ``tests/test_ownplace.py::
test_tiny_benchmark_map_matches_semloc_run`` does the same on the tiny benchmark.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from semloc.cli import main as semloc
from semloc.datasets import load_dataset
from semloc.evaluation.evaluate import evaluate, format_recall_table
from semloc.geometry import Pose, pose_error
from semloc.io.poses import read_submission, write_submission


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, required=True, help="rendered benchmark folder (semloc synth)")
    ap.add_argument("--preset", default="synth-small")
    ap.add_argument("--output", type=Path, required=True)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--cache", type=Path, help="map build's feature/match cache (semloc map build --cache)")
    args = ap.parse_args()
    sets = [a for kv in args.overrides for a in ("--set", kv)]
    ds = load_dataset(args.dataset)
    out = args.output
    out.mkdir(parents=True, exist_ok=True)

    assert (
        semloc(["run", "--dataset", str(args.dataset), "--config", args.preset, "--output", str(out / "run"), *sets])
        == 0
    )
    result = json.loads((out / "run" / "result.json").read_text())
    log = [json.loads(line) for line in Path(result["log"]).read_text().splitlines()]
    run_poses = {e["name"]: Pose.from_qt(e["qvec"], e["tvec"]) for e in log if not e["fallback"]}

    refs = write_submission(out / "references.txt", {r.name: r.pose for r in ds.references})
    cams = out / "cameras.txt"
    cams.write_text(
        "".join(
            f"{r.name} {r.camera.model} {r.camera.width} {r.camera.height} {' '.join(map(repr, r.camera.params.tolist()))}\n"
            for r in ds.references + ds.queries
        )
    )
    map_dir = out / "map"
    build = ["map", "build", "--images", str(ds.image_dir), "--poses", str(refs), "--cameras", str(cams)]
    cache = ["--cache", str(args.cache)] if args.cache else []
    assert semloc([*build, "--output", str(map_dir), "--preset", args.preset, "--overwrite", *cache, *sets]) == 0
    photos = [str(Path(ds.image_dir) / q.name) for q in ds.queries]
    loc = ["localize", "--map", str(map_dir), *photos, "--relative-to", str(ds.image_dir), "--intrinsics", str(cams)]
    assert semloc([*loc, "--output", str(out / "localize.txt"), "--format", "txt"]) == 0
    map_poses = read_submission(out / "localize.txt")

    gt = {q.name: q.pose for q in ds.queries}
    conditions = {q.name: q.condition for q in ds.queries}
    m_run, m_map = evaluate(run_poses, gt, conditions), evaluate(map_poses, gt, conditions)
    print(format_recall_table(m_run, title="semloc run (localized queries)"))
    print(format_recall_table(m_map, title="map + semloc localize"))
    common = sorted(set(run_poses) & set(map_poses))
    diffs = [pose_error(run_poses[n], map_poses[n]) for n in common]
    print(
        f"localized: run {len(run_poses)}, map {len(map_poses)}, both {len(common)}; largest difference "
        f"{max((d[0] for d in diffs), default=0):.2e} m, {max((d[1] for d in diffs), default=0):.2e} deg"
    )
    same = m_run["recall"] == m_map["recall"]
    print("same recall" if same else "RECALL DIFFERS")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
