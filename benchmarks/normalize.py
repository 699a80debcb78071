"""Query-photo normalization (``normalize.method``) on a rendered city: per condition, per route, per class.

Builds a map from the benchmark's references (``semloc map build --poses --cameras``, the preset's
settings; cached in OUTPUT/map), prints the luminance statistics of the query photos per condition
(what ``auto`` decides on), then localizes every query with ``Map.localize`` once per method and prints
the queries localized at (0.5 m, 5°) per condition and per sequence, the recall, the failure classes of
``semloc diagnose`` and the cost per query:

    semloc synth --preset small --seed 1 --output small1
    python benchmarks/normalize.py --benchmark small1 --output outputs/normalize-small1 \\
        --methods none,clahe,auto

Results go to OUTPUT/<method>.jsonl (one ``semloc localize`` record per query) and are resumed from
there. ``Map.localize`` is deterministic (RANSAC seeded by the query's name), so ``auto`` reuses the
``none`` or ``clahe`` record of a photo when that is what ``auto`` chooses for it and that record exists
(the same call on the same input); ``--no-reuse`` localizes it again.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import time
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import yaml

from semloc.cli import main as semloc
from semloc.datasets import load_dataset
from semloc.evaluation.diagnose import DiagnosisConfig, QueryEvidence, diagnose
from semloc.evaluation.evaluate import evaluate
from semloc.features.normalize import chosen_method, normalized, photo_stats
from semloc.geometry import Pose
from semloc.io.images import read_image
from semloc.io.poses import write_submission
from semloc.map import Map
from semloc.map.api import LocalizationResult
from semloc.runtime.threads import apply_thread_policy

CLASSES = ("localized", "good_retrieved", "retrieval_missed", "no_good_reference")


def build_map(ds, bench: Path, out: Path, preset: str, sets: list[str], cache: Path | None = None) -> Path:
    """The map of the benchmark's references in OUT/map (built once), its stage cache in ``cache``
    (default OUT/cache; another output's cache reuses the stages whose settings are unchanged)."""
    map_dir = out / "map"
    if (map_dir / "manifest.json").exists():
        return map_dir
    refs = write_submission(out / "references.txt", {r.name: r.pose for r in ds.references})
    cams = out / "cameras.txt"
    cams.write_text(
        "".join(
            f"{r.name} {r.camera.model} {r.camera.width} {r.camera.height} "
            f"{' '.join(map(repr, r.camera.params.tolist()))}\n"
            for r in ds.references + ds.queries
        )
    )
    cmd = ["map", "build", "--images", str(ds.image_dir), "--poses", str(refs), "--cameras", str(cams)]
    cmd += ["--output", str(map_dir), "--preset", preset, "--cache", str(cache or out / "cache"), *sets]
    if semloc(cmd) != 0:
        raise SystemExit(f"semloc map build failed for {bench}")
    return map_dir


def read_records(path: Path) -> dict[str, dict]:
    if not path.exists():
        return {}
    out = {}
    for line in path.read_text().splitlines():
        if line.strip():
            rec = json.loads(line)
            out[rec["name"]] = rec
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--benchmark", type=Path, required=True, help="rendered benchmark folder (semloc synth)")
    ap.add_argument("--output", type=Path, required=True)
    ap.add_argument("--preset", default="synth-small", help="the map's preset (synth-small: `exhaustive`)")
    ap.add_argument("--methods", default="none,clahe,auto", help="comma-separated normalize.method values")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="map build --set key=value")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-reuse", action="store_true", help="auto: localize every photo again")
    ap.add_argument("--limit", type=int, default=0, help="only the first N queries (a quick look)")
    ap.add_argument(
        "--loc",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="localization setting over the map's for these runs, e.g. covisibility_clustering=true; the records "
        "go to OUTPUT/<method>+<KEY=VALUE...>.jsonl",
    )
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    apply_thread_policy(args.threads)
    ds = load_dataset(args.benchmark)
    out = args.output
    out.mkdir(parents=True, exist_ok=True)
    sets = [a for kv in args.overrides for a in ("--set", kv)]
    map_dir = build_map(ds, args.benchmark, out, args.preset, sets)
    m = Map.load(map_dir)
    tag = ""
    if args.loc:  # Map.localize reads the map's localization config: replaced here for the whole run
        changes = {k: yaml.safe_load(v) for k, v in (kv.split("=", 1) for kv in args.loc)}
        m.loc_conf = dataclasses.replace(m.loc_conf, **changes)
        tag = "+" + ",".join(args.loc)
    queries = sorted(ds.queries, key=lambda q: q.name)
    if args.limit:
        queries = queries[: args.limit]

    # what auto decides on: the photos' luminance, per condition
    stats = {q.name: photo_stats(read_image(Path(ds.image_dir) / q.name)) for q in queries}
    by_cond: dict[str, list[tuple[float, float]]] = defaultdict(list)
    for q in queries:
        by_cond[q.condition].append(stats[q.name])
    auto_conf = m.normalize_config("auto")
    print(
        f"\nquery luminance per condition (auto: dark_below {auto_conf.dark_below}, contrast_below "
        f"{auto_conf.contrast_below})\n"
    )
    print(
        "| condition | photos | mean luminance min / median / max | luminance std min / median / max | auto normalizes |"
    )
    print("|---|---:|---|---|---:|")
    for cond in sorted(by_cond):
        mean, std = (np.array(v) for v in zip(*by_cond[cond], strict=True))
        chosen = sum(
            1
            for q in queries
            if q.condition == cond
            and (stats[q.name][0] < auto_conf.dark_below or stats[q.name][1] < auto_conf.contrast_below)
        )
        print(
            f"| {cond} | {len(mean)} | {mean.min():.3f} / {np.median(mean):.3f} / {mean.max():.3f} | "
            f"{std.min():.3f} / {np.median(std):.3f} / {std.max():.3f} | {chosen} |"
        )

    methods = [s.strip() for s in args.methods.split(",") if s.strip()]
    results: dict[str, dict[str, dict]] = {}
    computed: dict[str, list[float]] = defaultdict(list)
    norm_ms: dict[str, list[float]] = defaultdict(list)
    for method in methods:
        path = out / f"{method}{tag}.jsonl"
        have = read_records(path)
        conf = m.normalize_config(method)
        t_method = time.perf_counter()
        with path.open("a") as fh:
            for q in queries:
                if q.name in have:
                    continue
                image = read_image(Path(ds.image_dir) / q.name)
                effective = chosen_method(image, conf)
                reuse = results.get(effective, {}).get(q.name) if method == "auto" and not args.no_reuse else None
                if reuse is not None:
                    rec = dict(reuse)
                else:
                    t0 = time.perf_counter()
                    res: LocalizationResult = m.localize(image, intrinsics=q.camera, name=q.name, normalize=conf)
                    computed[method].append(time.perf_counter() - t0)
                    norm_ms[method].append(1000 * res.timings.get("features", 0.0))
                    rec = res.to_dict()
                    rec["seconds"] = computed[method][-1]
                rec["normalized"] = "" if effective == "none" else effective
                have[q.name] = rec
                fh.write(json.dumps(rec, default=str) + "\n")
                fh.flush()
        results[method] = have
        logging.warning("%s: %d queries, %.0f s", method, len(have), time.perf_counter() - t_method)

    gt = {q.name: q.pose for q in queries}
    conditions = {q.name: q.condition for q in queries}
    sequences = {q.name: q.sequence for q in queries}
    refs = {r.name: r.pose for r in ds.references}
    rows = {}
    for method in methods:
        recs = results[method]
        # a failure (no pose, or one the map does not stand behind) is not an estimate
        poses = {n: Pose.from_qt(r["qvec"], r["tvec"]) for n, r in recs.items() if r["success"] and r["qvec"]}
        metrics = evaluate(poses, gt, conditions)
        evidence = [QueryEvidence(n, conditions[n], recs[n]["retrieved"]) for n in recs]
        diag = diagnose(evidence, poses, gt, refs, DiagnosisConfig())
        ok = {d.name for d in diag.queries if d.category == "localized"}
        rows[method] = {
            "metrics": metrics,
            "ok": ok,
            "classes": Counter(d.category for d in diag.queries),
            "normalized": sum(1 for r in recs.values() if r.get("normalized")),
            "seconds": [float(r["seconds"]) for r in recs.values() if "seconds" in r],
            "matched": [len(r.get("matched", [])) for r in recs.values()],
        }
    conds = sorted(set(conditions.values()))
    seqs = sorted(set(sequences.values()))
    print("\nqueries localized at (0.5 m, 5°)\n")
    head = [f"{c} /{sum(1 for q in queries if q.condition == c)}" for c in conds]
    head += [f"{s} /{sum(1 for q in queries if q.sequence == s)}" for s in seqs]
    print(
        "| method | "
        + " | ".join(head)
        + f" | all /{len(queries)} | normalized | recall (0.25 m, 2° / 0.5 m, 5° / 5 m, 10°) |"
    )
    print("|---|" + "---:|" * (len(head) + 2) + "---|")
    for method in methods:
        r = rows[method]
        cells = [sum(1 for n in r["ok"] if conditions[n] == c) for c in conds]
        cells += [sum(1 for n in r["ok"] if sequences[n] == s) for s in seqs]
        rec = r["metrics"]["recall"]["all"]
        recall = " / ".join(f"{100 * v:.1f}" for v in rec.values())
        print(f"| {method} | " + " | ".join(map(str, cells)) + f" | {len(r['ok'])} | {r['normalized']} | {recall} |")
    print("\nfailure classes (localized / good reference retrieved / retrieval missed / no good reference)\n")
    for method in methods:
        c = rows[method]["classes"]
        secs = rows[method]["seconds"]
        print(
            f"- {method}: "
            + " / ".join(str(c.get(k, 0)) for k in CLASSES)
            + f"; {np.mean(secs):.2f} s/query over {len(secs)} records (auto reuses none / clahe ones), "
            f"{np.mean(rows[method]['matched']):.2f} images matched per query"
        )
    # the step itself, alone: the auto decision (luminance statistics) and the clahe normalization
    sample = [read_image(Path(ds.image_dir) / q.name) for q in queries[:24]]
    for label, fn in (
        ("auto's decision", lambda im: chosen_method(im, auto_conf)),
        ("clahe", lambda im: normalized(im, m.normalize_config("clahe"))),
    ):
        t0 = time.perf_counter()
        for im in sample:
            fn(im)
        print(f"- {label}: {1000 * (time.perf_counter() - t0) / len(sample):.1f} ms per photo ({len(sample)} photos)")
    if len(methods) > 1:
        base = methods[0]
        print(f"\nchanges against {base} (queries won / lost at 0.5 m, 5°)\n")
        for method in methods[1:]:
            won = sorted(rows[method]["ok"] - rows[base]["ok"])
            lost = sorted(rows[base]["ok"] - rows[method]["ok"])
            print(f"- {method}: +{len(won)} {won}; -{len(lost)} {lost}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
