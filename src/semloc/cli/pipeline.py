"""``semloc run`` (the whole pipeline on a dataset) and ``semloc demo`` (the synthetic benchmark)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from semloc.cli.common import add_config_args, add_executor_args, config_help, executor_overrides
from semloc.datasets import dataset_kinds
from semloc.pipeline.config import PipelineConfig
from semloc.pipeline.presets import build_pipeline_config
from semloc.pipeline.stages import describe_stages
from semloc.synth import demo_dataset

logger = logging.getLogger(__name__)

DEMO_OUTPUT = Path("outputs/demo")


def register(sub: argparse._SubParsersAction) -> None:
    from semloc.pipeline.presets import preset_names

    p = sub.add_parser(
        "run",
        help="run the whole localization pipeline on a dataset",
        description=(
            "Features, reference pairs, triangulated reference model, retrieval, matching, "
            "localization and evaluation. --config is a YAML file or a preset name "
            f"({', '.join(preset_names())}); --set overrides single keys. Finished stages are "
            "reused: each lives in OUTPUT/<stage>/<hash of its config and all upstream configs>/. "
            "The defaults listed below are the built-in ones; the default preset (always applied first) "
            "and --config change some of them (see docs/pipeline.md)."
        ),
        epilog=describe_stages() + "\n\n" + config_help(PipelineConfig),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--dataset",
        type=Path,
        required=True,
        help="dataset folder (benchmark, Aachen, 4Seasons, COLMAP model + images, photos + poses, kapture)",
    )
    p.add_argument("--kind", default="auto", help=f"dataset kind: {' | '.join(dataset_kinds())}")
    p.add_argument("--output", type=Path, required=True, help="output folder (shared by runs: stages are cached)")
    _add_corrupt_arg(p)
    add_config_args(p)
    add_executor_args(p)
    p.set_defaults(func=run_command)

    d = sub.add_parser(
        "demo",
        help="generate (or reuse) the synthetic benchmark and localize its queries",
        description=(
            "Generates the synthetic benchmark (or reuses it) under OUTPUT/benchmark-PRESET, runs the "
            "whole pipeline into OUTPUT/run with the synth-PRESET config (synth-small for full; "
            "ALIKED + LightGlue, offline), prints the recall per condition and writes "
            "OUTPUT/run/result.json, OUTPUT/run/poses.txt and the evaluation files (errors.csv, recall.md)."
        ),
        epilog=config_help(PipelineConfig),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    d.add_argument("--preset", default="small", choices=["tiny", "small", "full"], help="benchmark size")
    d.add_argument("--output", type=Path, default=DEMO_OUTPUT, help=f"output folder (default {DEMO_OUTPUT})")
    d.add_argument(
        "--compare-filtering",
        nargs="?",
        const="none,query-drop,reference-drop,both-drop,query-weight",
        metavar="VARIANTS",
        help="also localize with dynamic-keypoint filtering (ground-truth labels) and print the recall table "
        "with and without it; optional comma-separated variants (none, <query|reference|both>-<drop|weight>), "
        "default none,query-drop,reference-drop,both-drop,query-weight. Written to OUTPUT/compare-filtering",
    )
    _add_corrupt_arg(d)
    add_config_args(d)
    add_executor_args(d)
    d.set_defaults(func=demo_command)


def _add_corrupt_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--on-corrupt",
        choices=["recompute", "stop"],
        default="recompute",
        help="a corrupt cached output file: move it to FILE.corrupt-<UTC time> and recompute its stage "
        "(default), or stop with an error naming it",
    )


def _apply_corrupt_policy(args: argparse.Namespace) -> None:
    from semloc.pipeline.stages import set_corrupt_policy

    set_corrupt_policy(getattr(args, "on_corrupt", "recompute"))


def _report(result) -> None:
    from semloc.evaluation.evaluate import format_recall_table

    seconds = result.stage_seconds()
    print(
        "stage times (s): "
        + ", ".join(f"{k} {v:.1f}{' (cached)' if result.stages[k].skipped else ''}" for k, v in seconds.items())
    )
    if result.metrics is not None:
        print(format_recall_table(result.metrics, title=f"recall ({result.run_dir.name})"))
    print(f"poses: {result.poses}")
    print(f"results: {result.run_dir / 'result.json'}")


def run_command(args: argparse.Namespace) -> int:
    from semloc.datasets import load_dataset
    from semloc.pipeline.run import run_pipeline

    conf = build_pipeline_config(args.config, args.overrides + executor_overrides(args))
    _apply_corrupt_policy(args)
    dataset = load_dataset(args.dataset, args.kind)
    result = run_pipeline(dataset, conf, args.output)
    _report(result)
    return 0


def demo_command(args: argparse.Namespace) -> int:
    from semloc.pipeline.run import run_pipeline

    variants = _filtering_variants(args.compare_filtering) if args.compare_filtering else []
    _apply_corrupt_policy(args)
    dataset = demo_dataset(args.preset, args.output / f"benchmark-{args.preset}")
    conf = build_pipeline_config(
        args.config,
        args.overrides + executor_overrides(args),
        base=f"synth-{'small' if args.preset == 'full' else args.preset}",
    )
    result = run_pipeline(dataset, conf, args.output / "run")
    _report(result)
    if variants:
        from semloc.experiments.compare_filtering import compare_filtering, format_comparison

        # the same stage cache as the demo run: the unfiltered variant and the features are reused
        results = compare_filtering(
            dataset, conf, args.output / "compare-filtering", variants, pipeline_dir=args.output / "run"
        )
        print("dynamic-keypoint filtering (groups " + ", ".join(conf.semantics.filter.groups) + "):")
        print(format_comparison(results))
    return 0


def _filtering_variants(text: str) -> list[str]:
    """The ``--compare-filtering`` variants, checked before any work starts."""
    from semloc.errors import SemlocError
    from semloc.experiments.compare_filtering import parse_variants

    try:
        return parse_variants(text)
    except ValueError as err:
        raise SemlocError(f"--compare-filtering: {err}") from None
