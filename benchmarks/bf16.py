"""bf16 against float32 on the rendered benchmark: time per image and per pair, match agreement, recall.

    python benchmarks/bf16.py --benchmark data/tiny                   # 6 images, 8 pairs
    python benchmarks/bf16.py --benchmark data/tiny --run RUN_DIR      # + recall: localize with each precision

ALIKED (the synth-tiny/small settings: 1024 keypoints) extracts the first --images reference
images in float32 and in bf16; LightGlue (point pruning and adaptive depth on, the defaults)
matches consecutive pairs of the float32 features in both precisions. Agreement is the share of
identical matches: pairs (i, j) matched by both precisions over those matched by either. With
--run (a pipeline output folder of that benchmark: features, model and query pairs are read from
it) every query is localized with LightGlue in each precision, and the recall table is printed.
CPU flags and the resolved `auto` precision are printed first: on a CPU without AMX-BF16 or
AVX512-BF16 bf16 is emulated, and slower.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _agreement(a: np.ndarray, b: np.ndarray) -> float:
    either = (a >= 0) | (b >= 0)
    both = (a >= 0) & (a == b)
    return float(both.sum() / max(either.sum(), 1))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--benchmark", type=Path, required=True, help="a rendered benchmark folder")
    parser.add_argument("--preset", default="synth-tiny", help="pipeline preset for the feature/matcher settings")
    parser.add_argument("--images", type=int, default=6)
    parser.add_argument("--pairs", type=int, default=8)
    parser.add_argument("--run", type=Path, help="pipeline output folder: also localize with each precision")
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)

    from semloc.runtime.threads import apply_thread_policy

    policy = apply_thread_policy(args.threads)

    import dataclasses

    from semloc.datasets.synth import load_synth_dataset
    from semloc.features.base import build_extractor
    from semloc.io.images import read_image
    from semloc.matching.base import build_matcher
    from semloc.pipeline.presets import pipeline_preset
    from semloc.runtime.precision import BF16_CPU_FLAGS, cpu_flags, resolve_precision

    dataset = load_synth_dataset(args.benchmark)
    conf = pipeline_preset(args.preset)
    names = [r.name for r in dataset.references[: args.images]]
    images = [read_image(Path(dataset.image_dir) / n, grayscale=False) for n in names]
    flags = [f for f in BF16_CPU_FLAGS if f in cpu_flags()]
    load0 = os.getloadavg()[0]
    print(f"## bf16 vs float32: {dataset.name}, {len(names)} images, {args.pairs} pairs, threads {policy.threads}")
    print(
        f"CPU bf16 flags: {', '.join(flags) or 'none (bf16 is emulated)'}; auto resolves to "
        f"{resolve_precision('auto', 'cpu')}; {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
        f"load average {load0:.1f}"
    )
    feats, ext_time = {}, {}
    for prec in ("float32", "bfloat16"):
        ex = build_extractor(dataclasses.replace(conf.features, precision=prec))
        ex(images[0])  # warm-up
        t0 = time.perf_counter()
        feats[prec] = [ex(im) for im in images]
        ext_time[prec] = (time.perf_counter() - t0) / len(images)
    kp_agree = []
    for a, b in zip(feats["float32"], feats["bfloat16"], strict=True):
        d = np.linalg.norm(a.keypoints[:, None] - b.keypoints[None], axis=2).min(1)
        kp_agree.append(float(np.mean(d < 0.5)))
    base = feats["float32"]
    pairs = [(i, i + 1) for i in range(len(base) - 1)][: args.pairs]
    while len(pairs) < args.pairs and len(base) > 2:
        pairs.append((len(pairs) % len(base), (len(pairs) + 2) % len(base)))
    out, match_time = {}, {}
    for prec in ("float32", "bfloat16"):
        m = build_matcher(dataclasses.replace(conf.matching, precision=prec))
        m.check(build_extractor(conf.features).info())
        m(base[0], base[1])  # warm-up
        t0 = time.perf_counter()
        out[prec] = [m(base[i], base[j])[0] for i, j in pairs]
        match_time[prec] = (time.perf_counter() - t0) / len(pairs)
    agree = [_agreement(a, b) for a, b in zip(out["float32"], out["bfloat16"], strict=True)]
    counts = {p: float(np.mean([(x >= 0).sum() for x in out[p]])) for p in out}
    print()
    print("| | float32 | bfloat16 | bf16 / float32 |")
    print("|---|---:|---:|---:|")
    print(
        f"| ALIKED s/image | {ext_time['float32']:.3f} | {ext_time['bfloat16']:.3f} | "
        f"{ext_time['bfloat16'] / ext_time['float32']:.2f} |"
    )
    print(
        f"| LightGlue s/pair | {match_time['float32']:.3f} | {match_time['bfloat16']:.3f} | "
        f"{match_time['bfloat16'] / match_time['float32']:.2f} |"
    )
    print(f"| matches/pair | {counts['float32']:.0f} | {counts['bfloat16']:.0f} | |")
    print(f"| identical matches (share of either's) | | {100 * np.mean(agree):.1f} % | |")
    print(f"| keypoints within 0.5 px of a float32 keypoint | | {100 * np.mean(kp_agree):.1f} % | |")
    if args.run:
        print()
        print(recall_table(args.run, dataset, conf))
    return 0


def stage_output(run: Path, stage: str, name: str) -> Path:
    """Output ``name`` of ``stage`` in a pipeline output folder, as the stage recorded it: the stage
    folder of the latest run (``result.json``), its ``stage.json`` outputs (file names vary with the
    config, e.g. ``pairs-query-vlad5.txt``). Without ``result.json``: the only finished folder."""
    from semloc.errors import SemlocError
    from semloc.pipeline.stages import MARKER

    result = run / "result.json"
    if result.exists():
        stages = json.loads(result.read_text())["stages"]
        if stage not in stages:
            raise SemlocError(f"{result}: the run has no {stage} stage")
        dirs = [run / stage / Path(stages[stage]["dir"]).name]  # <stage>/<hash>, wherever the run was made
    else:
        dirs = sorted(m.parent for m in run.glob(f"{stage}/*/{MARKER}"))
        if len(dirs) > 1:
            raise SemlocError(f"{run}: {len(dirs)} finished {stage} stages and no result.json to pick one")
    if not dirs or not (dirs[0] / MARKER).exists():
        raise SemlocError(f"{run}: no finished {stage} stage ({stage}/*/{MARKER})")
    outputs = json.loads((dirs[0] / MARKER).read_text())["outputs"]
    if name not in outputs:
        raise SemlocError(f"{dirs[0] / MARKER}: stage {stage} has no output {name!r}; outputs: {', '.join(outputs)}")
    return dirs[0] / outputs[name]


def recall_table(run: Path, dataset, conf) -> str:
    """Localize every query with LightGlue in each precision against a finished run's model."""
    import dataclasses

    from semloc.evaluation.evaluate import evaluate, format_recall_table
    from semloc.matching.on_demand import OnDemandMatcher
    from semloc.pipeline.localize import localize, read_log

    feats, model = stage_output(run, "features", "features"), stage_output(run, "mapping", "model")
    pairs = stage_output(run, "query_pairs", "pairs")
    gt = {q.name: q.pose for q in dataset.queries}
    conds = {q.name: q.condition for q in dataset.queries}
    lines = []
    with tempfile.TemporaryDirectory() as tmp:
        for prec in ("float32", "bfloat16"):
            mconf = dataclasses.replace(conf.matching, precision=prec)
            t0 = time.perf_counter()
            with OnDemandMatcher(mconf, feats, feats) as fn:
                localize(
                    dataset.queries,
                    model,
                    feats,
                    None,
                    pairs,
                    conf.localization,
                    Path(tmp) / prec,
                    seed=conf.seed,
                    match_fn=fn,
                    precision=prec,
                )
                n = fn.num_pairs
            sec = time.perf_counter() - t0
            log = read_log(Path(tmp) / prec / "log.jsonl")
            metrics = evaluate({k: v.pose for k, v in log.items()}, gt, conds, conf.evaluation)
            lines.append(format_recall_table(metrics, title=f"LightGlue {prec}: {n} pairs, {sec / n:.2f} s/pair"))
            lines.append(json.dumps({"precision": prec, "pairs": n, "seconds": round(sec, 1)}))
            lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
