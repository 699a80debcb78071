"""``semloc segment`` (masks file from a segmentation provider) and ``semloc semantics ...`` tools."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from semloc.cli import semantic_studies
from semloc.cli.common import add_config_args, build_config, config_help
from semloc.semantics.config import FilterConfig, SegmentationConfig

logger = logging.getLogger(__name__)


def _clean_errors(func):
    """Report input errors (missing labels, bad class mapping, missing masks) as one line, exit 2."""
    import functools

    @functools.wraps(func)
    def wrapper(args: argparse.Namespace) -> int:
        from semloc.io.h5 import StoreError
        from semloc.semantics.masks import MaskError
        from semloc.semantics.providers import SegmentationError

        try:
            return func(args)
        except (SegmentationError, MaskError, StoreError, KeyError, ValueError) as err:
            logger.error("%s", err)
            return 2

    return wrapper


def _read_names(path: Path | None) -> list[str] | None:
    if path is None:
        return None
    if not path.is_file():
        raise FileNotFoundError(f"names file not found: {path}")
    return [line.strip() for line in path.read_text().splitlines() if line.strip()]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "segment",
        help="segment images into an HDF5 file of per-group binary masks",
        description=(
            "Segment every image under --images (or those in --names) with a provider (labels, noisy, "
            "segformer, onnx) and store /<image>/<group> binary masks at full resolution in --output. "
            "Resumable: images already in the output are skipped."
        ),
        epilog=config_help(SegmentationConfig),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--images", type=Path, required=True, help="image folder")
    p.add_argument("--output", type=Path, required=True, help="masks file (.h5)")
    p.add_argument("--provider", help="shortcut for --set provider=...")
    p.add_argument("--labels", type=Path, help="shortcut for --set labels_dir=... (labels / noisy providers)")
    p.add_argument("--names", type=Path, help="text file with one image name per line (default: all images)")
    p.add_argument(
        "--group",
        action="append",
        default=[],
        metavar="NAME=CLASS,CLASS",
        help="define an extra group of Cityscapes classes (repeatable); the four thesis groups are always written",
    )
    p.add_argument("--overwrite", action="store_true", help="redo images already in the output")
    add_config_args(p)
    p.set_defaults(func=run_segment)

    s = sub.add_parser("semantics", help="semantic tools: classes, keypoint filtering, statistics, experiments")
    ssub = s.add_subparsers(dest="semantics_command", metavar="TOOL")

    c = ssub.add_parser("classes", help="print the Cityscapes label table and the groups of classes")
    c.set_defaults(func=run_classes)

    f = ssub.add_parser(
        "filter",
        help="write a copy of a features file with dynamic keypoints dropped (or weighted)",
        epilog=config_help(FilterConfig),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    f.add_argument("--features", type=Path, required=True, help="input features file")
    f.add_argument("--masks", type=Path, required=True, help="masks file from `semloc segment`")
    f.add_argument("--output", type=Path, required=True, help="filtered features file")
    f.add_argument("--names", type=Path, help="images to filter (default: all); others are copied unchanged")
    f.add_argument("--overwrite", action="store_true")
    add_config_args(f)
    f.set_defaults(func=run_filter)

    t = ssub.add_parser("stats", help="static / dynamic keypoint statistics (thesis Table 10.10)")
    t.add_argument("--features", type=Path, required=True, help="features file")
    t.add_argument("--masks", type=Path, required=True, help="masks file")
    t.add_argument("--names", type=Path, help="images to count (default: all)")
    t.add_argument("--groups", default="hv", help="dynamic groups (default hv = human, vehicle)")
    t.add_argument("--margin", type=int, default=0, help="mask dilation in px")
    t.add_argument("--max-keypoints", type=int, default=0, help="for the utilisation (default: from the file)")
    t.set_defaults(func=run_stats)

    semantic_studies.register(ssub)


@_clean_errors
def run_segment(args: argparse.Namespace) -> int:
    from semloc.semantics.cityscapes import resolve_groups
    from semloc.semantics.masks import write_masks
    from semloc.semantics.providers import build_segmenter

    base: dict = {}
    if args.provider:
        base["provider"] = args.provider
    if args.labels:
        base["labels_dir"] = str(args.labels)
    conf = build_config(SegmentationConfig, base, args)
    extra = {}
    for spec in args.group:
        if "=" not in spec:
            raise ValueError(f"--group {spec!r} must look like NAME=CLASS,CLASS")
        name, classes = spec.split("=", 1)
        extra[name.strip()] = [c.strip() for c in classes.split(",") if c.strip()]
    out = write_masks(
        args.images,
        build_segmenter(conf),
        args.output,
        _read_names(args.names),
        resolve_groups(extra),
        overwrite=args.overwrite,
    )
    logger.info("masks written to %s", out)
    return 0


def run_classes(args: argparse.Namespace) -> int:
    from semloc.semantics.cityscapes import GROUP_ALIASES, LABELS, THESIS_GROUPS

    print(f"{'name':<22}{'id':>4}{'trainId':>9}  {'category':<13}{'inst':<6}{'ign':<5}color")
    for lab in LABELS:
        print(
            f"{lab.name:<22}{lab.id:>4}{lab.train_id:>9}  {lab.category:<13}{str(lab.has_instances)[0]:<6}"
            f"{str(lab.ignore_in_eval)[0]:<5}{lab.color}"
        )
    inverse = {v: k for k, v in GROUP_ALIASES.items()}
    print("\ngroups:")
    for name, classes in THESIS_GROUPS.items():
        print(f"  {inverse[name]}  {name:<8} {', '.join(classes)}")
    return 0


@_clean_errors
def run_filter(args: argparse.Namespace) -> int:
    from semloc.semantics.filtering import filter_features

    conf = build_config(FilterConfig, {"side": "query"}, args)
    out = filter_features(args.features, args.masks, conf, _read_names(args.names), args.output, args.overwrite)
    logger.info("filtered features written to %s", out)
    return 0


@_clean_errors
def run_stats(args: argparse.Namespace) -> int:
    from semloc.semantics.cityscapes import parse_groups
    from semloc.semantics.filtering import format_stats_table, keypoint_statistics

    stats = keypoint_statistics(
        args.features, args.masks, parse_groups(args.groups), _read_names(args.names), args.max_keypoints, args.margin
    )
    print(format_stats_table({args.features.stem: stats}))
    return 0
