"""The web page's pictures drawn by :mod:`semloc.viz`: ``GET /map/topdown.png``, the map from above,
and :func:`localization_picture`, one result as ``POST /localize`` returns it with ``picture=1``.

``register_viz_routes(app)`` adds the route to the service app of :func:`semloc.service.app.create_app`
(it reads the loaded map from ``app.state.semloc``). The picture is drawn once per map, in a worker
thread, and kept; it projects with the same ground basis as ``GET /map/overview``.
"""

from __future__ import annotations

import base64
import threading
from typing import Any

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response
from starlette.concurrency import run_in_threadpool

from semloc.viz import figure_png, plot_localization, plot_map_topdown

TOPDOWN_PATH = "/map/topdown.png"
#: one drawing at a time across the service's worker threads (figures are private, fonts and the
#: map's thumbnails are shared)
_DRAWING = threading.Lock()


def localization_picture(result: Any, photo: Any, the_map: Any, dpi: int = 80) -> str:
    """``result`` drawn by :func:`semloc.viz.plot_localization` (the photo with its inlier keypoints
    beside the retrieved references, from the map's thumbnails) as a ``data:image/png`` URL."""
    with _DRAWING:
        png = figure_png(plot_localization(result, photo, the_map), dpi=dpi)
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def topdown_png(the_map: Any, dpi: int = 110) -> bytes:
    """The top-down picture of a loaded map (cameras, viewing directions, points) as PNG bytes."""
    return figure_png(plot_map_topdown(the_map), dpi=dpi)


def register_viz_routes(app: FastAPI) -> None:
    """Add ``GET /map/topdown.png`` to the service ``app``."""
    cache: dict[int, bytes] = {}

    def render(the_map: Any) -> bytes:
        with _DRAWING:
            key = id(the_map)
            if key not in cache:
                cache.clear()
                cache[key] = topdown_png(the_map)
            return cache[key]

    @app.get(
        TOPDOWN_PATH,
        summary="The map from above: reference cameras, their viewing directions and the 3D points (PNG)",
        response_class=Response,
        responses={200: {"content": {"image/png": {}}}},
    )
    async def topdown(request: Request) -> Response:
        state = getattr(request.app.state, "semloc", None)
        if state is None or not getattr(state, "ready", False):
            return JSONResponse({"detail": "the map is not loaded yet"}, status_code=503)
        png = await run_in_threadpool(render, state.map)
        return Response(png, media_type="image/png", headers={"Cache-Control": "max-age=3600"})
