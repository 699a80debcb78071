"""``semloc synth``: generate the rendered benchmark; ``semloc synth preview DIR``: its contact sheet."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from semloc.cli.common import add_config_args, build_config, config_help
from semloc.synth.config import PRESETS, SynthConfig

logger = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "synth",
        help="generate the rendered long-term localization benchmark (or preview one)",
        description=(
            "Render a procedural city across seasons, day and night, with dynamic objects, exact poses, "
            "depth and Cityscapes labels. 'semloc synth preview DIR' writes DIR/preview.png."
        ),
        epilog=config_help(SynthConfig, "config keys (sequences and conditions are best set in a YAML --config)"),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--preset", default="small", choices=sorted(PRESETS), help="size preset (default: small)")
    p.add_argument("--output", type=Path, help="dataset folder (resumes if it holds the same config)")
    p.add_argument("--seed", type=int, help="shortcut for --set seed=N")
    p.add_argument("--overwrite", action="store_true", help="re-render every frame, even with a different config")
    add_config_args(p)
    p.set_defaults(func=run)
    actions = p.add_subparsers(dest="synth_action", metavar="ACTION")
    pv = actions.add_parser("preview", help="write a contact sheet of a generated dataset")
    pv.add_argument("dataset", type=Path, help="dataset folder")
    pv.add_argument("--output", dest="preview_output", type=Path, help="PNG path (default DATASET/preview.png)")
    pv.add_argument("--per-condition", type=int, default=3, help="images per condition")
    pv.add_argument("--width", type=int, default=320, help="width of each image tile in pixels")
    pv.set_defaults(func=run_preview)


def run(args: argparse.Namespace) -> int:
    from semloc.synth.config import preset_dict
    from semloc.synth.generate import generate

    if not args.output:
        raise FileNotFoundError("--output DIR is required")
    overrides = list(args.overrides) + ([f"seed={args.seed}"] if args.seed is not None else [])
    args.overrides = overrides
    conf = build_config(SynthConfig, preset_dict(args.preset), args)
    report = generate(conf, args.output, overwrite=args.overwrite)
    print(
        f"{report.output}: {report.frames_rendered} frames rendered in {report.seconds_frames:.1f} s "
        f"({report.seconds_per_frame:.2f} s/frame; world {report.seconds_world:.1f} s), "
        f"{report.frames_skipped} already present"
    )
    for name, spf in report.per_sequence.items():
        print(f"  {name:<20} {spf:.2f} s/frame")
    return 0


def run_preview(args: argparse.Namespace) -> int:
    from semloc.synth.preview import contact_sheet

    out = contact_sheet(args.dataset, args.preview_output, per_condition=args.per_condition, width=args.width)
    print(out)
    return 0
