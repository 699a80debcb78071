"""The ``semloc`` command line: one program, one subcommand per pipeline step."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from semloc import __version__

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
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="semloc",
        description="Long-term visual localization with semantic segmentation.",
    )
    parser.add_argument("--version", action="version", version=f"semloc {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv: debug)")
    parser.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    parser.add_argument(
        "--threads",
        type=_thread_count,
        default=None,
        metavar="N",
        help="threads for torch, OpenMP/BLAS, OpenCV and pycolmap (default: the cores this process may use)",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in COMMAND_MODULES:
        importlib.import_module(mod).register(sub)
    return parser


def _thread_count(value: str) -> int:
    try:
        n = int(value)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"--threads must be a positive integer, got {value!r}")
    return n


def setup_logging(verbose: int = 0, quiet: bool = False) -> None:
    level = logging.WARNING if quiet else (logging.DEBUG if verbose > 1 else logging.INFO)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args.verbose, args.quiet)
    from semloc.threads import apply_thread_policy

    # before any command imports torch, so its OpenMP pool starts with the policy's size and waits passively
    apply_thread_policy(args.threads, import_libraries=False)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from semloc.errors import SemlocError

    try:
        result = args.func(args)
    except (SemlocError, FileNotFoundError) as err:
        logging.getLogger("semloc").error("%s", err)
        return 2
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
