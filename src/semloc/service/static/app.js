// semloc web page: upload a photo to POST /localize and show the record. Talks only to this server.
"use strict";

const $ = (id) => document.getElementById(id);
const SVG_NS = "http://www.w3.org/2000/svg";
const state = { overview: null, record: null, bitmap: null, busy: false };

function fmtVec(v, digits = 6) {
  if (!Array.isArray(v)) return "–";
  return v.map((x) => (x === null || x === undefined ? "nan" : Number(x).toFixed(digits))).join(", ");
}

function setField(id, text, value) {
  const el = $(id);
  el.textContent = text;
  if (value !== undefined) el.dataset.value = JSON.stringify(value);
  else delete el.dataset.value;
}

function setStatus(text, kind) {
  const el = $("status");
  el.textContent = text;
  el.dataset.state = kind;
}

// -- map summary and top-down plot --------------------------------------------------------------
async function loadMap() {
  try {
    const [mapRes, ovRes] = await Promise.all([fetch("/map"), fetch("/map/overview")]);
    const manifest = await mapRes.json();
    const name = manifest.name || manifest.map_name || (manifest.path || "").split("/").pop() || "map";
    $("map-name").textContent = name;
    const parts = [];
    const images = manifest.num_images ?? manifest.image_count;
    const points = manifest.num_points3D ?? manifest.num_points;
    if (images !== undefined) parts.push(`${images} reference images`);
    if (points !== undefined) parts.push(`${points} points`);
    const f = manifest.features;
    if (f && f.model) parts.push(`${f.model}${f.variant ? " " + f.variant : ""} features`);
    if (manifest.gauge === "free") parts.push("scale and gauge free (SfM)");
    $("map-summary").textContent = parts.join(", ") || "loaded";
    state.overview = await ovRes.json();
    drawPlot();
  } catch (err) {
    $("map-summary").textContent = `could not load the map: ${err}`;
  }
}

function svgEl(tag, attrs) {
  const el = document.createElementNS(SVG_NS, tag);
  for (const [k, v] of Object.entries(attrs)) el.setAttribute(k, v);
  return el;
}

function project(basis, xyz) {
  const d = [xyz[0] - basis.origin[0], xyz[1] - basis.origin[1], xyz[2] - basis.origin[2]];
  const dot = (a) => a[0] * d[0] + a[1] * d[1] + a[2] * d[2];
  return [dot(basis.right), dot(basis.forward)];
}

function viewDirection(qvec) {
  // third row of the world->camera rotation: the camera's optical axis in world coordinates
  const [w, x, y, z] = qvec;
  return [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)];
}

function niceLength(span) {
  const raw = span / 5;
  const p = Math.pow(10, Math.floor(Math.log10(raw)));
  for (const m of [1, 2, 5, 10]) if (m * p >= raw) return m * p;
  return 10 * p;
}

function drawPlot() {
  const ov = state.overview;
  const svg = $("map-plot");
  svg.replaceChildren();
  if (!ov) return;
  const W = 500, H = 500, M = 24;
  let [x0, y0] = ov.bounds.min;
  let [x1, y1] = ov.bounds.max;
  let newXY = null, newDir = null;
  const rec = state.record;
  if (rec && rec.success && Array.isArray(rec.center)) {
    newXY = project(ov.basis, rec.center);
    const v = viewDirection(rec.qvec);
    const dx = v[0] * ov.basis.right[0] + v[1] * ov.basis.right[1] + v[2] * ov.basis.right[2];
    const dy = v[0] * ov.basis.forward[0] + v[1] * ov.basis.forward[1] + v[2] * ov.basis.forward[2];
    const n = Math.hypot(dx, dy) || 1;
    newDir = [dx / n, dy / n];
    x0 = Math.min(x0, newXY[0]); x1 = Math.max(x1, newXY[0]);
    y0 = Math.min(y0, newXY[1]); y1 = Math.max(y1, newXY[1]);
  }
  const span = Math.max(x1 - x0, y1 - y0, 1e-6);
  const s = (W - 2 * M) / span;
  const ox = M + ((W - 2 * M) - (x1 - x0) * s) / 2, oy = M + ((H - 2 * M) - (y1 - y0) * s) / 2;
  const X = (x) => ox + (x - x0) * s;
  const Y = (y) => H - oy - (y - y0) * s;
  const arrow = span * 0.06;

  const pts = svgEl("g", { id: "plot-points" });
  for (const [x, y] of ov.points) {
    if (x < x0 || x > x1 || y < y0 || y > y1) continue;
    pts.appendChild(svgEl("circle", { cx: X(x).toFixed(1), cy: Y(y).toFixed(1), r: 1.1, class: "pt" }));
  }
  svg.appendChild(pts);

  const retrieved = new Set((rec && rec.retrieved) || []);
  const cams = svgEl("g", { id: "plot-references" });
  for (const cam of ov.cameras) {
    const [x, y] = cam.xy;
    const [hx, hy] = cam.heading;
    cams.appendChild(svgEl("line", { x1: X(x), y1: Y(y), x2: X(x + hx * arrow), y2: Y(y + hy * arrow), class: "ref-dir" }));
    const c = svgEl("circle", { cx: X(x), cy: Y(y), r: 4, class: retrieved.has(cam.name) ? "ref hit" : "ref" });
    const title = svgEl("title", {});
    title.textContent = cam.name;
    c.appendChild(title);
    cams.appendChild(c);
  }
  svg.appendChild(cams);

  if (newXY) {
    const sigma = Number(rec.position_uncertainty);
    if (rec.position_uncertainty !== null && Number.isFinite(sigma) && sigma > 0) {
      // two standard deviations (worst axis) around the camera centre; at least the marker's size
      const u = svgEl("g", { id: "plot-new-uncertainty" });
      u.appendChild(svgEl("circle", { cx: X(newXY[0]), cy: Y(newXY[1]), r: Math.max(2 * sigma * s, 9).toFixed(1), class: "new-sigma" }));
      svg.appendChild(u);
    }
    const g = svgEl("g", { id: "plot-new-camera" });
    g.appendChild(svgEl("line", {
      x1: X(newXY[0]), y1: Y(newXY[1]),
      x2: X(newXY[0] + newDir[0] * arrow * 1.6), y2: Y(newXY[1] + newDir[1] * arrow * 1.6), class: "new-dir",
    }));
    g.appendChild(svgEl("circle", { cx: X(newXY[0]), cy: Y(newXY[1]), r: 7, class: "new" }));
    svg.appendChild(g);
  }

  const len = niceLength(span);
  svg.appendChild(svgEl("line", { x1: M, y1: H - 10, x2: M + len * s, y2: H - 10, class: "scale" }));
  const label = svgEl("text", { x: M + len * s + 6, y: H - 6 });
  label.textContent = `${len} map units`;
  svg.appendChild(label);
}

// -- photo with inlier keypoints ----------------------------------------------------------------
function drawPhoto() {
  const canvas = $("photo");
  const ctx = canvas.getContext("2d");
  const bmp = state.bitmap;
  if (!bmp) return;
  const maxW = 1280;
  const scale = Math.min(1, maxW / bmp.width);
  canvas.width = Math.round(bmp.width * scale);
  canvas.height = Math.round(bmp.height * scale);
  ctx.drawImage(bmp, 0, 0, canvas.width, canvas.height);
  const rec = state.record;
  if (!rec) return;
  const kps = rec.inliers || [];
  const camW = (rec.camera && rec.camera.width) || bmp.width;
  const k = canvas.width / camW;
  ctx.lineWidth = Math.max(1.5, canvas.width / 500);
  ctx.strokeStyle = "#39ff14";
  ctx.fillStyle = "rgba(57, 255, 20, 0.35)";
  const r = Math.max(3, canvas.width / 200);
  for (const [x, y] of kps) {
    ctx.beginPath();
    ctx.arc((x + 0.5) * k, (y + 0.5) * k, r, 0, 2 * Math.PI);
    ctx.fill();
    ctx.stroke();
  }
  canvas.dataset.keypoints = String(kps.length);
}

// -- the record ---------------------------------------------------------------------------------
function showRecord(rec) {
  state.record = rec;
  setField("name", rec.name || "–");
  const ok = $("success");
  ok.textContent = rec.success ? "yes" : "no";
  ok.className = rec.success ? "yes" : "no";
  setField("qvec", fmtVec(rec.qvec), rec.qvec);
  setField("tvec", fmtVec(rec.tvec), rec.tvec);
  setField("center", fmtVec(rec.center), rec.center);
  setField("inliers", String(rec.num_inliers ?? "–"), rec.num_inliers);
  setField("matches", String(rec.num_matches ?? "–"), rec.num_matches);
  const cam = rec.camera || {};
  const src = rec.camera_source ? ` (from ${rec.camera_source})` : "";
  const params = (cam.params || []).map((p) => String(Number(Number(p).toPrecision(6)))).join(", ");
  setField("camera", cam.model ? `${cam.model} ${cam.width}×${cam.height} [${params}]${src}` : "–", cam);
  const focal = Number(rec.focal_length);
  const how = { estimated: "estimated", refined: "refined from EXIF", exif: "from EXIF", given: "given", "default-fov": "default field of view" };
  setField("focal", Number.isFinite(focal) && rec.focal_length !== null ? `${focal.toFixed(1)} px (${how[rec.camera_source] || rec.camera_source})` : "–", rec.focal_length);
  const pu = rec.position_uncertainty, ru = rec.rotation_uncertainty_deg;
  setField(
    "uncertainty",
    pu !== null && pu !== undefined && ru !== null && ru !== undefined
      ? `± ${Number(pu).toPrecision(3)} map units, ± ${Number(ru).toPrecision(3)}° (1 σ, worst axis)`
      : "–",
    pu,
  );
  setField("confidence", rec.confidence !== null && rec.confidence !== undefined ? `${(100 * Number(rec.confidence)).toFixed(0)} %` : "–", rec.confidence);
  setField("reason", rec.reason || "–");
  const t = rec.timings || {};
  setField("timings", Object.entries(t).map(([k, v]) => `${k} ${(Number(v) * 1000).toFixed(0)} ms`).join(", ") || "–", t);

  const box = $("retrieved");
  box.replaceChildren();
  for (const name of rec.retrieved || []) {
    const fig = document.createElement("figure");
    const img = document.createElement("img");
    img.src = `/map/thumbnail?name=${encodeURIComponent(name)}`;
    img.alt = name;
    img.loading = "lazy";
    const cap = document.createElement("figcaption");
    cap.textContent = name;
    fig.append(img, cap);
    box.appendChild(fig);
  }
  if (!box.children.length) box.innerHTML = '<p class="hint">none</p>';
  showPicture(rec.picture);
  drawPhoto();
  drawPlot();
}

// the service's semloc.viz drawing of the result (POST /localize with picture=1)
function showPicture(url) {
  const img = $("result-picture");
  const hint = $("result-picture-hint");
  if (url) {
    img.src = url;
    img.alt = "the photo with its inlier keypoints beside the retrieved references";
    img.hidden = false;
    hint.textContent = "";
  } else {
    img.removeAttribute("src");
    img.hidden = true;
    hint.textContent = "–";
  }
}

function clearRecord() {
  for (const id of ["name", "qvec", "tvec", "center", "inliers", "matches", "camera", "focal", "uncertainty", "confidence", "reason", "timings"]) setField(id, "–");
  $("success").textContent = "–";
  $("success").className = "";
  showPicture(null);
}

async function localize(file) {
  if (state.busy) return;
  state.busy = true;
  state.record = null;
  clearRecord();
  setStatus(`Localizing ${file.name} …`, "busy");
  try {
    try {
      state.bitmap = await createImageBitmap(file, { imageOrientation: "from-image" });
    } catch (e) {
      state.bitmap = null;
    }
    drawPhoto();
    const form = new FormData();
    form.append("image", file, file.name);
    const intr = $("intrinsics").value.trim();
    if (intr) form.append("intrinsics", intr);
    const mode = $("camera-mode").value;
    if (mode) form.append("camera", mode);
    const normalize = $("normalize").value;
    if (normalize) form.append("normalize", normalize);
    form.append("picture", "1");
    const t0 = performance.now();
    const res = await fetch("/localize", { method: "POST", body: form });
    const body = await res.json().catch(() => ({ detail: res.statusText }));
    if (!res.ok) {
      setStatus(`Error ${res.status}: ${body.detail}`, "error");
      return;
    }
    showRecord(body);
    const secs = ((performance.now() - t0) / 1000).toFixed(1);
    setStatus(body.success ? `Localized in ${secs} s.` : `Not localized (${body.reason || "no pose"}).`, body.success ? "done" : "error");
  } catch (err) {
    setStatus(`Request failed: ${err}`, "error");
  } finally {
    state.busy = false;
  }
}

function setupInput() {
  const input = $("file-input");
  input.addEventListener("change", () => {
    if (input.files && input.files[0]) localize(input.files[0]);
  });
  const zone = $("drop-zone");
  for (const ev of ["dragenter", "dragover"]) {
    zone.addEventListener(ev, (e) => { e.preventDefault(); zone.classList.add("over"); });
  }
  for (const ev of ["dragleave", "drop"]) {
    zone.addEventListener(ev, (e) => { e.preventDefault(); zone.classList.remove("over"); });
  }
  zone.addEventListener("drop", (e) => {
    const f = e.dataTransfer && e.dataTransfer.files && e.dataTransfer.files[0];
    if (f) localize(f);
  });
  // a photo dropped outside the zone must not make the browser navigate away
  window.addEventListener("dragover", (e) => e.preventDefault());
  window.addEventListener("drop", (e) => e.preventDefault());
}

function setupTopdown() {
  // drawn by the server on first opening (GET /map/topdown.png), not at page load
  const box = $("topdown-box");
  box.addEventListener("toggle", () => {
    const img = $("map-topdown");
    if (box.open && !img.getAttribute("src")) img.src = "/map/topdown.png";
  });
}

setupInput();
setupTopdown();
loadMap();
