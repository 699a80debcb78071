"""The localization service: a FastAPI app around one loaded :class:`semloc.map.Map`.

``create_app(map_path, ...)`` returns an ASGI app whose lifespan loads the map and its models once,
creates a private temporary folder (uploads and pycolmap's log files go there; it is removed at
shutdown) and a worker pool of ``max_concurrent`` threads. Localizations run in that pool, so the
event loop keeps answering ``/health`` and refusing excess work while a photo is being localized.

Bounded work: at most ``max_concurrent + queue_size`` localization requests are admitted at once
(the rest get 503 at once, before their body is read); each upload is limited to ``max_upload_bytes``
while it streams in (413); a file that is not an image gets 415 and an undecodable, truncated or
too small image 422, each with a one-line ``detail``.

Endpoints: ``POST /localize``, ``GET /map``, ``GET /map/overview``, ``GET /map/thumbnail?name=``,
``GET /health``, the web page at ``/`` (``/static/*``), OpenAPI at ``/openapi.json`` and ``/docs``
(Swagger UI served from the ``swagger-ui-bundle-v2`` package, no CDN).
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import shutil
import tempfile
import threading
import time
from collections.abc import AsyncIterator, Callable
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# pycolmap installs glog's failure signal handler (SIGTERM included) when first imported: import it now,
# before uvicorn installs its own handlers, or a SIGTERM would abort the process instead of stopping it
import pycolmap
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from starlette.concurrency import run_in_threadpool

from semloc import __version__
from semloc.errors import SemlocError
from semloc.features.normalize import METHODS as NORMALIZE_METHODS
from semloc.localization.config import CAMERA_MODES
from semloc.service.overview import map_overview
from semloc.service.upload import IMAGE_FIELD, UploadError, check_image, discard, read_multipart
from semloc.service.viz_routes import localization_picture, register_viz_routes

logger = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).parent / "static"
DEFAULT_MAX_UPLOAD_BYTES = 25 * 1024 * 1024
DEFAULT_MAX_CONCURRENT = 1
DEFAULT_QUEUE_SIZE = 4
#: the page and its assets may only talk to this server (and show the user's own photo as a blob)
CONTENT_SECURITY_POLICY = (
    "default-src 'self'; img-src 'self' blob: data:; style-src 'self' 'unsafe-inline'; "
    "script-src 'self' 'unsafe-inline'; connect-src 'self'; object-src 'none'; base-uri 'none'"
)

MapLoader = Callable[[Path], Any]


def plan_threads(max_concurrent: int, requested: int | None = None) -> int:
    """Torch threads per localization so that ``max_concurrent`` of them share the cores without
    oversubscription (OMP_NUM_THREADS, when set, caps the cores counted)."""
    if requested:
        return max(1, int(requested))
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    env = os.environ.get("OMP_NUM_THREADS", "")
    if env.isdigit() and int(env) > 0:
        cores = min(cores, int(env))
    return max(1, cores // max(1, max_concurrent))


def _default_loader(path: Path) -> Any:
    from semloc.map import Map

    return Map.load(path)


def json_safe(value: Any) -> Any:
    """``value`` with numpy scalars/arrays as Python values and non-finite floats as None."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if hasattr(value, "tolist") and not isinstance(value, str | bytes):
        return json_safe(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def intrinsics_field(text: str | None) -> dict | None:
    """The optional ``intrinsics`` form field: a JSON object ``{model, width, height, params}``; the
    map checks its fields against the photo (a one-line IntrinsicsError → 422)."""
    if text is None or not text.strip():
        return None
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise UploadError(422, f"form field 'intrinsics': not valid JSON ({err.msg} at char {err.pos})") from err
    if not isinstance(value, dict):
        raise UploadError(422, "form field 'intrinsics': expected a JSON object {model, width, height, params}")
    return value


def picture_field(text: str | None) -> bool:
    """The optional ``picture`` form field: 1/true/yes asks for the result drawn by
    :func:`semloc.viz.plot_localization` (a PNG data URL in the record's ``picture``)."""
    if text is None or not text.strip():
        return False
    value = text.strip().lower()
    if value in ("1", "true", "yes", "on"):
        return True
    if value in ("0", "false", "no", "off"):
        return False
    raise UploadError(422, f"form field 'picture': {text.strip()[:40]!r} is not one of 1, true, yes, 0, false, no")


def parse_camera_mode(text: str | None) -> str | None:
    """The optional ``camera`` form field: fixed | refine | estimate (None when absent)."""
    if text is None or not text.strip():
        return None
    value = text.strip().lower()
    if value not in CAMERA_MODES:
        raise UploadError(422, f"form field 'camera': {text.strip()[:40]!r} is not one of {', '.join(CAMERA_MODES)}")
    return value


def parse_normalize(text: str | None) -> str | None:
    """The optional ``normalize`` form field: none | clahe | gamma | auto (None when absent: the map's)."""
    if text is None or not text.strip():
        return None
    value = text.strip().lower()
    if value not in NORMALIZE_METHODS:
        raise UploadError(
            422, f"form field 'normalize': {text.strip()[:40]!r} is not one of {', '.join(NORMALIZE_METHODS)}"
        )
    return value


_NUM = {"type": "number"}
_OPT_NUM = {"type": ["number", "null"]}
_OPT_VEC = {"type": ["array", "null"], "items": _NUM}
#: the JSON record of ``POST /localize`` (``semloc.map.LocalizationResult``)
RECORD_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["name", "success"],
    "properties": {
        "name": {"type": "string"},
        "success": {
            "type": "boolean",
            "description": "enough inliers, uncertainties below the map's thresholds, a plausible focal length",
        },
        "qvec": {**_OPT_VEC, "description": "world to camera rotation, quaternion w, x, y, z"},
        "tvec": {**_OPT_VEC, "description": "world to camera translation"},
        "center": {**_OPT_VEC, "description": "camera centre, world coordinates"},
        "camera": {
            "type": "object",
            "description": "the camera used: COLMAP model, width, height, params (refined or estimated ones if so)",
        },
        "camera_source": {"type": "string", "enum": ["given", "exif", "default-fov", "refined", "estimated"]},
        "camera_rule": {"type": "string"},
        "camera_mode": {"type": "string", "enum": list(CAMERA_MODES)},
        "focal_length": {**_OPT_NUM, "description": "focal length of the camera used (pixels)"},
        "position_uncertainty": {
            **_OPT_NUM,
            "description": "1 sigma of the camera centre along its worst-determined axis (map units)",
        },
        "rotation_uncertainty_deg": {**_OPT_NUM, "description": "1 sigma of the rotation, worst axis (degrees)"},
        "position_uncertainty_ratio": {**_OPT_NUM, "description": "position_uncertainty / median inlier depth"},
        "confidence": {
            **_OPT_NUM,
            "description": "calibrated probability that the pose is within (0.5 m, 5 deg); 0 without a pose",
        },
        "image_size": {"type": "array", "items": {"type": "integer"}},
        "num_keypoints": {"type": "integer"},
        "num_matches": {"type": "integer"},
        "num_correspondences": {"type": "integer"},
        "num_inliers": {"type": "integer"},
        "retrieved": {"type": "array", "items": {"type": "string"}},
        "matched": {"type": "array", "items": {"type": "string"}},
        "matcher": {"type": "string", "description": "the matcher whose matches gave the pose"},
        "cascade": {
            "type": "string",
            "enum": ["", "accepted", "escalated"],
            "description": "localization.cascade: the cheap matcher's pose accepted, or escalated to the map's matcher",
        },
        "cascade_matched": {"type": "array", "items": {"type": "string"}},
        "normalized": {
            "type": "string",
            "enum": ["", "clahe", "gamma"],
            "description": "what was done to the photo before extraction (normalize); empty: nothing",
        },
        "fused": {
            "type": "object",
            "additionalProperties": {"type": "integer"},
            "description": "feature fusion (semloc localize --fuse): the pose's RANSAC inliers per feature family",
        },
        "reranked": {
            "type": "array",
            "items": {"type": "string"},
            "description": "localization.rerank: the retrieved images in the cheap matcher's PnP-inlier order",
        },
        "timings": {"type": "object", "additionalProperties": _NUM},
        "reason": {"type": "string"},
        "inliers": {"type": "array", "items": {"type": "array", "items": _NUM}},
        "seed": {"type": "integer"},
        "map": {"type": "string"},
    },
}


@dataclass
class ServiceState:
    """What the lifespan creates; ``app.state.semloc``."""

    map: Any
    map_path: Path
    temp_dir: Path
    executor: ThreadPoolExecutor
    max_concurrent: int
    queue_size: int
    max_upload_bytes: int
    torch_threads: int
    started: float = field(default_factory=time.time)
    ready: bool = False
    admitted: int = 0  # localization requests between admission and response
    running: int = 0  # of those, the ones a worker thread is localizing
    localized: int = 0
    refused_busy: int = 0
    reference_names: frozenset[str] = frozenset()
    overview: dict | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)
    camera_mode: str | None = None  # None: the map's localization.camera_mode

    @property
    def capacity(self) -> int:
        return self.max_concurrent + self.queue_size


def _error(status: int, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"detail": message}, status_code=status, headers=headers)


def _lifespan(
    map_path: Path,
    load: MapLoader,
    max_concurrent: int,
    queue_size: int,
    max_upload_bytes: int,
    torch_threads: int | None,
    temp_parent: str | Path | None,
    camera_mode: str | None,
) -> Callable[[FastAPI], Any]:
    """The app's lifespan: a private temporary area, the thread plan, the map loaded once, the worker pool."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if temp_parent is not None:
            Path(temp_parent).mkdir(parents=True, exist_ok=True)
        temp_dir = Path(tempfile.mkdtemp(prefix="semloc-serve-", dir=temp_parent))
        executor: ThreadPoolExecutor | None = None
        _route_colmap_logs(temp_dir)
        try:
            threads = plan_threads(max_concurrent, torch_threads)
            _set_threads(threads)
            t0 = time.perf_counter()
            the_map = await run_in_threadpool(load, map_path)
            logger.info(
                "map %s ready in %.1f s (torch threads per localization: %d)",
                map_path,
                time.perf_counter() - t0,
                threads,
            )
            executor = ThreadPoolExecutor(max_workers=max_concurrent, thread_name_prefix="semloc-localize")
            state = ServiceState(
                map=the_map,
                map_path=map_path,
                temp_dir=temp_dir,
                executor=executor,
                max_concurrent=max_concurrent,
                queue_size=queue_size,
                max_upload_bytes=max_upload_bytes,
                torch_threads=threads,
                reference_names=frozenset(str(c[0]) for c in the_map.reference_cameras()),
                camera_mode=camera_mode,
            )
            state.ready = True
            app.state.semloc = state
            logger.info("ready: temporary area %s", temp_dir)
            yield
            state.ready = False
            logger.info("shutting down: waiting for %d running localization(s)", state.running)
        finally:
            if executor is not None:
                executor.shutdown(wait=True, cancel_futures=True)
            shutil.rmtree(temp_dir, ignore_errors=True)
            logger.info("temporary area %s removed", temp_dir)

    return lifespan


def _add_error_handlers(app: FastAPI) -> None:
    """Upload errors and request-validation errors as one-line ``detail`` JSON."""

    @app.exception_handler(UploadError)
    async def _upload_error(request: Request, err: UploadError) -> JSONResponse:
        return _error(err.status, str(err))

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, err: RequestValidationError) -> JSONResponse:
        parts = []
        for e in err.errors():
            where = ".".join(str(x) for x in e.get("loc", ()) if x not in ("query", "body"))
            parts.append(f"{where}: {e.get('msg', 'invalid')}" if where else str(e.get("msg", "invalid")))
        return _error(422, "; ".join(parts) or "invalid request")


def _state_of(request: Request) -> ServiceState:
    return request.app.state.semloc


def _add_status_routes(app: FastAPI) -> None:
    """``/health`` and the read-only map endpoints."""

    @app.get("/health", summary="Ready state and load")
    async def health(request: Request) -> JSONResponse:
        state: ServiceState | None = getattr(request.app.state, "semloc", None)
        if state is None or not state.ready:
            return JSONResponse({"status": "starting" if state is None else "stopping"}, status_code=503)
        return JSONResponse(
            {
                "status": "ready",
                "semloc_version": __version__,
                "map": str(state.map_path),
                "running": state.running,
                "queued": state.admitted - state.running,
                "max_concurrent": state.max_concurrent,
                "queue_size": state.queue_size,
                "max_upload_bytes": state.max_upload_bytes,
                "torch_threads": state.torch_threads,
                "localized": state.localized,
                "refused_busy": state.refused_busy,
                "uptime_s": round(time.time() - state.started, 1),
            }
        )

    @app.get("/map", summary="The map's manifest")
    async def manifest(request: Request) -> JSONResponse:
        return JSONResponse(json_safe(_state_of(request).map.manifest))

    @app.get("/map/overview", summary="Top-down plot data: projected points, reference cameras, basis")
    async def overview(request: Request) -> JSONResponse:
        state = _state_of(request)
        if state.overview is None:
            the_map = state.map
            state.overview = await run_in_threadpool(
                lambda: map_overview(the_map.reference_cameras(), the_map.points_xyz())
            )
        return JSONResponse(state.overview)

    @app.get("/map/thumbnail", summary="A reference image of the map, downscaled (JPEG)")
    async def thumbnail(request: Request, name: str) -> Response:
        state = _state_of(request)
        # only names of the map's reference images, looked up by the map: a name is never used as a path
        path = state.map.thumbnail(name) if name in state.reference_names else None
        if path is None:
            return _error(404, f"no reference image named {name!r} in the map")
        return FileResponse(path, media_type="image/jpeg", headers={"Cache-Control": "max-age=3600"})


#: the OpenAPI description of ``POST /localize``'s multipart body and answers
LOCALIZE_OPENAPI: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": [IMAGE_FIELD],
                    "properties": {
                        IMAGE_FIELD: {"type": "string", "format": "binary", "description": "the photo"},
                        "intrinsics": {
                            "type": "string",
                            "description": 'JSON {"model": "PINHOLE", "width": W, "height": H, "params": [...]}',
                        },
                        "name": {"type": "string", "description": "name for the record (default: file name)"},
                        "camera": {
                            "type": "string",
                            "enum": list(CAMERA_MODES),
                            "description": "without intrinsics: fixed (EXIF / default field of view as is), "
                            "refine (refine the focal length and a radial term), estimate (as refine; "
                            "without EXIF the focal length is estimated); default: the server's",
                        },
                        "picture": {
                            "type": "string",
                            "enum": ["1", "true", "yes", "0", "false", "no"],
                            "description": "1: add 'picture', the result drawn by semloc.viz.plot_localization "
                            "(the photo with its inlier keypoints beside the retrieved references) as a PNG data URL",
                        },
                        "normalize": {
                            "type": "string",
                            "enum": list(NORMALIZE_METHODS),
                            "description": "what is done to the photo before extraction: none, clahe (local "
                            "contrast), gamma (brighten), auto (clahe on dark or low-contrast photos); default: the "
                            "map's normalize.method; the record's 'normalized' says what was done",
                        },
                    },
                }
            }
        },
    },
    "responses": {
        "200": {
            "description": "the localization record (success may be false, with a reason)",
            "content": {"application/json": {"schema": RECORD_SCHEMA}},
        },
        "413": {"description": "upload larger than the limit"},
        "415": {"description": "not a multipart body or not an image"},
        "422": {"description": "missing field, bad intrinsics, undecodable/truncated/too small image"},
        "503": {"description": "all workers and queue slots busy; retry later"},
    },
}


def _add_localize_route(app: FastAPI) -> None:
    """``POST /localize``: admit or refuse at once, stream the upload, localize in the worker pool."""

    @app.post(
        "/localize",
        summary="Localize one photo",
        openapi_extra=LOCALIZE_OPENAPI,
    )
    async def localize(request: Request) -> JSONResponse:
        state = _state_of(request)
        if not state.ready:
            return _error(503, "the service is shutting down")
        if state.admitted >= state.capacity:
            state.refused_busy += 1
            return _error(
                503,
                f"busy: {state.admitted} localization(s) running or queued (limit {state.capacity}); retry later",
                headers={"Retry-After": "1"},
            )
        state.admitted += 1
        t_admit = time.perf_counter()
        try:
            upload = await read_multipart(
                {k.lower(): v for k, v in request.headers.items()},
                request.stream(),
                state.temp_dir,
                state.max_upload_bytes,
            )
            try:
                assert upload.image_path is not None
                name = (upload.fields.get("name") or "").strip()[:200] or upload.filename
                intrinsics = intrinsics_field(upload.fields.get("intrinsics"))
                mode = parse_camera_mode(upload.fields.get("camera")) or state.camera_mode
                picture = picture_field(upload.fields.get("picture"))
                normalize = parse_normalize(upload.fields.get("normalize"))
                await run_in_threadpool(check_image, upload.image_path, name)
                loop = asyncio.get_running_loop()
                t_queued = time.perf_counter()
                record, t_started = await loop.run_in_executor(
                    state.executor,
                    _localize_job,
                    state,
                    upload.image_path,
                    intrinsics,
                    name,
                    mode,
                    picture,
                    normalize,
                )
            finally:
                discard(upload)
        finally:
            state.admitted -= 1
        state.localized += 1
        t_done = time.perf_counter()
        timing = (
            f"upload;dur={1000 * (t_queued - t_admit):.1f}, queue;dur={1000 * (t_started - t_queued):.1f}, "
            f"localize;dur={1000 * (t_done - t_started):.1f}"
        )
        return JSONResponse(record, headers={"Server-Timing": timing})


def create_app(
    map_path: str | Path,
    *,
    max_upload_bytes: int = DEFAULT_MAX_UPLOAD_BYTES,
    max_concurrent: int = DEFAULT_MAX_CONCURRENT,
    queue_size: int = DEFAULT_QUEUE_SIZE,
    torch_threads: int | None = None,
    temp_parent: str | Path | None = None,
    loader: MapLoader | None = None,
    camera_mode: str | None = None,
) -> FastAPI:
    """The service app for the map at ``map_path`` (loaded at start-up by ``loader``, default ``Map.load``).

    ``max_concurrent`` localizations run at once in worker threads (each with ``torch_threads``
    torch threads, default: the cores divided by ``max_concurrent``); ``queue_size`` more may wait;
    the temporary area is a fresh folder under ``temp_parent`` (default: the system temp folder).
    ``camera_mode`` (fixed | refine | estimate) is the default for photos without intrinsics
    (default: the map's ``localization.camera_mode``); a request's ``camera`` form field overrides it.
    """
    if camera_mode is not None and camera_mode not in CAMERA_MODES:
        raise SemlocError(f"camera_mode must be one of {', '.join(CAMERA_MODES)} (got {camera_mode!r})")
    if max_upload_bytes < 1:
        raise SemlocError(f"max_upload_bytes must be positive (got {max_upload_bytes})")
    if max_concurrent < 1:
        raise SemlocError(f"max_concurrent must be at least 1 (got {max_concurrent})")
    if queue_size < 0:
        raise SemlocError(f"queue_size must be 0 or more (got {queue_size})")
    map_path = Path(map_path)
    load = loader or _default_loader

    app = FastAPI(
        title="semloc localization service",
        version=__version__,
        description=(
            "Localize a photo against a semloc map: `POST /localize` with a multipart `image` (and an optional "
            "`intrinsics` JSON object) returns the pose record that `semloc localize` writes."
        ),
        lifespan=_lifespan(
            map_path, load, max_concurrent, queue_size, max_upload_bytes, torch_threads, temp_parent, camera_mode
        ),
        docs_url=None,
        redoc_url=None,
    )
    _add_error_handlers(app)
    app.add_middleware(SecurityHeaders)
    _add_status_routes(app)
    _add_localize_route(app)

    @app.get("/", include_in_schema=False)
    async def index() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html", media_type="text/html")

    register_viz_routes(app)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    _mount_docs(app)
    return app


class SecurityHeaders:
    """ASGI middleware: every response gets the Content-Security-Policy (only this server's resources)
    and ``X-Content-Type-Options: nosniff``. Pure ASGI, so request bodies keep streaming."""

    def __init__(self, app: Any):
        self.app = app

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message: dict) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                names = {k.lower() for k, _ in headers}
                if b"content-security-policy" not in names:
                    headers.append((b"content-security-policy", CONTENT_SECURITY_POLICY.encode()))
                if b"x-content-type-options" not in names:
                    headers.append((b"x-content-type-options", b"nosniff"))
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_headers)


def _localize_job(
    state: ServiceState,
    path: Path,
    intrinsics: dict | None,
    name: str,
    camera_mode: str | None = None,
    picture: bool = False,
    normalize: str | None = None,
) -> tuple[dict, float]:
    """Runs in a worker thread: one localization (and its picture, drawn while the upload still
    exists); SemlocError (bad input) becomes a 422."""
    t_started = time.perf_counter()
    with state.lock:
        state.running += 1
    try:
        try:
            result = state.map.localize(
                path, intrinsics=intrinsics, name=name, camera_mode=camera_mode, normalize=normalize
            )
        except UploadError:
            raise
        except SemlocError as err:
            raise UploadError(422, str(err)) from err
        record = json_safe(result.to_dict())
        if picture:
            record["picture"] = localization_picture(result, path, state.map)
    finally:
        with state.lock:
            state.running -= 1
    return record, t_started


def _route_colmap_logs(temp_dir: Path) -> None:
    """Send pycolmap's glog files into the service's temp area (localization itself writes no file;
    uploads are written there by the service)."""
    pycolmap.logging.log_dir = str(temp_dir)


def _set_threads(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)
    try:
        import cv2

        cv2.setNumThreads(1)  # the workers already use the cores; OpenCV's own pool would oversubscribe
    except ImportError:  # pragma: no cover
        pass


def _mount_docs(app: FastAPI) -> None:
    """Swagger UI at /docs from the swagger-ui-bundle-v2 package (no CDN); a plain page without it."""
    try:
        from swagger_ui_bundle import swagger_ui_path  # type: ignore[import-untyped]  # ships no py.typed/stubs
    except ImportError:
        swagger_ui_path = None

    if swagger_ui_path is not None:
        app.mount("/docs-assets", StaticFiles(directory=str(swagger_ui_path)), name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    async def docs() -> HTMLResponse:
        if swagger_ui_path is None:
            return HTMLResponse(
                "<!doctype html><title>semloc API</title><p>Swagger UI is not installed "
                "(pip install 'semloc[service]'); the OpenAPI schema is at <a href='/openapi.json'>/openapi.json</a>.</p>"
            )
        return get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=f"{app.title} — API",
            swagger_js_url="/docs-assets/swagger-ui-bundle.js",
            swagger_css_url="/docs-assets/swagger-ui.css",
            swagger_favicon_url="/docs-assets/favicon-32x32.png",
            swagger_ui_parameters={"validatorUrl": None},
        )
