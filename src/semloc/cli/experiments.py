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
