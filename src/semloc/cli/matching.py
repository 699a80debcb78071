"""``semloc match``: match image pairs listed in a pairs file."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from semloc.cli.common import add_config_args, add_executor_args, build_config, config_help, executor_config
from semloc.matching.base import MatcherConfig

logger = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "match",
        help="match image pairs into an HDF5 matches file",
        description="Match the pairs in PAIRS using the features in FEATURES.",
        epilog=config_help(MatcherConfig),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.plugin_help = _options_help
    p.add_argument("--pairs", type=Path, help="pairs file: one 'name0 name1' per line")
    p.add_argument("--features", type=Path, help="features file of the first image of each pair")
    p.add_argument("--features-ref", type=Path, help="features file of the second image (default: --features)")
    p.add_argument("--output", type=Path, help="matches file (.h5)")
    p.add_argument("--preset", default="lightglue-aliked", help="matcher preset (see --list)")
    p.add_argument("--overwrite", action="store_true", help="redo pairs already in the output")
    p.add_argument("--list", action="store_true", help="list matcher presets and exit")
    add_config_args(p)
    add_executor_args(p)
    p.set_defaults(func=run)


def _options_help() -> str:
    from semloc.matching.base import matcher_options_help

    return matcher_options_help()


def run(args: argparse.Namespace) -> int:
    from semloc.matching.match import match
    from semloc.matching.presets import MATCHER_PRESETS, matcher_preset

    if args.list:
        for name, values in MATCHER_PRESETS.items():
            extras = ", ".join(f"{k}={v}" for k, v in values.items() if k != "model")
            print(f"{name:<18} {values['model']:<12} {extras}")
        print()
        print(_options_help())
        return 0
    if not (args.pairs and args.features and args.output):
        raise FileNotFoundError("--pairs, --features and --output are required")
    conf = build_config(MatcherConfig, matcher_preset(args.preset), args)
    out = match(
        args.pairs,
        args.features,
        conf,
        args.output,
        features_ref=args.features_ref,
        overwrite=args.overwrite,
        executor=executor_config(args),
    )
    logger.info("matches written to %s", out)
    return 0
