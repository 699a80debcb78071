"""``semloc report``: a static offline HTML page for a run or an experiment folder."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

logger = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "report",
        help="write an offline HTML report (tables, ranking, significance, curves, failure gallery)",
        description=(
            "Write FOLDER/report/index.html (or --output) for an experiment folder (from 'semloc experiment run') "
            "or a single pipeline run folder, or a multi-city study folder (from 'semloc experiment cities'). The page and "
            "its figures work offline."
        ),
    )
    p.add_argument("folder", type=Path, help="experiment or run folder")
    p.add_argument("--output", type=Path, help="report folder (default: FOLDER/report)")
    p.add_argument("--gallery", type=int, default=6, help="number of worst queries in the failure gallery")
    p.add_argument("--dataset", help="single runs: the dataset folder (query cameras and labels for the gallery)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from semloc.report.html import write_report

    if not args.folder.exists():
        raise FileNotFoundError(f"folder not found: {args.folder}")
    if (args.folder / "pooled.json").exists():  # a multi-city study (semloc experiment cities)
        from semloc.report.pooled import write_cities_report

        print(write_cities_report(args.folder, args.output))
        return 0
    page = write_report(args.folder, args.output, n_gallery=args.gallery, dataset=args.dataset)
    print(page)
    return 0
