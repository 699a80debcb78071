"""``semloc serve --map MAP``: the localization service (HTTP API + web page) on uvicorn."""

from __future__ import annotations

import argparse
import logging
import signal
import time
from pathlib import Path
from types import FrameType

from semloc.cli.common import add_fuse_arg, add_people_args, load_map, people_filter
from semloc.errors import SemlocError

logger = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve",
        help="serve a map over HTTP: POST /localize, a web page at /, OpenAPI at /docs",
        description=(
            "Load a map (built with 'semloc map build') and its models once and answer localization requests: "
            "POST /localize (multipart field 'image', optional 'intrinsics' JSON), GET /map, GET /health, "
            "the web page at / and the API docs at /docs. Stops cleanly on Ctrl+C or SIGTERM."
        ),
    )
    p.add_argument("--map", dest="map_path", type=Path, required=True, help="map folder")
    add_fuse_arg(p)
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8000, help="port (default 8000)")
    p.add_argument("--max-upload-mb", type=float, default=25.0, help="largest accepted photo in MiB (default 25)")
    p.add_argument("--max-concurrent", type=int, default=1, help="localizations run at once (default 1)")
    p.add_argument("--queue", type=int, default=4, help="more requests that may wait for a worker (default 4)")
    p.add_argument("--threads", type=int, help="torch threads per localization (default: cores / --max-concurrent)")
    p.add_argument(
        "--camera",
        choices=["fixed", "refine", "estimate"],
        help="photos without intrinsics: fixed (EXIF / default field of view as is), refine (refine the focal "
        "length and a radial term), estimate (as refine; without EXIF the focal length is estimated); "
        "default: the map's localization.camera_mode; a request's 'camera' field overrides it",
    )
    p.add_argument("--temp-dir", type=Path, help="parent of the service's temporary folder (default: system temp)")
    add_people_args(p, "every uploaded photo before matching (each record's num_dropped_people says how many)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        import uvicorn

        from semloc.service import create_app
    except ImportError as err:
        raise SemlocError(f"semloc serve needs the 'service' extra (pip install 'semloc[service]'): {err}") from err

    if not args.map_path.is_dir():
        raise FileNotFoundError(f"map folder not found: {args.map_path}")
    if args.max_upload_mb <= 0:
        raise SemlocError(f"--max-upload-mb must be positive (got {args.max_upload_mb})")
    if not 0 <= args.port <= 65535:
        raise SemlocError(f"--port must be 0-65535 (got {args.port})")
    # load the map here so that a bad map is one clear error line (exit 2), not a start-up traceback;
    # the app's lifespan then takes this loaded map instead of loading it again
    t0 = time.perf_counter()
    the_map = load_map(args.map_path, args.fuse)
    the_map.people_filter = people_filter(args)
    logger.info("map %s and its models loaded in %.1f s", args.map_path, time.perf_counter() - t0)
    app = create_app(
        args.map_path,
        loader=lambda _path: the_map,
        max_upload_bytes=int(args.max_upload_mb * 1024 * 1024),
        max_concurrent=args.max_concurrent,
        queue_size=args.queue,
        torch_threads=args.threads,
        temp_parent=args.temp_dir,
        camera_mode=args.camera,
    )
    config = uvicorn.Config(
        app,
        host=args.host,
        port=args.port,
        lifespan="on",
        log_config=None,  # semloc's logging setup (semloc -v / -q) applies
        timeout_graceful_shutdown=60,
        server_header=False,
    )
    server = uvicorn.Server(config)
    # uvicorn shuts down gracefully on SIGINT/SIGTERM and then re-raises the signal to the handler that
    # was installed before it: make that handler ours, so a requested stop ends with exit status 0
    stops: list[int] = []

    def _stopped(sig: int, frame: FrameType | None) -> None:
        stops.append(sig)

    previous = {sig: signal.signal(sig, _stopped) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        server.run()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if not server.started:
        print("ERROR semloc: the service did not start (see the log above)")
        return 1
    how = f" on {signal.Signals(stops[0]).name}" if stops else ""
    print(f"semloc serve: stopped{how}")
    return 0
