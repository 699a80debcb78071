"""``semloc viz query`` (a localization result beside its retrieved references) and ``semloc viz map``
(a map top-down as an image, or as an interactive 3D page): pictures drawn by :mod:`semloc.viz`."""

from __future__ import annotations

import argparse
from pathlib import Path

#: --output suffixes drawn as a picture (matplotlib writes them); .html writes the 3D page
PICTURE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pdf", ".svg")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "viz",
        help="draw a localization result or a map (PNG, or an offline interactive 3D HTML page)",
        description="Pictures of semloc's results and maps (the same functions as semloc.viz in Python).",
    )
    vsub = p.add_subparsers(dest="viz_command", metavar="SUBCOMMAND")
    q = vsub.add_parser(
        "query",
        help="a localized photo with its inlier keypoints beside its retrieved references",
        description=(
            "Draw one record of a results file of 'semloc localize': the photo with its inlier keypoints, and the "
            "retrieved reference images of the map in rank order (the matched ones framed green)."
        ),
    )
    q.add_argument("name", metavar="NAME", help="the photo's name in the results file")
    q.add_argument("--map", type=Path, required=True, help="map folder (its thumbnails show the references)")
    q.add_argument("--result", type=Path, required=True, help="results.jsonl written by 'semloc localize'")
    where = q.add_mutually_exclusive_group()
    where.add_argument(
        "--image", type=Path, help="the photo (default: NAME under --images, beside the results, or here)"
    )
    where.add_argument("--images", type=Path, metavar="DIR", help="folder the photo NAME is in")
    q.add_argument("--max-references", type=int, default=4, metavar="N", help="retrieved references shown (default 4)")
    q.add_argument("--output", type=Path, help="picture to write (default: NAME-localization.png here)")
    q.set_defaults(func=query_command)

    m = vsub.add_parser(
        "map",
        help="a map top-down (PNG) or as an interactive 3D view (one offline HTML file)",
        description=(
            "Reference cameras, their viewing directions and the map's 3D points: seen from above when --output "
            "is a picture (.png, .jpg, .pdf, .svg), as an interactive 3D page when it ends in .html (no network "
            "needed to open it). --result adds the photos localized in a results file."
        ),
    )
    m.add_argument("map", type=Path, metavar="MAP", help="map folder (or a COLMAP model folder)")
    m.add_argument("--output", type=Path, default=Path("map.png"), help="map.png (default) or map.html")
    m.add_argument("--result", type=Path, help="results.jsonl of 'semloc localize': show its localized photos")
    m.add_argument("--max-points", type=int, default=None, metavar="N", help="most 3D points drawn")
    m.set_defaults(func=map_command)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _check_map(path: Path) -> None:
    from semloc.errors import SemlocError

    if not path.is_dir():
        raise SemlocError(f"map folder not found: {path}")
    model = ("points3D.bin", "points3D.txt")
    if not (path / "manifest.json").is_file() and not any((path / name).is_file() for name in model):
        raise SemlocError(f"{path} is not a semloc map (no manifest.json) nor a COLMAP model (no points3D.bin/.txt)")


def _query_photo(args: argparse.Namespace) -> Path:
    from semloc.errors import SemlocError

    if args.image is not None:
        if not args.image.is_file():
            raise SemlocError(f"photo not found: {args.image}")
        return args.image
    candidates = (
        [args.images / args.name] if args.images is not None else [args.result.parent / args.name, Path(args.name)]
    )
    for path in candidates:
        if path.is_file():
            return path
    raise SemlocError(
        f"photo {args.name!r} not found ({', '.join(str(c) for c in candidates)}); pass --image or --images"
    )


def query_command(args: argparse.Namespace) -> int:
    from semloc.errors import SemlocError
    from semloc.viz import plot_localization, read_results, save_figure

    _check_map(args.map)
    results = read_results(args.result)
    if args.name not in results:
        known = ", ".join(sorted(results)[:5]) + (", ..." if len(results) > 5 else "")
        raise SemlocError(f"{args.result}: no record named {args.name!r} (it has {known or 'none'})")
    if args.max_references < 0:
        raise SemlocError(f"--max-references must be 0 or more, got {args.max_references}")
    output = args.output or Path(f"{Path(args.name).stem}-localization.png")
    if output.suffix.lower() not in PICTURE_SUFFIXES:
        raise SemlocError(f"--output {output}: use one of {', '.join(PICTURE_SUFFIXES)}")
    fig = plot_localization(results[args.name], _query_photo(args), args.map, max_references=args.max_references)
    save_figure(fig, output)
    print(f"wrote {output}")
    return 0


def map_command(args: argparse.Namespace) -> int:
    from semloc.errors import SemlocError
    from semloc.viz import map_html, plot_map_topdown, read_results, save_figure

    _check_map(args.map)
    queries = list(read_results(args.result).values()) if args.result is not None else None
    suffix = args.output.suffix.lower()
    limit = {} if args.max_points is None else {"max_points": args.max_points}
    if args.max_points is not None and args.max_points < 0:
        raise SemlocError(f"--max-points must be 0 or more, got {args.max_points}")
    if suffix == ".html":
        map_html(args.map, args.output, query=queries, title=f"semloc map {args.map.name}", **limit)
    elif suffix in PICTURE_SUFFIXES:
        save_figure(plot_map_topdown(args.map, queries, **limit), args.output)
    else:
        raise SemlocError(f"--output {args.output}: use .html or one of {', '.join(PICTURE_SUFFIXES)}")
    print(f"wrote {args.output}")
    return 0
