"""The ``semloc`` command line: one program, one subcommand per pipeline step."""

from __future__ import annotations

import argparse
import errno
import importlib
import logging
import signal
import sys
from types import FrameType

from semloc import __version__
from semloc.errors import SemlocError, missing_dependency_message

#: modules that each define ``register(subparsers)``; a new subcommand is one line here
COMMAND_MODULES = [
    "semloc.cli.features",
    "semloc.cli.matching",
    "semloc.cli.semantics",
    "semloc.cli.evaluation",
    "semloc.cli.diagnose",
    "semloc.cli.retrieval",
    "semloc.cli.pipeline",
    "semloc.cli.experiments",
    "semloc.cli.report",
    "semloc.cli.training",
    "semloc.cli.synth",
    "semloc.cli.map",
    "semloc.cli.localize",
    "semloc.cli.serve",
    "semloc.cli.viz",
]


def build_parser() -> argparse.ArgumentParser:
    from semloc.cli.common import PluginHelpParser

    parser = PluginHelpParser(
        prog="semloc",
        description="Long-term visual localization with semantic segmentation.",
    )
    parser.add_argument("--version", action="version", version=f"semloc {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv: debug)")
    parser.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors (and no COLMAP output)")
    parser.add_argument("--debug", action="store_true", help="show the full traceback of an error instead of one line")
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


#: errno values of OSErrors that are about the user's files or disk, not bugs: printed as one line
USER_OSERRORS = {
    errno.ENOENT,
    errno.EACCES,
    errno.EPERM,
    errno.EROFS,
    errno.ENOSPC,
    errno.EDQUOT,
    errno.EISDIR,
    errno.ENOTDIR,
    errno.EEXIST,
    errno.ENAMETOOLONG,
    errno.ENOTEMPTY,
}


def _raise_interrupted(signum: int, frame: FrameType | None) -> None:
    from semloc.errors import Interrupted

    raise Interrupted(signum)


def _one_line(err: BaseException) -> str | None:
    """The one-line message for an expected error, None for anything else (a bug: traceback)."""
    if isinstance(err, SemlocError):
        return str(err)
    if isinstance(err, ModuleNotFoundError):  # an optional package: name its install command
        return missing_dependency_message(err)
    if isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT):
        return f"no space left on device while writing {err.filename or '(unknown file)'}"
    if isinstance(err, OSError) and err.errno in USER_OSERRORS:
        where = f": {err.filename}" if err.filename else ""
        return f"{err.strerror or err}{where}"
    if isinstance(err, FileNotFoundError):  # raised with a message only, e.g. "pairs file not found: ..."
        return str(err)
    return None


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args.verbose, args.quiet)
    from semloc.runtime.threads import apply_thread_policy

    # before any command imports torch, so its OpenMP pool starts with the policy's size and waits passively
    apply_thread_policy(args.threads, import_libraries=False)

    from semloc.io.colmap_logging import DEFAULT, QUIET, VERBOSE, keep_sigterm_handler, set_colmap_verbosity

    set_colmap_verbosity(QUIET if args.quiet else (VERBOSE if args.verbose else DEFAULT))
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from semloc.errors import Interrupted

    log = logging.getLogger("semloc")
    # SIGTERM stops like Ctrl-C (COLMAP's handler would print a stack dump); both end in one line
    restore_sigterm = keep_sigterm_handler(_raise_interrupted)
    try:
        result = args.func(args)
    except (KeyboardInterrupt, Interrupted) as err:
        signum = err.signum if isinstance(err, Interrupted) else signal.SIGINT
        log.error("interrupted; rerun to resume", exc_info=args.debug)
        return 128 + int(signum)
    except Exception as err:
        message = _one_line(err)
        if message is None:
            raise  # a bug: keep its traceback
        log.error("%s", message, exc_info=args.debug)
        return 2
    finally:
        restore_sigterm()
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
