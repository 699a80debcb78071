"""Choose the reference pairs and the progressive early-stop rule offline, from one exhaustive run.

    python benchmarks/replay.py --result RUN/runs/<hash>/result.json --benchmark BENCH
    python benchmarks/replay.py --result ... --benchmark ... --rules 64:0.4,100:0.5,150:0.6 \\
        --map num_pairs=5 --map method=frustum,num_pairs=6,min_overlap=0.3
    python benchmarks/replay.py --result ... --benchmark ... --rules 200:0.5 \\
        --cascade nn --cascade nn:ratio_threshold=0.9 --cascade nn:min_inliers=300

Matching a pair is deterministic, so what a cheaper configuration would compute is a subset of what
an `exhaustive` run (every reference pair and every retrieved image matched with LightGlue) already
stored in its stage folders:

* **the early-stop rule** of progressive localization (`localization.progressive`: retrieved images
  matched in rank order, stop once `inliers >= I` and `inliers / correspondences >= R`) only decides
  how many of the stored query matches are used;
* **other reference pairs** (`--map`: `reference_pairs` keys, e.g. `num_pairs=5` or `method=frustum`)
  only decide which stored reference matches are triangulated; pairs the run did not match are
  matched here with its matcher (their seconds are counted at the run's seconds per pair);
* **another map matcher** (`--map matching.model=guided,matching.options.band=3,...`: keys of the
  `matching` section) re-matches the variant's reference pairs, timed, and triangulates those matches
  (`mapping.` keys change the triangulation); the query side still replays the run's stored matches,
  which is what a run with that map would compute, since the query pairs never use the map's matcher
  when it is the epipolar-guided one (it hands pairs without known poses to its inner matcher).

* **the matching cascade** (`--cascade MODEL[:KEY=VALUE,...]`: `localization.cascade` with the cheap
  matcher's `matching` keys as `cascade_options`, `min_inliers=N` as `cascade_min_inliers`) needs the
  cheap matcher's matches of every query pair: they are computed here, timed, and each rule is replayed
  with the cascade on the run's own map; the run's matcher is then "called" only for the queries whose
  cheap pose failed the rule (its stored matches). The cascade table gives the configured matcher's
  pairs per query with and without the cascade (the calls saved), the cheap matcher's, the measured
  PnP seconds per query and the s/query estimate: PnP as measured + each matcher's pairs at its s/pair
  (the run's own for its matcher, as measured here for the cheap one).

So this script replays them with PnP and triangulation only, no matcher (but the cheap one): for each map (the run's own,
then each `--map`) it triangulates the model and localizes every query with the full top-n and with
each rule, and prints the matching each would need (reference pairs, retrieved images per query),
the recall per condition at the first evaluation threshold and the queries lost or gained against
the run itself at any threshold (a query is lost when it misses a threshold the run met). Choose by matching cost at recall held per condition, then confirm on a second city
(`semloc synth --seed N`) and time the choice with benchmarks/speed.py.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import shutil
import sys
import tempfile
import time
from pathlib import Path


def _stage_output(result: dict, stage: str, name: str) -> Path:
    """An output file of a stage recorded in ``result.json`` (read from the stage's marker)."""
    from semloc.pipeline.stages import MARKER

    try:
        folder = Path(result["stages"][stage]["dir"])
    except KeyError as exc:
        raise SystemExit(f"result.json: no stage {stage!r} (is this a run_pipeline result?)") from exc
    info = json.loads((folder / MARKER).read_text())
    return folder / info["outputs"][name]


def _parse_rules(text: str) -> list[tuple[int, float]]:
    rules = []
    for item in filter(None, text.split(",")):
        try:
            inliers, ratio = item.split(":")
            rules.append((int(inliers), float(ratio)))
        except ValueError as exc:
            raise SystemExit(f"--rules: {item!r} is not INLIERS:RATIO (e.g. 100:0.5)") from exc
    return rules


def _parse_map(text: str) -> dict[str, dict[str, str]]:
    """``--map`` text → ``{"reference_pairs": {...}, "matching": {...}, "mapping": {...}}`` (keys
    without a ``matching.`` / ``mapping.`` prefix are reference_pairs keys)."""
    out: dict[str, dict[str, str]] = {"reference_pairs": {}, "matching": {}, "mapping": {}}
    for item in filter(None, text.split(",")):
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--map: {item!r} is not KEY=VALUE (a reference_pairs, matching. or mapping. key)")
        section, dot, rest = key.strip().partition(".")
        if dot and section in ("matching", "mapping"):
            out[section][rest] = value.strip()
        else:
            out["reference_pairs"][key.strip()] = value.strip()
    return out


def _parse_cascade(text: str) -> tuple[str, dict[str, str], int]:
    """``MODEL[:KEY=VALUE,...]`` → (model, cheap matcher keys, cascade_min_inliers)."""
    model, _, rest = text.partition(":")
    options: dict[str, str] = {}
    min_inliers = 0
    for item in filter(None, rest.split(",")):
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--cascade: {item!r} is not KEY=VALUE (a matching key, or min_inliers)")
        if key.strip() == "min_inliers":
            min_inliers = int(value)
        else:
            options[key.strip()] = value.strip()
    if not model:
        raise SystemExit(f"--cascade: {text!r} names no matcher (e.g. nn or nn:ratio_threshold=0.9)")
    return model, options, min_inliers


def _cheap_matches(spec: str, ctx: dict, out: Path) -> tuple[Path, float, dict, int]:
    """The cheap matcher's matches of every query pair of the run (timed): (file, s/pair, its
    cascade_options as typed, cascade_min_inliers)."""
    from semloc.config import replace
    from semloc.matching.base import MatcherConfig
    from semloc.matching.match import match

    model, options, min_inliers = _parse_cascade(spec)
    mconf = replace(MatcherConfig(model=model), [f"{k}={v}" for k, v in options.items()])
    typed = {k: getattr(mconf, k) for k in options}
    t0 = time.perf_counter()
    match(ctx["qpairs"], ctx["features"], mconf, out, features_ref=ctx["features"])
    return out, (time.perf_counter() - t0) / max(ctx["n_q_pairs"], 1), typed, min_inliers


def _replay_cascades(ctx: dict, tmp: Path) -> list[dict]:
    """Each ``--cascade`` with each rule, on the run's map: the configured matcher's pairs with and
    without it, the cheap matcher's, recall, s/query (see the module docstring)."""
    rows = []
    lg_s = ctx["q_seconds"] / max(ctx["n_q_pairs"], 1)
    cheap_files = {spec: _cheap_matches(spec, ctx, tmp / f"cheap-{i}.h5") for i, spec in enumerate(ctx["cascades"])}
    for rule in ctx["rules"]:
        base_metrics, base_log = ctx["replay_log"](rule, None)
        for spec in [None, *ctx["cascades"]]:
            cheap_s, accepted, saved = 0.0, 0, 0
            metrics, log = base_metrics, base_log
            if spec is not None:
                path, cheap_s, options, min_inl = cheap_files[spec]
                metrics, log = ctx["replay_log"](rule, (spec.partition(":")[0], options, min_inl, path))
                accepted = sum(1 for r in log.values() if r.cascade == "accepted")
                # an escalated query matches what it matched without the cascade
                saved = sum(len(base_log[q].matched) for q, r in log.items() if r.cascade == "accepted")
            full = sum(len(r.matched) for r in log.values() if r.cascade != "accepted")
            cheap = sum(len(r.cascade_matched) for r in log.values())
            pnp = sum(r.time_s for r in log.values())
            n = max(len(log), 1)
            rows.append(
                {
                    "rule": list(rule),
                    "cascade": spec or "",
                    "accepted": accepted,
                    "matcher_pairs_per_query": round(full / n, 3),
                    "matcher_pairs_saved": saved,
                    "cheap_pairs_per_query": round(cheap / n, 3),
                    "pnp_s_per_query": round(pnp / n, 4),
                    "cheap_s_per_pair": round(cheap_s, 5),
                    "matcher_s_per_pair": round(lg_s, 4),
                    "s_per_query": round((pnp + full * lg_s + cheap * cheap_s) / n, 3),
                    "recall": {c: metrics["recall"][c] for c in ctx["conditions"]},
                    "lost": sorted(q for q in ctx["gt"] if ctx["worse"](ctx["run_metrics"], metrics, q)),
                    "gained": sorted(q for q in ctx["gt"] if ctx["worse"](metrics, ctx["run_metrics"], q)),
                    # against the same rule without the cascade (what turning it on changes)
                    "lost_vs_rule": sorted(q for q in ctx["gt"] if ctx["worse"](base_metrics, metrics, q)),
                    "gained_vs_rule": sorted(q for q in ctx["gt"] if ctx["worse"](metrics, base_metrics, q)),
                    "accepted_queries": sorted(q for q, r in log.items() if r.cascade == "accepted"),
                }
            )
    return rows


def _print_cascades(rows: list[dict], label: str, conditions: list[str]) -> None:
    print()
    print(
        f"### The matching cascade on the run's map (recall at {label}; s/query = PnP as measured + "
        "the run's matcher pairs at its s/pair + the cheap pairs at theirs)"
    )
    print()
    head = ["rule", "cascade", "accepted", "matcher pairs/query", "saved", "cheap pairs/query", "PnP s/query"]
    head += ["s/query", *conditions, "lost", "gained", "lost vs rule", "gained vs rule"]
    print("| " + " | ".join(head) + " |")
    print("|" + "|".join(["---"] * 2 + ["---:"] * (len(head) - 2)) + "|")
    for r in rows:
        cells = [f"{100 * r['recall'][c][label]:.1f}" for c in conditions]
        print(
            f"| {r['rule'][0]}:{r['rule'][1]:g} | {r['cascade'] or '—'} | {r['accepted']} | "
            f"{r['matcher_pairs_per_query']:.2f} | {r['matcher_pairs_saved']} | {r['cheap_pairs_per_query']:.2f} | "
            f"{r['pnp_s_per_query']:.3f} | {r['s_per_query']:.3f} | " + " | ".join(cells) + f" | {len(r['lost'])} | "
            f"{len(r['gained'])} | {len(r['lost_vs_rule'])} | {len(r['gained_vs_rule'])} |"
        )
    if rows:
        speeds = {x["cascade"]: x["cheap_s_per_pair"] for x in rows if x["cascade"]}
        print()
        print(
            f"(the run's matcher: {rows[0]['matcher_s_per_pair']:.3f} s/pair; cheap matchers as measured here: ", end=""
        )
        print(", ".join(f"{name} {sec:.4f} s/pair" for name, sec in speeds.items()) + ")")
        for r in rows:
            if r["lost_vs_rule"] or r["gained_vs_rule"]:
                rule = f"{r['rule'][0]}:{r['rule'][1]:g}"
                lost, gained = ", ".join(r["lost_vs_rule"]) or "—", ", ".join(r["gained_vs_rule"]) or "—"
                print(f"- {rule} + {r['cascade']} against {rule} alone: lost {lost}; gained {gained}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--result", type=Path, required=True, help="runs/<hash>/result.json of an exhaustive run")
    parser.add_argument("--benchmark", type=Path, required=True, help="the rendered benchmark it ran on")
    parser.add_argument(
        "--rules", default="64:0.4,100:0.5,150:0.5,150:0.6,200:0.6", help="early-stop rules INLIERS:RATIO"
    )
    parser.add_argument(
        "--map",
        dest="maps",
        action="append",
        default=[],
        metavar="KEY=VALUE[,KEY=VALUE]",
        help="a map variant (repeatable): reference_pairs keys (triangulated from the run's stored matches, "
        "pairs it did not match are matched with its matcher); keys starting with matching. re-match the variant's reference pairs with that "
        "matcher (e.g. matching.model=guided); keys starting with mapping. change the triangulation",
    )
    parser.add_argument(
        "--cascade",
        dest="cascades",
        action="append",
        default=[],
        metavar="MODEL[:KEY=VALUE,...]",
        help="a cheap matcher for localization.cascade (repeatable), e.g. nn or nn:ratio_threshold=0.9; "
        "min_inliers=N sets cascade_min_inliers; replayed with each rule on the run's map",
    )
    parser.add_argument("--min-correspondences", type=int, default=24, help="progressive_min_correspondences")
    parser.add_argument("--json", type=Path, help="also write the numbers here")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)

    from semloc.runtime.threads import apply_thread_policy

    apply_thread_policy(None)

    from semloc.config import load_config, replace
    from semloc.datasets.synth import load_synth_dataset
    from semloc.evaluation.evaluate import evaluate
    from semloc.evaluation.thresholds import parse_thresholds
    from semloc.io.pairs import read_pairs
    from semloc.matching.guided import pose_geometry
    from semloc.matching.match import match
    from semloc.pairs.config import PairsConfig
    from semloc.pairs.generate import make_pairs
    from semloc.pipeline.config import PipelineConfig
    from semloc.pipeline.localize import localize, read_log
    from semloc.reconstruction.sfm import build_model

    result = json.loads(args.result.read_text())
    conf = load_config(PipelineConfig, args.result.parent / "config.yaml")
    if conf.localization.progressive:
        raise SystemExit(f"{args.result}: this run localized progressively; a replay needs one that matched all")
    dataset = load_synth_dataset(args.benchmark)
    features = _stage_output(result, "features", "features")
    qpairs = _stage_output(result, "query_pairs", "pairs")
    qmatches = _stage_output(result, "query_matches", "matches")
    rpairs = _stage_output(result, "reference_pairs", "pairs")
    rmatches = _stage_output(result, "reference_matches", "matches")
    run_model = _stage_output(result, "mapping", "model")
    stored = {frozenset(p) for p in read_pairs(rpairs)}
    ref_seconds = float(result["stages"]["reference_matches"]["seconds"])
    q_seconds = float(result["stages"]["query_matches"]["seconds"])
    gt = {q.name: q.pose for q in dataset.queries}
    conds = {q.name: q.condition for q in dataset.queries}
    rules = _parse_rules(args.rules)

    thresholds = parse_thresholds(conf.evaluation.thresholds)

    def correct(metrics, name: str) -> tuple[bool, ...]:
        """Whether ``name`` is within each evaluation threshold."""
        row = next(r for r in metrics["queries"] if r["name"] == name)
        t = float("inf") if row["t_err"] is None else row["t_err"]
        r = float("inf") if row["r_err"] is None else row["r_err"]
        return tuple(th.passes(t, r) for th in thresholds)

    def worse(a, b, name: str) -> bool:  # b misses a threshold that a meets
        return any(x and not y for x, y in zip(correct(a, name), correct(b, name), strict=True))

    def replay(model: Path, tmp: Path, rule: tuple[int, float] | None, cascade=None):
        lconf = conf.localization
        if rule is not None:
            lconf = dataclasses.replace(
                lconf,
                progressive=True,
                early_stop_inliers=rule[0],
                early_stop_inlier_ratio=rule[1],
                progressive_min_correspondences=args.min_correspondences,
            )
        cheap_file = None
        if cascade is not None:  # (model, options, min_inliers, the cheap matches file)
            lconf = dataclasses.replace(
                lconf, cascade=cascade[0], cascade_options=cascade[1], cascade_min_inliers=cascade[2]
            )
            cheap_file = cascade[3]
        out = tmp / ("full" if rule is None else f"{rule[0]}-{rule[1]}")
        if cheap_file is not None:
            out = out.with_name(out.name + "-" + cheap_file.stem)
        localize(dataset.queries, model, features, qmatches, qpairs, lconf, out, seed=conf.seed, cascade=cheap_file)
        log = read_log(out / "log.jsonl")
        return evaluate({k: v.pose for k, v in log.items()}, gt, conds, conf.evaluation), log

    run_log = read_log(_stage_output(result, "localization", "log"))
    run_metrics = evaluate({k: v.pose for k, v in run_log.items()}, gt, conds, conf.evaluation)
    label = run_metrics["threshold_labels"][0]
    conditions = [c for c in run_metrics["recall"] if c != "all"] + ["all"]
    n_q_pairs = sum(len(r.retrieved) for r in run_log.values())
    rows: list[dict] = []
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp_root:
        variants: list[tuple[str, Path, int, int, float]] = [
            ("the run's", run_model, len(stored), int(result["model"]["num_points3D"]), ref_seconds)
        ]
        for i, text in enumerate(args.maps):
            keys = _parse_map(text)
            pconf = load_config(
                PairsConfig,
                dataclasses.asdict(conf.reference_pairs),
                [f"{k}={v}" for k, v in keys["reference_pairs"].items()],
            )
            mapping_conf = replace(conf.mapping, [f"{k}={v}" for k, v in keys["mapping"].items()])
            tmp = Path(tmp_root) / f"map{i}"
            pairs_file = make_pairs(dataset.references, pconf, tmp / "pairs-ref.txt")
            pairs = {frozenset(p) for p in read_pairs(pairs_file)}
            variant_matches, seconds = rmatches, ref_seconds * len(pairs) / max(len(stored), 1)
            if keys["matching"] or pairs - stored:
                # another matcher: this variant's own reference matches, timed; the run's matcher: the
                # pairs it did not match, added to a copy of its matches
                variant_matches = tmp / "matches-ref.h5"
                mconf = conf.matching
                if keys["matching"]:
                    mconf = replace(conf.matching, [f"{k}={v}" for k, v in keys["matching"].items()])
                else:
                    shutil.copyfile(rmatches, variant_matches)
                    logging.getLogger("replay").warning(
                        "--map %s: matching the %d of %d pairs the run did not match",
                        text,
                        len(pairs - stored),
                        len(pairs),
                    )
                t0 = time.perf_counter()
                match(
                    pairs_file,
                    features,
                    mconf,
                    variant_matches,
                    features_ref=features,
                    geometry=pose_geometry(dataset.references),
                )
                if keys["matching"]:
                    seconds = time.perf_counter() - t0
            model = build_model(
                dataset.references,
                dataset.image_dir,
                features,
                variant_matches,
                pairs_file,
                mapping_conf,
                tmp / "mapping",
                seed=mapping_conf.seed,
            )
            stats = json.loads((tmp / "mapping" / "stats.json").read_text())
            variants.append((text, model, len(pairs), int(stats["num_points3D"]), seconds))
        for v_idx, (name, model, n_pairs, n_points, map_seconds) in enumerate(variants):
            for rule in [None, *rules]:
                metrics, log = replay(model, Path(tmp_root) / f"loc{v_idx}", rule)
                pairs_used = sum(len(r.matched) if rule is not None else len(r.retrieved) for r in log.values())
                matched = pairs_used / max(len(log), 1)
                early = sum(1 for r in log.values() if r.stop == "early")
                lost = sorted(q for q in gt if worse(run_metrics, metrics, q))
                gained = sorted(q for q in gt if worse(metrics, run_metrics, q))
                rows.append(
                    {
                        "map": name,
                        "reference_pairs": n_pairs,
                        "model_points": n_points,
                        "rule": list(rule) if rule else None,
                        "matched_per_query": round(matched, 3),
                        "early_stops": early,
                        "recall": {c: metrics["recall"][c] for c in conditions},
                        "lost": lost,
                        "gained": gained,
                        # matching seconds this choice needs: the reference side as measured here
                        # (re-matched variants) or at the run's own seconds per pair, the query side at
                        # the run's own seconds per pair
                        "reference_matching_s": round(map_seconds, 1),
                        "matching_s": round(map_seconds + q_seconds * matched * len(gt) / max(n_q_pairs, 1), 1),
                    }
                )
        cascade_rows: list[dict] = []
        if args.cascades:
            tmp_c = Path(tmp_root) / "cascade"
            tmp_c.mkdir()
            ctx = {
                "qpairs": qpairs,
                "features": features,
                "n_q_pairs": n_q_pairs,
                "q_seconds": q_seconds,
                "rules": rules,
                "cascades": args.cascades,
                "conditions": conditions,
                "gt": gt,
                "run_metrics": run_metrics,
                "worse": worse,
                "replay_log": lambda rule, cascade: replay(run_model, tmp_c, rule, cascade),
            }
            cascade_rows = _replay_cascades(ctx, tmp_c)
    print(
        f"## Replay of {args.result.parent.name} on {dataset.name}: {len(gt)} queries, recall at {label} "
        f"(lost / gained: at any of {', '.join(t.label for t in thresholds)}); "
        f"matching seconds: re-matched maps as measured, the rest at the run's own s/pair "
        f"({ref_seconds:.0f} s for {len(stored)} reference pairs, "
        f"{q_seconds:.0f} s for {n_q_pairs} query pairs); replay took {time.perf_counter() - t_start:.0f} s"
    )
    print()
    head = [
        "map",
        "ref pairs",
        "points",
        "rule (inl:ratio)",
        "matched/query",
        "matching s",
        *conditions,
        "lost",
        "gained",
    ]
    print("| " + " | ".join(head) + " |")
    print("|" + "|".join(["---"] * 4 + ["---:"] * (len(head) - 4)) + "|")
    for r in rows:
        rule = "full top-n" if r["rule"] is None else f"{r['rule'][0]}:{r['rule'][1]:g}"
        cells = [f"{100 * r['recall'][c][label]:.1f}" for c in conditions]
        print(
            f"| {r['map']} | {r['reference_pairs']} | {r['model_points']} | {rule} | {r['matched_per_query']:.2f} | "
            f"{r['matching_s']:.0f} | " + " | ".join(cells) + f" | {len(r['lost'])} | {len(r['gained'])} |"
        )
    print()
    for r in rows:
        if r["lost"] or r["gained"]:
            rule = "full top-n" if r["rule"] is None else f"{r['rule'][0]}:{r['rule'][1]:g}"
            print(f"- {r['map']} / {rule}: lost {', '.join(r['lost']) or '—'}; gained {', '.join(r['gained']) or '—'}")
    if cascade_rows:
        _print_cascades(cascade_rows, label, conditions)
    if args.json:
        args.json.write_text(json.dumps({"label": label, "rows": rows, "cascade": cascade_rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
