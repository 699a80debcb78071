"""The ``semloc`` command line: one program, one subcommand per pipeline step."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from semloc import __version__
from semloc.errors import SemlocError, missing_dependency_message

#: modules that each define ``register(subparsers)``; a new subcommand is one line here
COMMAND_MODULES = [
    "semloc.cli.features",
    "semloc.cli.matching",
    "semloc.cli.semantics",
    "semloc.cli.evaluation",
    "semloc.cli.retrieval",
    "semloc.cli.pipeline",
    "semloc.cli.experiments",
    "semloc.cli.report",
    "semloc.cli.training",
    "semloc.cli.synth",
    "semloc.cli.map",
    "semloc.cli.localize",
    "semloc.cli.serve",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="semloc",
        description="Long-term visual localization with semantic segmentation.",
    )
    parser.add_argument("--version", action="version", version=f"semloc {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv: debug)")
    parser.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in COMMAND_MODULES:
        importlib.import_module(mod).register(sub)
    return parser


def setup_logging(verbose: int = 0, quiet: bool = False) -> None:
    level = logging.WARNING if quiet else (logging.DEBUG if verbose > 1 else logging.INFO)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args.verbose, args.quiet)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        result = args.func(args)
    except (SemlocError, FileNotFoundError) as err:
        logging.getLogger("semloc").error("%s", err)
        return 2
    except ModuleNotFoundError as err:
        message = missing_dependency_message(err)
        if message is None:
            raise
        logging.getLogger("semloc").error("%s", message)
        return 2
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
