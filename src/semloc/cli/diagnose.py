"""``semloc diagnose``: why the queries of a finished run fail (per-condition class table, diagnosis.json)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from semloc.evaluation.diagnose import DiagnosisConfig

logger = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    d = DiagnosisConfig()
    p = sub.add_parser(
        "diagnose",
        help="classify the failures of a run (good reference retrieved / retrieval missed / no good reference)",
        description=(
            "For a finished 'semloc run' folder, classify every query with a ground-truth pose: localized, "
            "failed although a good reference was retrieved, failed because retrieval missed the good "
            "references, or failed with no good reference in the map (a good reference: camera centre within "
            "--good-distance of the query's true centre, optical axes within --good-angle). Prints the table per "
            "condition and, per failed query, the rank of the first good reference and the matches and PnP "
            "inliers of every retrieved image; writes RUN/diagnosis.json (or --output)."
        ),
    )
    p.add_argument("run", type=Path, help="run folder (the --output of 'semloc run', or its runs/<hash>/)")
    p.add_argument("--dataset", type=Path, help="dataset folder (default: the one recorded in RUN/result.json)")
    p.add_argument(
        "--threshold",
        type=float,
        nargs=2,
        metavar=("M", "DEG"),
        default=[d.max_error_m, d.max_error_deg],
        help=f"localized within M metres and DEG degrees (default {d.max_error_m:g} {d.max_error_deg:g}; DEG 0: "
        "translation only)",
    )
    p.add_argument(
        "--good-distance",
        type=float,
        default=d.good_distance_m,
        metavar="M",
        help=f"good reference: camera centre within M metres (default {d.good_distance_m:g})",
    )
    p.add_argument(
        "--good-angle",
        type=float,
        default=d.good_angle_deg,
        metavar="DEG",
        help=f"good reference: optical axes within DEG degrees (default {d.good_angle_deg:g})",
    )
    p.add_argument("--by", choices=["condition", "sequence"], default=d.by, help="table rows (default condition)")
    p.add_argument("--output", type=Path, help="diagnosis JSON file or folder (default RUN/diagnosis.json)")
    p.add_argument(
        "--report",
        nargs="?",
        const=True,
        type=Path,
        metavar="FOLDER",
        help="also write the run's HTML report with the diagnosis section (default folder RUN/report)",
    )
    p.set_defaults(func=run)


def _config(args: argparse.Namespace) -> DiagnosisConfig:
    from semloc.errors import SemlocError

    try:
        return DiagnosisConfig(args.threshold[0], args.threshold[1], args.good_distance, args.good_angle, args.by)
    except ValueError as err:
        raise SemlocError(f"semloc diagnose: {err}") from None


def run(args: argparse.Namespace) -> int:
    from semloc.evaluation.diagnose import format_diagnosis_table, format_failures
    from semloc.pipeline.diagnose import diagnose_run, write_diagnosis

    conf = _config(args)
    diagnosis = diagnose_run(args.run, args.dataset, conf)
    path = write_diagnosis(diagnosis, args.run, args.output)
    th = conf.threshold
    print(format_diagnosis_table(diagnosis, title=f"failure diagnosis of {args.run} at {th.label}"))
    if diagnosis.failures():
        note = " (progressive run: 'not matched' = retrieved but never matched)" if diagnosis.progressive else ""
        print(f"\n**failed queries**{note}\n")
        print(format_failures(diagnosis))
    logger.info("diagnosis: %s", path)
    if args.report is not None:
        from semloc.report.html import write_report

        output = None if args.report is True else args.report
        page = write_report(args.run, output, dataset=str(args.dataset) if args.dataset else None, diagnosis=path)
        logger.info("report: %s", page)
    return 0
