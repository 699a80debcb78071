"""Feature fusion on a rendered city: two feature families' correspondences in one PnP, per condition and class.

Builds two maps from the benchmark's references with the same known poses (``semloc map build
--poses --cameras``): the preset's (``synth-small``: ALIKED + LightGlue) and one with a second
family (``--second``, default SIFT + mutual nearest neighbours with the ratio test), cached in
OUTPUT/map-<family>. Every query is then extracted once per family and matched once per family to
the lead map's retrieved images (the second family uses the same retrieval, so the difference is
the features alone), and localized three ways from those same matches: the lead family alone (what
``Map.localize`` gives on the lead map), the second alone, and both fused in one PnP-RANSAC
(``semloc.FusedMap``). Prints the queries localized at (0.5 m, 5°) per condition and sequence, the
recall, the hard queries (night, fog, winter, and every walk: the map was driven), the failure classes
of ``semloc diagnose``, the inliers per family and the cost per query:

    semloc synth --preset small --seed 1 --output small1
    python benchmarks/fusion.py --benchmark small1 --output outputs/fusion-small1

``--lead-set KEY=VALUE`` changes the lead map (e.g. its retrieval: a checkpoint of ``semloc train
netvlad``), ``--cache-from`` reuses an earlier OUTPUT's map stages (only what the change touches is
recomputed):

    python benchmarks/fusion.py --benchmark small1 --output outputs/fusion-small1-trained \
        --cache-from outputs/fusion-small1 --lead-set retrieval.method=checkpoint \
        --lead-set retrieval.checkpoint=netvlad.pth

``--second none`` localizes with the lead map alone (one variant; e.g. a reference-pairs change
judged against an earlier OUTPUT's lead records with ``records_diff.py``).

Records go to OUTPUT/<variant>.jsonl and are resumed from there (a query is done when every
variant has its record); the lead family's keypoints, retrieval and matches of each query are kept in
OUTPUT/lead/queries, so a second run with ``--second disk`` into the same OUTPUT reuses them (and the
lead's times measured the first time). Each query's RANSAC is seeded by its name, as in ``Map.localize``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import time
from collections import Counter
from pathlib import Path

import numpy as np

from normalize import CLASSES, build_map, read_records
from semloc.datasets import load_dataset
from semloc.evaluation.diagnose import DiagnosisConfig, QueryEvidence, diagnose
from semloc.evaluation.evaluate import evaluate
from semloc.features.base import build_extractor
from semloc.geometry import Pose
from semloc.io.features import as_stored
from semloc.io.images import read_image
from semloc.localization import localize_query
from semloc.localization.fusion import Family, StackedModel, family_inliers, localize_fused
from semloc.map import Map
from semloc.map.api import query_key
from semloc.runtime.threads import apply_thread_policy

#: the issue's hard conditions: these, and every walk (the map was driven)
HARD = ("night", "fog", "winter")


def is_hard(rec) -> bool:
    """One of the issue's hard queries (a dataset record: ``condition``, ``sequence``)."""
    return rec.condition in HARD or rec.sequence.endswith("_walk")


SECOND = {
    "sift": ["features.preset=sift", "matching.preset=nn-ratio"],
    "disk": ["features.preset=disk", "features.max_keypoints=1024", "matching.preset=lightglue-disk"],
}


def record(name: str, located, seconds: float, inliers: dict[str, int] | None = None) -> dict:
    res = located.result
    return {
        "name": name,
        "success": not res.fallback,
        "qvec": res.qvec,
        "tvec": res.tvec,
        "num_inliers": res.num_inliers,
        "num_correspondences": res.num_correspondences,
        "confidence": res.confidence,
        "retrieved": res.retrieved,
        "matched": res.matched,
        "reason": res.reason,
        "fused": inliers or {},
        "seconds": seconds,
    }


def lead_query(lead: Map, image: np.ndarray, key: str, cache: Path):
    """The lead family's keypoints, retrieval and matches of a query, and their times (extraction,
    matching); kept in ``cache`` (one .npz per query) so that a run with another second family does
    not extract and match the lead family again (the lead map is the same: OUTPUT/lead)."""
    path = cache / (key.replace("/", "__") + ".npz")
    if path.exists():
        z = np.load(path, allow_pickle=False)
        retrieved = [str(r) for r in z["retrieved"]]
        return z["keypoints"], retrieved, {r: z[f"m{i}"] for i, r in enumerate(retrieved)}, *z["times"].tolist()
    t0 = time.perf_counter()
    feats = as_stored(lead.extractor(image), lead.conf.features.as_half)
    t_feat = time.perf_counter() - t0
    retrieved = lead.retrieve(feats)
    t0 = time.perf_counter()
    matches = {r: lead.match(feats, r) for r in retrieved}
    t_match = time.perf_counter() - t0
    cache.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(
        tmp,
        keypoints=np.asarray(feats.keypoints),
        retrieved=np.array(retrieved),
        times=np.array([t_feat, t_match]),
        **{f"m{i}": matches[r] for i, r in enumerate(retrieved)},
    )
    tmp.replace(path)
    return np.asarray(feats.keypoints), retrieved, matches, t_feat, t_match


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--benchmark", type=Path, required=True, help="rendered benchmark folder (semloc synth)")
    ap.add_argument("--output", type=Path, required=True)
    ap.add_argument("--preset", default="synth-small", help="both maps' preset (synth-small: `exhaustive`)")
    ap.add_argument(
        "--second",
        default="sift",
        help=f"the second feature family: {', '.join(sorted(SECOND))} (a map of its own), or aliked@SIZE: the lead "
        "family on the query resized to SIZE px (longest side, up or down) matched to the lead map (multi-scale), "
        "or none: the lead map alone (e.g. to judge a --lead-set change)",
    )
    ap.add_argument(
        "--lead-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override of the lead map's config (repeatable), e.g. retrieval.method=checkpoint: the second "
        "family follows the lead's retrieval",
    )
    ap.add_argument(
        "--cache-from",
        type=Path,
        help="an earlier OUTPUT whose maps' stage caches to reuse (features, reference matches, model)",
    )
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--limit", type=int, default=0, help="only the first N queries (a quick look)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    apply_thread_policy(args.threads)
    ds = load_dataset(args.benchmark)
    out = args.output
    out.mkdir(parents=True, exist_ok=True)

    def cache(family: str) -> Path | None:
        return args.cache_from / family / "cache" if args.cache_from else None

    lead_sets = [a for kv in args.lead_set for a in ("--set", kv)]
    lead = Map.load(build_map(ds, args.benchmark, out / "lead", args.preset, lead_sets, cache("lead")))
    names = [lead.conf.features.model, args.second]
    second: Map | None = None
    if args.second == "none":
        extract_second = None
    elif args.second.startswith(f"{lead.conf.features.model}@"):  # multi-scale: the lead map, another query size
        size = int(args.second.split("@", 1)[1])
        second = lead
        extract_second = build_extractor(dataclasses.replace(lead.conf.features, resize_max=size, resize_force=True))
    elif args.second in SECOND:
        second_sets = [a for kv in SECOND[args.second] for a in ("--set", kv)]
        second = Map.load(
            build_map(ds, args.benchmark, out / args.second, args.preset, second_sets, cache(args.second))
        )
        extract_second = second.extractor
    else:
        raise SystemExit(
            f"--second {args.second}: not one of {', '.join(SECOND)}, none or {lead.conf.features.model}@SIZE"
        )
    stack = StackedModel([lead.model, second.model]) if second is not None else None
    conf = lead.loc_conf
    if conf.progressive or conf.cascade:
        raise SystemExit(
            f"{args.preset}: this benchmark matches every retrieved image (progressive: false, no cascade)"
        )
    variants = [names[0], names[1], "+".join(names)] if second is not None else [names[0]]
    have = {v: read_records(out / f"{v}.jsonl") for v in variants}
    queries = sorted(ds.queries, key=lambda q: q.name)
    if args.limit:
        queries = queries[: args.limit]
    handles = {v: (out / f"{v}.jsonl").open("a") for v in variants}
    t_all = time.perf_counter()
    for q in queries:
        if all(q.name in have[v] for v in variants):
            continue
        image = read_image(Path(ds.image_dir) / q.name)
        key = query_key(q.name)
        fa, retrieved, ma, t_fa, t_ma = lead_query(lead, image, key, out / "lead" / "queries")
        common = {"name": key, "seed": lead.conf.seed}
        t0 = time.perf_counter()
        la = localize_query(fa, q.camera, ma, lead.model, conf, **common)
        rec_a = record(q.name, la, t_fa + t_ma + time.perf_counter() - t0)
        recs = [rec_a]
        if second is not None and extract_second is not None and stack is not None:
            lead_side = (fa, ma, t_fa, t_ma)
            recs += second_records(q, image, retrieved, lead_side, names, (lead, second), extract_second, stack)
        for v, rec in zip(variants, recs, strict=True):
            if q.name in have[v]:  # the lead's record of an earlier run with another second family
                continue
            have[v][q.name] = rec
            handles[v].write(json.dumps(rec) + "\n")
            handles[v].flush()
    for fh in handles.values():
        fh.close()
    logging.warning("%d queries, %.0f s", len(queries), time.perf_counter() - t_all)
    return report(args, ds, queries, names, variants, have)


def second_records(q, image, retrieved, lead_side, names, maps: tuple[Map, Map], extract_second, stack) -> list[dict]:
    """The second family alone and both fused, for one query (the lead's keypoints, matches and times given)."""
    fa, ma, t_fa, t_ma = lead_side
    lead, second = maps
    conf = lead.loc_conf
    key = query_key(q.name)
    t0 = time.perf_counter()
    fb = as_stored(extract_second(image), second.conf.features.as_half)
    t_fb = time.perf_counter() - t0
    t0 = time.perf_counter()
    mb = {r: second.match(fb, r) for r in retrieved}
    t_mb = time.perf_counter() - t0
    common = {"name": key, "seed": lead.conf.seed}
    t0 = time.perf_counter()
    lb = localize_query(fb, q.camera, mb, second.model, conf, retrieved=retrieved, **common)
    rec_b = record(q.name, lb, t_fb + t_mb + time.perf_counter() - t0)
    families = [Family(names[0], fa, ma, lead.model), Family(names[1], fb, mb, second.model)]
    t0 = time.perf_counter()
    lf = localize_fused(families, q.camera, conf, retrieved=retrieved, model=stack, **common)
    rec_f = record(q.name, lf, t_fa + t_fb + t_ma + t_mb + time.perf_counter() - t0, family_inliers(lf, families))
    return [rec_b, rec_f]


def report(args, ds, queries, names: list[str], variants: list[str], have: dict[str, dict]) -> int:
    """The tables: localized per condition and sequence, failure classes and cost, won / lost."""
    names_q = {q.name for q in queries}
    gt = {q.name: q.pose for q in queries}
    conditions = {q.name: q.condition for q in queries}
    sequences = {q.name: q.sequence for q in queries}
    refs = {r.name: r.pose for r in ds.references}
    rows = {}
    for v in variants:
        recs = {n: r for n, r in have[v].items() if n in names_q}
        poses = {n: Pose.from_qt(r["qvec"], r["tvec"]) for n, r in recs.items() if r["success"] and r["qvec"]}
        diag = diagnose(
            [QueryEvidence(n, conditions[n], recs[n]["retrieved"]) for n in recs], poses, gt, refs, DiagnosisConfig()
        )
        rows[v] = {
            "metrics": evaluate(poses, gt, conditions),
            "ok": {d.name for d in diag.queries if d.category == "localized"},
            "classes": Counter(d.category for d in diag.queries),
            "seconds": [float(r["seconds"]) for r in recs.values()],
            "inliers": [int(r["num_inliers"]) for r in recs.values() if r["success"]],
            "fused": [r["fused"] for r in recs.values() if r["fused"]],
        }
    conds = sorted(set(conditions.values()))
    seqs = sorted(set(sequences.values()))
    print(f"\n{args.benchmark}: queries localized at (0.5 m, 5°), {len(queries)} queries\n")
    head = [f"{c} /{sum(1 for q in queries if q.condition == c)}" for c in conds]
    head += [f"{s} /{sum(1 for q in queries if q.sequence == s)}" for s in seqs]
    hard = {q.name for q in queries if is_hard(q)}
    head.append(f"hard /{len(hard)}")
    print("| features | " + " | ".join(head) + f" | all /{len(queries)} | recall (0.25 m, 2° / 0.5 m, 5° / 5 m, 10°) |")
    print("|---|" + "---:|" * (len(head) + 1) + "---|")
    for v in variants:
        r = rows[v]
        cells = [sum(1 for n in r["ok"] if conditions[n] == c) for c in conds]
        cells += [sum(1 for n in r["ok"] if sequences[n] == s) for s in seqs]
        cells.append(len(r["ok"] & hard))
        recall = " / ".join(f"{100 * x:.1f}" for x in r["metrics"]["recall"]["all"].values())
        print(f"| {v} | " + " | ".join(map(str, cells)) + f" | {len(r['ok'])} | {recall} |")
    print("\nfailure classes (localized / good reference retrieved / retrieval missed / no good reference), cost\n")
    for v in variants:
        r = rows[v]
        c = r["classes"]
        print(
            f"- {v}: "
            + " / ".join(str(c.get(k, 0)) for k in CLASSES)
            + f"; {np.mean(r['seconds']):.2f} s/query (extraction + matching + PnP), median inliers "
            f"{np.median(r['inliers']) if r['inliers'] else 0:.0f}"
        )
    fused = rows[variants[2]]["fused"] if len(variants) > 2 else []
    if fused:
        share = np.array([f[names[1]] / max(sum(f.values()), 1) for f in fused])
        print(
            f"- fused: inliers from {names[1]}: median {100 * np.median(share):.0f} % of the pose's inliers "
            f"({len(fused)} poses)"
        )
    print(f"\nchanges against {variants[0]} (queries won / lost at 0.5 m, 5°)\n")
    for v in variants[1:]:
        won = sorted(rows[v]["ok"] - rows[variants[0]]["ok"])
        lost = sorted(rows[variants[0]]["ok"] - rows[v]["ok"])
        print(f"- {v}: +{len(won)} {won}; -{len(lost)} {lost}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
