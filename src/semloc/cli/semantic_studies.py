"""``semloc semantics compare | masking | sweep``: the semantic studies (thesis §8, §10) from the
command line. The studies themselves live in :mod:`semloc.experiments`."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from semloc.config import apply_overrides, config_help, load_config, read_yaml
from semloc.datasets import dataset_kinds, load_dataset
from semloc.experiments.compare_filtering import DEFAULT_VARIANTS, compare_filtering, format_comparison, parse_variants
from semloc.experiments.filtering_sweep import SweepConfig, run_filtering_sweep
from semloc.experiments.masking_study import masking_experiment, run_masking
from semloc.pipeline.presets import build_pipeline_config
from semloc.semantics.cityscapes import parse_groups

logger = logging.getLogger(__name__)


def register(ssub: argparse._SubParsersAction) -> None:
    """Add the three studies under ``semloc semantics``."""
    register_compare(ssub)
    register_masking(ssub)
    register_sweep(ssub)


def _pipeline_args(p: argparse.ArgumentParser, output_help: str, set_example: str) -> None:
    """The arguments of a study that runs the pipeline: dataset, output, kind, config, --set, cache."""
    p.add_argument("--dataset", type=Path, required=True, help="dataset folder")
    p.add_argument("--output", type=Path, required=True, help=output_help)
    p.add_argument("--kind", default="auto", help=f"dataset kind: {' | '.join(dataset_kinds())}")
    p.add_argument("--config", help="pipeline YAML config or preset name (see `semloc run --help`)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=f"override a pipeline key, e.g. --set {set_example}",
    )
    p.add_argument("--pipeline-output", type=Path, help="stage cache of the pipeline (default OUTPUT/pipeline)")


def register_compare(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "compare",
        help="recall table with and without dynamic-keypoint filtering (query / reference / both, drop / weight)",
        description="Run the pipeline once per filtering variant and print recall and dynamic-inlier counts.",
    )
    _pipeline_args(p, "output folder (stage cache shared by the variants)", "semantics.segmentation.provider=labels")
    p.add_argument(
        "--variants",
        default=",".join(DEFAULT_VARIANTS),
        help="comma-separated: none, <query|reference|both>-<drop|weight>",
    )
    p.set_defaults(func=run_compare)


def run_compare(args: argparse.Namespace) -> int:

    conf = build_pipeline_config(args.config, args.overrides)
    variants = parse_variants(args.variants)
    results = compare_filtering(
        load_dataset(args.dataset, args.kind), conf, args.output, variants, pipeline_dir=args.pipeline_output
    )
    print(format_comparison(results))
    return 0


def register_masking(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "masking",
        help="thesis Table 8.1: localize with every combination of groups masked out of the images",
        description="Run the pipeline unmasked and with each non-empty combination of --groups blacked out.",
    )
    p.add_argument("--dataset", required=True, help="dataset folder handed to the pipeline")
    p.add_argument("--output", type=Path, required=True, help="experiment folder")
    p.add_argument("--groups", default="hvsn", help="groups to combine (default hvsn: the thesis's 15 combinations)")
    p.add_argument("--runs", type=int, default=1, help="seeded runs per combination")
    p.add_argument(
        "--provider", default="labels", help="segmentation provider (labels, noisy, segformer, onnx, people)"
    )
    p.add_argument("--config", default="", help="pipeline preset the base starts from, e.g. synth-small")
    p.add_argument("--base", type=Path, help="YAML with the base pipeline config (merged over --config)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a base pipeline key (dotted), e.g. --set features.max_keypoints=512",
    )
    p.set_defaults(func=run_masking_command)


def run_masking_command(args: argparse.Namespace) -> int:

    base = apply_overrides(read_yaml(args.base) if args.base else {}, args.overrides)
    exp = masking_experiment(
        args.dataset, base, parse_groups(args.groups), args.runs, provider=args.provider, preset=args.config
    )
    table = run_masking(exp, args.output)
    print(table.read_text())
    return 0


def register_sweep(sub: argparse._SubParsersAction) -> None:

    p = sub.add_parser(
        "sweep",
        help="thesis §10.3: recall vs share of kept static keypoints, with and without dynamic ones",
        description="Run the pipeline once, then re-match and re-localize random subsets of the query keypoints.",
        epilog=config_help(SweepConfig, "sweep keys (--sweep KEY=VALUE)"),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _pipeline_args(p, "output folder", "features.max_keypoints=1024")
    p.add_argument(
        "--sweep",
        dest="sweep_overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a sweep key, e.g. --sweep runs=3 --sweep static_levels=[1,0.5,0.1]",
    )
    p.set_defaults(func=run_sweep)


def run_sweep(args: argparse.Namespace) -> int:

    conf = build_pipeline_config(args.config, args.overrides)
    sweep = load_config(SweepConfig, {}, args.sweep_overrides)
    files = run_filtering_sweep(load_dataset(args.dataset, args.kind), conf, sweep, args.output, args.pipeline_output)
    print(Path(files["stats"]).read_text())
    print(Path(files["csv"]).read_text())
    for kind, path in files.items():
        logger.info("%s: %s", kind, path)
    return 0
