"""An interactive 3D view of a map as one offline HTML file: a small canvas viewer written for semloc.

The file holds the data (points with their colours, camera frustums, localized queries) as inline
JSON and a few hundred lines of plain JavaScript drawing it on a 2D canvas: no library, no CDN, no
network request, so it opens from disk, in a mail attachment or on an air-gapped machine. Drag to
orbit, shift-drag (or right-drag) to pan, the wheel to zoom, ``t`` for the top-down view, ``r`` to
reset; the camera under the pointer is named. Coordinates are the top-down plot's ground frame
(:func:`semloc.viz.maps.ground_basis`): x right, y forward, z up, centred on the cameras.
"""

from __future__ import annotations

import html
import json
from pathlib import Path
from typing import Any

import numpy as np

from semloc.viz.common import CAMERA, QUERY
from semloc.viz.maps import POINTS_SEED, CameraView, ground_basis, map_geometry, query_cameras, subsample

#: the most map points written into the page (a fixed-seed random subset beyond that)
MAX_HTML_POINTS = 30000
#: the id of the inline JSON block (tests and scripts read the data back from it)
DATA_ID = "semloc-map-data"


def _frustum(cam: CameraView, depth: float, to_frame: Any) -> list[list[float]]:
    """The four image corners of ``cam`` at ``depth`` in front of it, in the viewer's frame."""
    w, h, f = float(cam.width), float(cam.height), float(cam.focal) or 1.0
    corners = np.array([[-w / 2, -h / 2, f], [w / 2, -h / 2, f], [w / 2, h / 2, f], [-w / 2, h / 2, f]]) / f * depth
    world = corners @ np.asarray(cam.R, np.float64) + np.asarray(cam.center, np.float64)  # R^T x + c
    return to_frame(world).round(4).tolist()


def map_view_data(source: Any, query: Any = None, max_points: int = MAX_HTML_POINTS, seed: int = POINTS_SEED) -> dict:
    """What the page draws, as JSON-ready data (see the module doc for the frame)."""
    geo = map_geometry(source)
    queries = query_cameras(query)
    right, forward, up = ground_basis([c.R for c in geo.cameras], geo.points)
    centres = np.array([c.center for c in geo.cameras]).reshape(-1, 3)
    origin = centres.mean(axis=0) if len(centres) else (geo.points.mean(axis=0) if len(geo.points) else np.zeros(3))
    basis = np.stack([right, forward, up])

    def to_frame(xyz: np.ndarray) -> np.ndarray:
        return (np.asarray(xyz, np.float64).reshape(-1, 3) - origin) @ basis.T

    finite = np.flatnonzero(np.isfinite(geo.points).all(axis=1))
    keep = finite[subsample(len(finite), max_points, seed)]
    pts = to_frame(geo.points[keep])
    if geo.colors is not None and len(geo.colors):
        colors = np.asarray(geo.colors[keep], np.uint8)
    else:
        colors = np.full((len(keep), 3), 110, np.uint8)
    frame_cams = to_frame(centres)
    ext = [frame_cams]
    if len(pts):
        ext.append(np.percentile(pts, [2, 98], axis=0))
    both = np.concatenate([e for e in ext if len(e)]) if any(len(e) for e in ext) else np.zeros((1, 3))
    span = float(np.max(both.max(axis=0) - both.min(axis=0))) or 1.0
    target = (both.max(axis=0) + both.min(axis=0)) / 2
    depth = 0.07 * span

    def cams(views: list[CameraView]) -> list[dict[str, Any]]:
        return [
            {"name": v.name, "center": to_frame(v.center)[0].round(4).tolist(), "frustum": _frustum(v, depth, to_frame)}
            for v in views
        ]

    return {
        "basis": {k: v.round(6).tolist() for k, v in zip(("right", "forward", "up"), basis)}
        | {"origin": origin.round(6).tolist()},
        "span": round(span, 4),
        "target": target.round(4).tolist(),
        "num_points": int(len(geo.points)),
        "points_seed": seed,
        "points": pts.round(4).reshape(-1).tolist(),
        "colors": colors.reshape(-1).tolist(),
        "cameras": cams(geo.cameras),
        "queries": cams(queries),
        "camera_color": list(CAMERA),
        "query_color": list(QUERY),
    }


def map_html(
    source: Any,
    path: str | Path | None = None,
    *,
    query: Any = None,
    title: str = "semloc map",
    max_points: int = MAX_HTML_POINTS,
    seed: int = POINTS_SEED,
) -> str:
    """The interactive 3D view of a map (a ``Map``, ``ReferenceModel``, map or model folder, see
    :func:`semloc.viz.maps.map_geometry`) as one self-contained HTML page; written to ``path`` when
    given. ``query``: localized queries to show in red (see :func:`semloc.viz.maps.query_cameras`)."""
    data = map_view_data(source, query, max_points, seed)
    blob = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    n_pts = len(data["points"]) // 3
    caption = (
        f"{len(data['cameras'])} cameras, {n_pts} of {data['num_points']} points"
        + (f", {len(data['queries'])} localized" if data["queries"] else "")
        + " · drag: orbit · shift-drag: pan · wheel: zoom · t: top-down · r: reset"
    )
    page = (
        _PAGE.replace("@TITLE@", html.escape(title))
        .replace("@CAPTION@", html.escape(caption))
        .replace("@DATA_ID@", DATA_ID)
        .replace("@DATA@", blob)
    )
    if path is not None:
        out = Path(path)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(page, encoding="utf-8")
    return page


_PAGE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>@TITLE@</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>
html, body { margin: 0; height: 100%; background: #fafafa; font: 13px sans-serif; overflow: hidden; }
#bar { position: absolute; left: 8px; top: 6px; color: #333; background: rgba(255,255,255,.85); padding: 3px 6px; }
#tip { position: absolute; pointer-events: none; background: #222; color: #fff; padding: 2px 5px; display: none; }
canvas { display: block; width: 100%; height: 100%; cursor: grab; }
</style></head><body>
<div id="bar"><b>@TITLE@</b> · @CAPTION@</div><div id="tip"></div>
<canvas id="view"></canvas>
<script type="application/json" id="@DATA_ID@">@DATA@</script>
<script>
(function () {
  "use strict";
  var data = JSON.parse(document.getElementById("@DATA_ID@").textContent);
  var canvas = document.getElementById("view"), ctx = canvas.getContext("2d");
  var tip = document.getElementById("tip");
  var P = data.points, C = data.colors, n = P.length / 3;
  var styles = new Array(n);
  for (var i = 0; i < n; i++) { styles[i] = "rgb(" + C[3 * i] + "," + C[3 * i + 1] + "," + C[3 * i + 2] + ")"; }
  var start = { yaw: 0.0, pitch: 0.6, zoom: 1.3, px: 0.0, py: 0.0 };
  var v = Object.assign({}, start);
  var radius = Math.max(data.span, 1e-6) * 0.75, W = 0, H = 0, dpr = 1, shown = [];
  function rgb(c) { return "rgb(" + c[0] + "," + c[1] + "," + c[2] + ")"; }
  function resize() {
    dpr = window.devicePixelRatio || 1; W = canvas.clientWidth; H = canvas.clientHeight;
    canvas.width = Math.round(W * dpr); canvas.height = Math.round(H * dpr); draw();
  }
  // world frame (x right, y forward, z up) -> screen pixels and depth; null behind the eye
  function project(x, y, z) {
    x -= data.target[0]; y -= data.target[1]; z -= data.target[2];
    var cy = Math.cos(v.yaw), sy = Math.sin(v.yaw), cp = Math.cos(v.pitch), sp = Math.sin(v.pitch);
    var x1 = cy * x - sy * y, y1 = sy * x + cy * y;
    var d = cp * y1 - sp * z, u = sp * y1 + cp * z;
    var eye = 3.0 * radius, k = eye / (eye + d);
    if (eye + d < 0.05 * eye) { return null; }
    var s = v.zoom * Math.min(W, H) / (2.2 * radius) * k;
    return [W / 2 + v.px + x1 * s, H / 2 + v.py - u * s, d];
  }
  function frustum(cam, color, width) {
    var c = project(cam.center[0], cam.center[1], cam.center[2]);
    var q = cam.frustum.map(function (p) { return project(p[0], p[1], p[2]); });
    if (!c || q.some(function (p) { return !p; })) { return; }
    ctx.strokeStyle = color; ctx.lineWidth = width; ctx.beginPath();
    for (var j = 0; j < 4; j++) {
      ctx.moveTo(c[0], c[1]); ctx.lineTo(q[j][0], q[j][1]);
      ctx.moveTo(q[j][0], q[j][1]); ctx.lineTo(q[(j + 1) % 4][0], q[(j + 1) % 4][1]);
    }
    ctx.stroke();
    ctx.fillStyle = color; ctx.beginPath(); ctx.arc(c[0], c[1], width + 1.5, 0, 2 * Math.PI); ctx.fill();
    shown.push([c[0], c[1], cam.name]);
  }
  function draw() {
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, W, H);
    var order = [], proj = new Array(n);
    for (var i = 0; i < n; i++) {
      var p = project(P[3 * i], P[3 * i + 1], P[3 * i + 2]);
      if (p) { proj[i] = p; order.push(i); }
    }
    order.sort(function (a, b) { return proj[b][2] - proj[a][2]; });  // far to near
    for (var k = 0; k < order.length; k++) {
      var j = order[k]; ctx.fillStyle = styles[j]; ctx.fillRect(proj[j][0] - 1, proj[j][1] - 1, 2.2, 2.2);
    }
    shown = [];
    data.cameras.forEach(function (cam) { frustum(cam, rgb(data.camera_color), 1); });
    data.queries.forEach(function (cam) { frustum(cam, rgb(data.query_color), 2.5); });
  }
  var drag = null;
  canvas.addEventListener("contextmenu", function (e) { e.preventDefault(); });
  canvas.addEventListener("mousedown", function (e) {
    drag = { x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2 }; canvas.style.cursor = "grabbing";
  });
  window.addEventListener("mouseup", function () { drag = null; canvas.style.cursor = "grab"; });
  window.addEventListener("mousemove", function (e) {
    if (drag) {
      var dx = e.clientX - drag.x, dy = e.clientY - drag.y; drag.x = e.clientX; drag.y = e.clientY;
      if (drag.pan) { v.px += dx; v.py += dy; } else {
        v.yaw += dx * 0.008; v.pitch = Math.max(-1.5707, Math.min(1.5707, v.pitch + dy * 0.008));
      }
      draw(); tip.style.display = "none"; return;
    }
    var r = canvas.getBoundingClientRect(), mx = e.clientX - r.left, my = e.clientY - r.top, best = null, bd = 100;
    shown.forEach(function (s) { var d = (s[0] - mx) * (s[0] - mx) + (s[1] - my) * (s[1] - my); if (d < bd) { bd = d; best = s; } });
    if (best) {
      tip.textContent = best[2]; tip.style.left = (e.clientX + 12) + "px"; tip.style.top = (e.clientY + 8) + "px";
      tip.style.display = "block";
    } else { tip.style.display = "none"; }
  });
  canvas.addEventListener("wheel", function (e) {
    e.preventDefault(); v.zoom = Math.max(0.05, Math.min(200, v.zoom * Math.exp(-e.deltaY * 0.0015))); draw();
  }, { passive: false });
  window.addEventListener("keydown", function (e) {
    if (e.key === "r") { v = Object.assign({}, start); draw(); }
    if (e.key === "t") { v.yaw = 0; v.pitch = 1.5707; draw(); }
  });
  window.addEventListener("resize", resize);
  resize();
})();
</script></body></html>
"""
