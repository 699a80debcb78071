"""Helpers shared by the subcommands of the ``semloc`` CLI."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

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


def add_executor_args(parser: argparse.ArgumentParser) -> None:
    """``--executor-kind``, ``--executor-address``, ``--num-workers``, ``--max-retries`` (see docs/scale.md)."""
    g = parser.add_argument_group("executor (where work units run; results are the same)")
    g.add_argument(
        "--executor-kind",
        choices=["local", "processes", "ray"],
        help="local (default), processes (this machine) or ray",
    )
    g.add_argument(
        "--executor-address",
        metavar="ADDR",
        help="ray: 'local' starts a Ray for this run and stops it; 'auto' or ray://HOST:PORT joins a running cluster",
    )
    g.add_argument(
        "--num-workers", type=int, metavar="N", help="ray: worker actors (default: cluster CPUs / executor.num_cpus)"
    )
    g.add_argument("--max-retries", type=int, metavar="N", help="ray: retries of a failed work unit (default 2)")
    g.add_argument("--ray-temp-dir", metavar="DIR", help="ray, address local: Ray's session folder")


def executor_overrides(args: argparse.Namespace, prefix: str = "executor.") -> list[str]:
    """The executor flags as ``--set`` overrides (``executor.kind=ray``, ...)."""
    flags = {
        "kind": args.executor_kind,
        "address": args.executor_address,
        "num_workers": args.num_workers,
        "max_retries": args.max_retries,
        "temp_dir": args.ray_temp_dir,
    }
    return [f"{prefix}{k}={v}" for k, v in flags.items() if v is not None]


def executor_config(args: argparse.Namespace):
    """An :class:`~semloc.runtime.executor.ExecutorConfig` from the executor flags (commands without a pipeline config)."""
    from semloc.runtime.executor import ExecutorConfig

    return load_config(ExecutorConfig, {}, executor_overrides(args, prefix=""))


class PluginHelpParser(argparse.ArgumentParser):
    """An argument parser whose ``--help`` ends with text made only when help is asked for
    (``plugin_help``: e.g. every registered plug-in's own options, which imports the plug-ins)."""

    plugin_help: Callable[[], str] | None = None

    def format_help(self) -> str:
        text = super().format_help()
        return text if self.plugin_help is None else text.rstrip("\n") + "\n\n" + self.plugin_help() + "\n"


def add_fuse_arg(parser: argparse.ArgumentParser) -> None:
    """``--fuse MAP`` (repeatable): more maps of the same references and poses, another feature family each."""
    parser.add_argument(
        "--fuse",
        type=Path,
        action="append",
        default=[],
        metavar="MAP",
        help="also a map of the same references and poses built with other features (e.g. --set "
        "features.preset=sift): each photo is extracted and matched with both, all correspondences in one PnP "
        "(retrieval and settings from --map; the record's fused says the inliers per family); repeatable",
    )


def load_map(path: Path, fuse: list[Path], device: str | None = None) -> Any:
    """The map at ``path`` (:class:`semloc.map.Map`), or with ``fuse`` maps a :class:`semloc.map.FusedMap`."""
    from semloc.map import FusedMap, Map

    return FusedMap.load([path, *fuse], device=device) if fuse else Map.load(path, device=device)


def add_people_args(parser: argparse.ArgumentParser, side: str) -> None:
    """``--filter people`` and its detector options (semloc.semantics.people); ``side`` says which photos."""
    g = parser.add_argument_group("dropping keypoints on people")
    g.add_argument(
        "--filter",
        choices=["none", "people"],
        default="none",
        help=f"people: drop the keypoints inside the person boxes of a shipped detector from {side}",
    )
    g.add_argument("--people-detector", choices=["ssdlite", "hog"], default="ssdlite", help="person detector")
    g.add_argument(
        "--people-threshold",
        type=float,
        default=-1.0,
        help="minimum detection score (default: the detector's, ssdlite 0.5, hog 1.0)",
    )
    g.add_argument("--people-shrink", type=float, default=0.0, help="shrink each person box by this fraction")


def people_filter(args: argparse.Namespace):
    """The :class:`semloc.semantics.people.PeopleFilter` of ``--filter people``, else None."""
    if getattr(args, "filter", "none") != "people":
        return None
    from semloc.semantics.people import PeopleFilter

    return PeopleFilter(args.people_detector, args.people_threshold, args.people_shrink)
