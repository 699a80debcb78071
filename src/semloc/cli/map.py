"""``semloc map build`` (photos + COLMAP model / poses file / nothing → map folder) and ``semloc map info``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from semloc.cli.common import add_people_args, people_filter


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "map",
        help="build a persistent map of your own photos, or describe one",
        description="Build a map once from your photos, then localize new photos against it (semloc localize, semloc serve).",
    )
    msub = p.add_subparsers(dest="map_command", metavar="SUBCOMMAND")
    b = msub.add_parser(
        "build",
        help="build a map folder from photos and their poses",
        description=(
            "Photos in --images with poses from a COLMAP model (--colmap; its 3D points are not used), from a "
            "poses file (--poses: 'name qw qx qy qz tx ty tz' lines or CSV name,qw,qx,qy,qz,tx,ty,tz, world to "
            "camera; intrinsics from --cameras, else EXIF, else a default field of view), or from "
            "structure-from-motion (--sfm: scale and gauge free); or the mapping images of a kapture dataset "
            "(--kapture: cameras, records and trajectories; no --images). Writes one self-contained folder "
            "(docs/ownplace.md)."
        ),
    )
    b.add_argument("--images", type=Path, help="folder of photos (names are paths relative to it); not with --kapture")
    src = b.add_mutually_exclusive_group(required=True)
    src.add_argument("--colmap", type=Path, metavar="MODEL", help="COLMAP model folder (binary or text)")
    src.add_argument("--poses", type=Path, metavar="FILE", help="poses file (visuallocalization.net lines or CSV)")
    src.add_argument("--sfm", action="store_true", help="no poses: incremental structure-from-motion")
    src.add_argument(
        "--kapture",
        type=Path,
        metavar="DIR",
        help="kapture dataset: its mapping/ part, or every posed image of a single kapture folder (docs/ownplace.md)",
    )
    b.add_argument(
        "--cameras",
        type=Path,
        metavar="FILE",
        help="with --poses/--sfm: COLMAP cameras.txt or model folder, or a list 'name MODEL W H params...'",
    )
    b.add_argument("--output", type=Path, required=True, help="map folder to write")
    b.add_argument("--preset", default="default", help="pipeline preset name or YAML file (default: default)")
    b.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="override a config key"
    )
    b.add_argument(
        "--overwrite", action="store_true", help="replace an existing map (only once the new one is complete)"
    )
    b.add_argument(
        "--cache",
        type=Path,
        metavar="DIR",
        help="keep features and matches here so later builds over the same photos reuse them",
    )
    add_people_args(b, "the reference photos before matching")
    b.set_defaults(func=build_command)

    i = msub.add_parser(
        "info", help="print a map's manifest", description="Print a map's manifest and check its content hash."
    )
    i.add_argument("map", type=Path, help="map folder")
    i.add_argument("--json", action="store_true", help="print the manifest as JSON")
    i.set_defaults(func=info_command)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def build_command(args: argparse.Namespace) -> int:
    from semloc.errors import SemlocError
    from semloc.map import MapSource, build_map

    if args.cameras is not None and (args.colmap is not None or args.kapture is not None):
        raise SemlocError("--cameras goes with --poses or --sfm; a COLMAP model or a kapture has its own cameras")
    if args.kapture is not None:
        if args.images is not None:
            raise SemlocError("--images does not go with --kapture: the images are the kapture's records_data")
        return _build_from_kapture(args)
    if args.images is None:
        raise SemlocError("--images is required with --colmap, --poses and --sfm")
    if args.colmap is not None:
        source = MapSource("colmap", model=args.colmap)
    elif args.poses is not None:
        source = MapSource("poses", poses=args.poses, cameras=args.cameras)
    else:
        source = MapSource("sfm", cameras=args.cameras)
    out = build_map(
        args.images,
        source,
        args.output,
        args.preset,
        args.overwrite,
        overrides=args.overrides,
        cache_dir=args.cache,
        people=people_filter(args),
    )
    _print_info(out, as_json=False)
    return 0


def _build_from_kapture(args: argparse.Namespace) -> int:
    """``--kapture DIR``: its mapping images (with poses and cameras) as the map's references."""
    from semloc.datasets.kapture import MAPPING, load_kapture
    from semloc.io.kapture import is_kapture
    from semloc.map import build_map

    parts = [MAPPING] if is_kapture(args.kapture / MAPPING) else None
    dataset = load_kapture(args.kapture, parts=parts)
    if dataset.queries:
        print(f"{len(dataset.queries)} image(s) without a pose left out of the map")
    dataset.queries = []
    out = build_map(
        dataset.image_dir,
        dataset,
        args.output,
        args.preset,
        args.overwrite,
        overrides=args.overrides,
        cache_dir=args.cache,
    )
    _print_info(out, as_json=False)
    return 0


def _print_info(path: Path, as_json: bool) -> None:
    from semloc.map import content_hash, read_manifest

    manifest = read_manifest(path)
    intact = content_hash(path) == manifest.get("content_hash")
    if as_json:
        print(json.dumps({**manifest, "content_intact": intact}, indent=2))
        return
    feats, matcher, retr = manifest["features"], manifest["matcher"], manifest["retrieval"]
    stats = manifest.get("model_stats", {})
    lines = [
        f"map:            {path}",
        f"semloc version: {manifest['semloc_version']}   created {manifest['created']}",
        f"source:         {manifest['source'].get('kind')}  images {manifest['source'].get('images')}",
        f"features:       {feats['model']} {feats.get('variant', '')} (max {feats.get('max_keypoints')} keypoints, "
        f"longest side {feats.get('resize_max')})",
        f"matcher:        {matcher['model']}",
        f"retrieval:      {retr['method']} (top {retr['num_loc']}, {retr.get('num_clusters')} clusters)",
        f"images:         {manifest['num_registered_images']} in the model of {manifest['num_images']} given",
        f"3D points:      {manifest['num_points3D']} (mean track length {stats.get('mean_track_length', 0):.2f}, "
        f"mean reprojection error {stats.get('mean_reprojection_error', 0):.2f} px)",
        "cameras:        " + ", ".join(f"{k}: {v}" for k, v in sorted(manifest.get("camera_sources", {}).items())),
        f"gauge:          {manifest['gauge']}: {manifest['gauge_note']}",
        f"content hash:   {manifest['content_hash']} ({'intact' if intact else 'MODIFIED since the build'})",
    ]
    print("\n".join(lines))


def info_command(args: argparse.Namespace) -> int:
    _print_info(args.map, args.json)
    return 0
