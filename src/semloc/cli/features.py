"""``semloc extract``: local features for a folder of images."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from semloc.cli.common import add_config_args, add_executor_args, build_config, config_help, executor_config
from semloc.features.base import ExtractorConfig

logger = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "extract",
        help="extract local features into an HDF5 features file",
        description="Extract local features of every image under IMAGES (or those in --names) into OUTPUT.",
        epilog=config_help(ExtractorConfig),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.plugin_help = _options_help
    p.add_argument("--images", type=Path, help="image folder")
    p.add_argument("--output", type=Path, help="features file (.h5)")
    p.add_argument("--preset", default="aliked-n16", help="extractor preset (see --list)")
    p.add_argument("--names", type=Path, help="text file with one image name per line (default: all images)")
    p.add_argument("--overwrite", action="store_true", help="redo images already in the output")
    p.add_argument("--strict", action="store_true", help="stop at the first unreadable image")
    p.add_argument("--list", action="store_true", help="list extractor presets and exit")
    p.add_argument(
        "--commit-every", type=int, default=500, metavar="N", help="merge finished images into OUTPUT every N images"
    )
    add_config_args(p)
    add_executor_args(p)
    p.set_defaults(func=run)


def _options_help() -> str:
    from semloc.features.base import extractor_options_help

    return extractor_options_help()


def run(args: argparse.Namespace) -> int:
    from semloc.features.extract import ExtractionFailed, extract
    from semloc.features.presets import EXPERIMENTAL_PRESETS, EXTRACTOR_PRESETS, NATURAL_MATCHER, extractor_preset

    if args.list:
        for name, values in EXTRACTOR_PRESETS.items():
            extras = ", ".join(f"{k}={v}" for k, v in values.items() if k != "model")
            flag = " (experimental)" if name in EXPERIMENTAL_PRESETS else ""
            print(f"{name:<34} {values['model']:<11} matcher={NATURAL_MATCHER.get(name, 'nn'):<17} {extras}{flag}")
        print()
        print(_options_help())
        return 0
    if not args.images or not args.output:
        raise FileNotFoundError("--images and --output are required")
    conf = build_config(ExtractorConfig, extractor_preset(args.preset), args)
    names = None
    if args.names:
        from semloc.io.names import read_name_list

        names = read_name_list(args.names)
    try:
        out = extract(
            args.images,
            conf,
            args.output,
            names=names,
            overwrite=args.overwrite,
            strict=args.strict,
            commit_every=args.commit_every,
            executor=executor_config(args),
        )
    except ExtractionFailed as err:  # the other images were processed: exit 1 (docs/reliability.md)
        logger.error("%s", err)
        return 1
    logger.info("features written to %s", out)
    return 0
