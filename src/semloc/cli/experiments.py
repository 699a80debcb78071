"""``semloc experiment``: run a parameter study, then rank and test its configurations."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from semloc.cli.common import config_help
from semloc.experiments.config import ExperimentConfig

logger = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "experiment",
        help="run a parameter sweep, rank configurations (Schulze) and test significance",
        description=(
            "Run every configuration of an experiment file (resumable: finished runs are kept), then write "
            "analysis.json and summary.md (ranked tables, bootstrap CIs, Wilcoxon/Friedman/McNemar)."
        ),
        epilog=config_help(ExperimentConfig, "experiment file keys"),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ps = p.add_subparsers(dest="experiment_command", metavar="ACTION")
    run = ps.add_parser("run", help="run (or resume) an experiment file")
    run.add_argument("experiment", type=Path, help="experiment YAML")
    run.add_argument("--output", type=Path, help="experiment folder (default: experiments/<name>)")
    run.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override an experiment key, e.g. --set runs=3 or --set base.features.max_keypoints=512",
    )
    run.add_argument("--fail-fast", action="store_true", help="stop at the first failing configuration")
    run.add_argument("--report", action="store_true", help="also write the HTML report")
    run.set_defaults(func=_run)
    register_cities(ps)
    an = ps.add_parser("analyze", help="re-rank and re-test the finished runs of an experiment folder")
    an.add_argument("folder", type=Path, help="experiment folder")
    an.set_defaults(func=_analyze)


def _finish(exp: ExperimentConfig, folder: Path, records: list) -> None:
    from semloc.experiments.analysis import analyze, summary_markdown, write_analysis, write_combined_submission

    analysis = analyze(
        records,
        conditions=exp.conditions,
        thresholds=exp.thresholds,
        alpha=exp.alpha,
        n_resamples=exp.bootstrap.n_resamples,
        level=exp.bootstrap.level,
        bootstrap_seed=exp.bootstrap.seed,
        ranking=exp.ranking,
    )
    analysis.experiment = exp.name
    write_analysis(folder, analysis, exp.name)
    write_combined_submission(folder, analysis, records)
    print(summary_markdown(analysis, exp.name))


def _run(args: argparse.Namespace) -> int:
    from semloc.experiments.sweep import load_experiment, run_experiment

    exp = load_experiment(args.experiment, args.overrides)
    if exp.dataset and not Path(exp.dataset).is_absolute() and not Path(exp.dataset).exists():
        candidate = args.experiment.parent / exp.dataset
        if candidate.exists():
            exp.dataset = str(candidate)
    folder = args.output or Path("experiments") / exp.name
    result = run_experiment(exp, folder, fail_fast=args.fail_fast)
    if result.records:
        _finish(exp, folder, result.records)
        if args.report:
            from semloc.report.html import write_report

            logger.info("report: %s", write_report(folder))
    for cid, seed, err in result.failed:
        logger.error("failed: %s seed %d: %s", cid, seed, err)
    return 1 if result.failed or not result.records else 0


def _analyze(args: argparse.Namespace) -> int:
    from semloc.experiments.sweep import collect_records, load_experiment

    exp = load_experiment(args.folder / "experiment.yaml")
    _, records = collect_records(args.folder)
    if not records:
        logger.error("%s has no finished runs", args.folder)
        return 1
    _finish(exp, args.folder, records)
    return 0


def register_cities(ps: argparse._SubParsersAction) -> None:
    from semloc.experiments.cities_config import CitiesConfig

    c = ps.add_parser(
        "cities",
        help="every semantic study on every city, then the thesis's claims tested across the cities",
        description=(
            "Render missing cities, run (or resume) the filtering comparison, the masking combinations, the "
            "static-keypoint sweep and the noisy-mask filtering on each, then write pooled.json / claims.md "
            "(paired per-query tests across the cities, Holm, bootstrap CIs, a verdict per thesis claim)."
        ),
        epilog=config_help(CitiesConfig, "cities file keys"),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    c.add_argument("file", type=Path, help="cities YAML (e.g. benchmarks/cities/claims.yaml)")
    c.add_argument("--output", type=Path, help="study folder (default: experiments/<name>)")
    c.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a key of the file, e.g. --set sweep.runs=1 or --set studies=[filtering]",
    )
    c.add_argument("--cities", default="", help="run only these cities (comma-separated; the pooling uses all)")
    c.add_argument("--pooled-only", action="store_true", help="run nothing: pool the finished records on disk")
    c.add_argument("--fail-fast", action="store_true", help="stop at the first failing study")
    c.add_argument("--report", action="store_true", help="also write the HTML report (FOLDER/report/index.html)")
    c.set_defaults(func=_cities)


def _cities(args: argparse.Namespace) -> int:
    from semloc.experiments.cities import load_cities, run_cities
    from semloc.experiments.pooled import claims_table

    conf = load_cities(args.file, args.overrides)
    folder = args.output or Path("experiments") / conf.name
    only = [c.strip() for c in args.cities.split(",") if c.strip()]
    pooled = run_cities(conf, args.file.parent, folder, only, fail_fast=args.fail_fast, run=not args.pooled_only)
    print(claims_table(pooled))
    logger.info("pooled statistics: %s, %s", folder / "claims.md", folder / "pooled.json")
    if args.report:
        from semloc.report.pooled import write_cities_report

        logger.info("report: %s", write_cities_report(folder))
    failed = [s for c in pooled.get("invocation", []) for s in c["studies"].values() if s["failed"]]
    return 1 if failed else 0
