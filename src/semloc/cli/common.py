"""Helpers shared by the subcommands of the ``semloc`` CLI."""

from __future__ import annotations

import argparse
from typing import TypeVar

from semloc.config import config_help, load_config

__all__ = ["add_config_args", "build_config", "config_help"]

T = TypeVar("T")


def add_config_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help="YAML config file")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key (dotted, repeatable), e.g. --set max_keypoints=1024",
    )


def build_config(cls: type[T], base: T | dict | None, args: argparse.Namespace) -> T:
    """Config from (preset or defaults) ← YAML file ← --set overrides."""
    from semloc.config import deep_merge, read_yaml, to_dict

    data = to_dict(base) if base is not None and not isinstance(base, dict) else dict(base or {})
    if getattr(args, "config", None):
        data = deep_merge(data, read_yaml(args.config))
    return load_config(cls, data, args.overrides)
