"""``semloc evaluate``: recall table of a results file against ground truth."""

from __future__ import annotations

import argparse
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, TypeGuard, get_args

from semloc.cli.common import add_config_args, build_config, config_help
from semloc.evaluation.evaluate import EVALUATION_PRESETS, EvaluationConfig
from semloc.io.poses import PoseFormat

if TYPE_CHECKING:
    from semloc.geometry import Pose

logger = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="evaluate estimated poses against ground truth (recall table, per-query CSV)",
        description=(
            "Evaluate RESULTS (visuallocalization.net submission 'name qw qx qy qz tx ty tz', or a 4Seasons "
            "relative-pose submission) against GT (a pose file of the same kind, a 4Seasons poses.txt or a "
            "COLMAP model folder), or against the query poses of --dataset. Writes errors.csv, metrics.json "
            "and recall.md into --output."
        ),
        epilog=config_help(EvaluationConfig),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--results", type=Path, required=True, help="estimated poses")
    p.add_argument("--gt", type=Path, help="ground-truth poses (default: the query poses of --dataset)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--conditions", type=Path, help="'name condition' per line, for the per-condition split")
    group.add_argument("--dataset", type=Path, help="dataset folder: conditions (and GT if --gt is not given)")
    p.add_argument(
        "--preset", choices=sorted(EVALUATION_PRESETS), help="thresholds (default: from the dataset, else aachen)"
    )
    p.add_argument("--output", type=Path, help="output folder (default: <results stem>-eval next to the results)")
    add_config_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except ValueError as err:  # malformed pose / conditions / dataset files name the file and line
        logger.error("%s", err)
        return 2


def _run(args: argparse.Namespace) -> int:
    from semloc.evaluation.evaluate import evaluate, format_recall_table, read_conditions
    from semloc.io.poses import detect_pose_format, read_poses

    if args.gt is None and args.dataset is None:
        raise FileNotFoundError("give --gt or --dataset (for its query poses)")
    if not args.results.exists():
        raise FileNotFoundError(f"results not found: {args.results}")
    if _is_relocalization_dir(args.results):
        return _run_relocalization(args)
    results_fmt = detect_pose_format(args.results)
    if not _is_pose_format(results_fmt):
        raise ValueError(f"{args.results}: unknown pose file format {results_fmt!r}")
    relative = results_fmt == "relocalization"
    estimates = read_poses(args.results, results_fmt)
    conditions: dict[str, str] = {}
    gt: Mapping[str, Pose | None] | None = None
    preset = args.preset
    if args.dataset is not None:
        from semloc.datasets import load_dataset

        ds = load_dataset(args.dataset)
        preset = preset or ds.meta.get("evaluation")
        if relative:
            raise ValueError("a relative-pose results file needs --gt with the relocalization ground truth")
        conditions = {q.name: q.condition for q in ds.queries}
        gt = {q.name: q.pose for q in ds.queries}
    if args.conditions is not None:
        conditions = read_conditions(args.conditions)
    if args.gt is not None:
        gt = read_poses(args.gt)
    preset = preset or ("4seasons" if relative else "aachen")
    base = (
        EvaluationConfig.fourseasons(relative=True)
        if preset == "4seasons" and relative
        else EVALUATION_PRESETS[preset]()
    )
    conf = build_config(EvaluationConfig, base, args)
    output = args.output or args.results.with_name(args.results.stem + "-eval")
    if gt is None:  # not reached: --gt or --dataset is required above
        raise FileNotFoundError("give --gt or --dataset (for its query poses)")
    metrics = evaluate(estimates, gt, conditions, conf, output)
    print(format_recall_table(metrics, title=f"{args.results.name} ({preset})"))
    logger.info("per-query errors: %s; metrics: %s", metrics["files"]["errors_csv"], metrics["files"]["metrics_json"])
    return 0


def _is_pose_format(value: str) -> TypeGuard[PoseFormat]:
    return value in get_args(PoseFormat)


def _is_relocalization_dir(path: Path) -> bool:
    """A folder of 4Seasons relative-pose submissions (not a COLMAP model)."""
    if not path.is_dir() or any((path / f).exists() for f in ("images.txt", "images.bin")):
        return False
    return any(path.glob("*.txt"))


def _run_relocalization(args: argparse.Namespace) -> int:
    """4Seasons: every submission in the folder against the GT file of the same name, split per file."""
    from semloc.evaluation.evaluate import evaluate, format_recall_table, read_relocalization_dirs

    if args.gt is None:
        raise FileNotFoundError("a folder of relative-pose submissions needs --gt (relocalization GT files)")
    estimates, gt, conditions = read_relocalization_dirs(args.results, args.gt)
    base = EvaluationConfig.fourseasons(relative=True)
    base.match_basenames = False  # keys are '<file>:<ref_ts>/<q_ts>'
    conf = build_config(EvaluationConfig, base, args)
    output = args.output or args.results.with_name(args.results.name + "-eval")
    metrics = evaluate(estimates, gt, conditions, conf, output)
    print(format_recall_table(metrics, title=f"{args.results.name} (4seasons, relative poses)"))
    return 0
