"""`semloc serve` end to end: a real uvicorn (the CLI in a subprocess) on a free localhost port,
queried over HTTP with httpx, on a map of 11 of the 12 Lund door photos (tests/data/lund_door).

The held-out photo must localize within 0.1° and 1 % of the median camera spacing of the ground
truth; bad uploads get a 4xx with a one-line reason while the service keeps answering; a full queue
answers 503; SIGTERM/SIGINT stop the service with exit status 0 and remove its temporary area; and
a headless Chromium uploads the photo on the web page and shows the same pose as the API.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

httpx = pytest.importorskip("httpx")
pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")

LUND = Path(__file__).parent / "data" / "lund_door"
HOLD_OUT = "DSC_0006.JPG"
PHOTO = LUND / "images" / HOLD_OUT
UPLOAD_LIMIT_MB = 1
#: the test map's settings on top of the default preset (ALIKED-n16 + LightGlue)
MAP_OVERRIDES = ["features.max_keypoints=1024", "reference_pairs.num_pairs=5", "retrieval.num_loc=4"]
SRC = str(Path(__file__).resolve().parents[1] / "src")

pytestmark = pytest.mark.slow


# -- fixtures -------------------------------------------------------------------------------------


@pytest.fixture(scope="session")
def lund_dataset():
    from semloc.datasets.colmap import load_colmap

    return load_colmap(LUND / "images", LUND / "colmap")


@pytest.fixture(scope="session")
def lund_map(tmp_path_factory, lund_dataset) -> Path:
    """A map built once from the 11 Lund door photos other than HOLD_OUT: the default preset with
    MAP_OVERRIDES (fewer keypoints and pairs keep it within minutes on 2 cores; the held-out photo still
    localizes ~5x inside the tolerances).

    SEMLOC_SERVICE_TEST_MAP may name a map this fixture built before (to iterate on the service
    tests without rebuilding it: the build takes minutes on 2 cores)."""
    from semloc.map import build_map

    prebuilt = os.environ.get("SEMLOC_SERVICE_TEST_MAP")
    if prebuilt:
        manifest = json.loads((Path(prebuilt) / "manifest.json").read_text())
        assert manifest["num_images"] == 11, "SEMLOC_SERVICE_TEST_MAP must be a map without the held-out photo"
        return Path(prebuilt)

    refs = [r for r in lund_dataset.references if r.name != HOLD_OUT]
    assert len(refs) == 11
    out = tmp_path_factory.mktemp("service-map") / f"lund-without-{Path(HOLD_OUT).stem}"
    return build_map(LUND / "images", replace(lund_dataset, references=refs), out, overrides=MAP_OVERRIDES)


@pytest.fixture(scope="session")
def hold_out_intrinsics(lund_dataset) -> str:
    """The held-out photo's calibrated camera (from the COLMAP model) as the `intrinsics` JSON: its
    EXIF focal length is ~5 % off the calibration, too far for the 1 %-of-spacing check."""
    from semloc.map import camera_dict

    return json.dumps(camera_dict(lund_dataset.record(HOLD_OUT).camera))


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Server:
    proc: subprocess.Popen
    base: str
    temp_parent: Path  # the service's temporary area is created inside (--temp-dir)
    system_tmp: Path  # TMPDIR of the process: nothing may be written there
    log: Path

    def get(self, path: str, **kw) -> httpx.Response:
        return httpx.get(self.base + path, timeout=60, **kw)

    def post(self, path: str, **kw) -> httpx.Response:
        return httpx.post(self.base + path, timeout=300, **kw)

    def log_text(self) -> str:
        return self.log.read_text(errors="replace")

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 90) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(
                f"the service did not stop within {timeout} s of {sig!r}:\n{self.log_text()[-3000:]}"
            ) from None


def start_server(map_dir: Path, root: Path, *args: str) -> Server:
    """``semloc serve`` in a subprocess on a free port; returns once /health answers 200."""
    temp_parent, system_tmp = root / "service-temp", root / "system-tmp"
    temp_parent.mkdir(parents=True, exist_ok=True)
    system_tmp.mkdir(parents=True, exist_ok=True)
    log = root / "server.log"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "TMPDIR": str(system_tmp), "PYTHONPATH": SRC}
    for attempt in range(3):
        port = _free_port()
        cmd = [sys.executable, "-m", "semloc.cli", "serve", "--map", str(map_dir), "--port", str(port)]
        cmd += ["--temp-dir", str(temp_parent), *args]
        with open(log, "wb") as fh:
            proc = subprocess.Popen(cmd, env=env, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        server = Server(proc, f"http://127.0.0.1:{port}", temp_parent, system_tmp, log)
        deadline = time.time() + 300
        while time.time() < deadline and proc.poll() is None:
            try:
                if httpx.get(server.base + "/health", timeout=5).status_code == 200:
                    return server
            except httpx.TransportError:
                pass
            time.sleep(0.25)
        if proc.poll() is None:
            server.stop(signal.SIGKILL)
            raise AssertionError(f"semloc serve did not become ready:\n{server.log_text()[-3000:]}")
        if "address already in use" not in server.log_text().lower() or attempt == 2:
            raise AssertionError(f"semloc serve exited with {proc.returncode}:\n{server.log_text()[-3000:]}")
    raise AssertionError("unreachable")


@pytest.fixture(scope="module")
def server(lund_map, tmp_path_factory) -> Iterator[Server]:
    """One service for the API tests: 1 MiB upload limit, one worker and no queue (so a held request
    makes the next one 503)."""
    root = tmp_path_factory.mktemp("server")
    srv = start_server(lund_map, root, "--max-upload-mb", str(UPLOAD_LIMIT_MB), "--max-concurrent", "1", "--queue", "0")
    yield srv
    code = srv.stop()
    assert code == 0, srv.log_text()[-3000:]
    assert list(srv.temp_parent.iterdir()) == [], "the temporary area was not removed"
    assert list(srv.system_tmp.iterdir()) == [], (
        f"files written outside the temp area: {list(srv.system_tmp.iterdir())}"
    )


def _upload(path: Path | None = None, data: bytes | None = None, filename: str | None = None, **fields: str):
    content = data if data is not None else Path(path).read_bytes()  # type: ignore[arg-type]
    name = filename or (Path(path).name if path else "photo.jpg")
    return {"files": {"image": (name, content, "application/octet-stream")}, "data": fields}


def _assert_one_line_error(res: httpx.Response, status: int, *words: str) -> str:
    assert res.status_code == status, (res.status_code, res.text)
    detail = res.json()["detail"]
    assert isinstance(detail, str) and detail and "\n" not in detail, detail
    for w in words:
        assert w.lower() in detail.lower(), detail
    return detail


def _assert_healthy(srv: Server) -> None:
    res = srv.get("/health")
    assert res.status_code == 200 and res.json()["status"] == "ready", res.text


def _median_spacing(dataset) -> float:
    centres = np.array([r.pose.center for r in dataset.references])
    d = np.linalg.norm(centres[:, None] - centres[None], axis=2)
    np.fill_diagonal(d, np.inf)
    return float(np.median(d.min(axis=1)))


# -- the pose over HTTP ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def api_record(server, hold_out_intrinsics) -> dict:
    res = server.post("/localize", **_upload(PHOTO, intrinsics=hold_out_intrinsics))
    assert res.status_code == 200, res.text
    return res.json()


def test_localize_held_out_photo_over_http(api_record, lund_dataset, hold_out_intrinsics):
    from semloc.geometry import Pose, pose_error

    rec = api_record
    assert rec["name"] == HOLD_OUT and rec["success"], rec.get("reason")
    truth = lund_dataset.record(HOLD_OUT).pose
    dt, dr = pose_error(Pose.from_qt(rec["qvec"], rec["tvec"]), truth)
    spacing = _median_spacing(lund_dataset)
    assert dr < 0.1, f"rotation error {dr:.3f}°"
    assert dt < 0.01 * spacing, f"centre error {dt:.4f} vs 1 % of the median camera spacing {spacing:.3f}"
    assert np.allclose(rec["center"], Pose.from_qt(rec["qvec"], rec["tvec"]).center, atol=1e-6)
    assert rec["camera_source"] == "given" and rec["camera"] == json.loads(hold_out_intrinsics)
    assert rec["num_inliers"] >= 50 and len(rec["inliers"]) >= 50
    assert HOLD_OUT not in rec["retrieved"] and rec["retrieved"]


def test_service_record_is_the_cli_record(api_record, lund_map, hold_out_intrinsics, tmp_path):
    """`semloc localize --map` writes the same record (same seed, same pose) as POST /localize."""
    out = tmp_path / "results.jsonl"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": SRC}
    cmd = [sys.executable, "-m", "semloc.cli", "-q", "localize", "--map", str(lund_map), str(PHOTO)]
    cmd += ["--intrinsics", hold_out_intrinsics, "--output", str(out)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    cli = json.loads(out.read_text().splitlines()[0])
    assert set(cli) == set(api_record)
    for key in cli:
        if key == "timings":
            assert set(cli[key]) == set(api_record[key])
        elif key in ("qvec", "tvec", "center"):
            assert np.allclose(cli[key], api_record[key], atol=1e-9), key
        else:
            assert cli[key] == api_record[key], key


def test_localize_draws_the_result_with_semloc_viz_on_request(server, api_record, hold_out_intrinsics):
    """picture=1 adds the semloc.viz drawing of the same result (photo + inliers beside the references)."""
    import base64

    res = server.post("/localize", **_upload(PHOTO, intrinsics=hold_out_intrinsics, picture="1"))
    assert res.status_code == 200, res.text
    rec = res.json()
    assert np.allclose(rec["qvec"], api_record["qvec"], atol=1e-9) and rec["num_inliers"] == api_record["num_inliers"]
    head, _, data = rec.pop("picture").partition(",")
    assert head == "data:image/png;base64"
    pixels = np.asarray(Image.open(io.BytesIO(base64.b64decode(data))).convert("RGB"), np.float64)
    assert pixels.shape[1] > 2 * pixels.shape[0] > 300  # the photo beside its retrieved references
    assert pixels.std() > 20, "a blank picture"
    # the inlier keypoints are drawn in the viz inlier colour over the query panel (its left quarter)
    from semloc.viz.common import INLIER

    left = pixels[:, : pixels.shape[1] // 4]
    green = (np.abs(left - np.array(INLIER, np.float64)).sum(axis=2) < 60).sum()
    assert green > 50, green
    assert set(rec) == set(api_record)


def test_localize_normalizes_the_photo_on_request(server, api_record, hold_out_intrinsics):
    """The ``normalize`` form field: auto leaves a daylight photo as it is (the same record), clahe
    raises its contrast and says so."""
    auto = server.post("/localize", **_upload(PHOTO, intrinsics=hold_out_intrinsics, normalize="auto")).json()
    assert auto["normalized"] == "" and auto["qvec"] == api_record["qvec"]
    assert auto["num_inliers"] == api_record["num_inliers"]
    clahe = server.post("/localize", **_upload(PHOTO, intrinsics=hold_out_intrinsics, normalize="clahe")).json()
    assert clahe["normalized"] == "clahe" and clahe["success"], clahe.get("reason")


# -- the other endpoints --------------------------------------------------------------------------


def test_map_health_overview_and_thumbnails(server, lund_map):
    manifest = json.loads((lund_map / "manifest.json").read_text())
    assert server.get("/map").json() == manifest
    health = server.get("/health").json()
    assert health["status"] == "ready" and health["max_concurrent"] == 1 and health["queue_size"] == 0
    assert health["torch_threads"] == 1  # OMP_NUM_THREADS=1 caps the cores counted
    ov = server.get("/map/overview").json()
    names = sorted(c["name"] for c in ov["cameras"])
    assert names == sorted(n for n in (p.name for p in (LUND / "images").iterdir()) if n != HOLD_OUT)
    assert len(ov["points"]) == min(ov["num_points"], 4000) and ov["num_points"] == manifest["num_points3D"]
    # the top-down basis is orthonormal and its "up" is against the cameras' image-down direction
    b = {k: np.array(v) for k, v in ov["basis"].items() if k != "origin"}
    m = np.stack([b["right"], b["forward"], b["up"]])
    assert np.allclose(m @ m.T, np.eye(3), atol=1e-4)
    res = server.get("/map/thumbnail", params={"name": names[0]})
    assert res.status_code == 200 and res.headers["content-type"] == "image/jpeg" and res.content[:2] == b"\xff\xd8"
    for bad in (HOLD_OUT, "../manifest.json", "/etc/passwd", "thumbnails/" + names[0], "config.yaml"):
        res = server.get("/map/thumbnail", params={"name": bad})
        assert res.status_code == 404, (bad, res.status_code)
    _assert_healthy(server)


def test_docs_and_page_are_served_without_a_cdn(server):
    docs = server.get("/docs")
    assert docs.status_code == 200 and "swagger-ui" in docs.text
    assert "http://" not in docs.text and "https://" not in docs.text, "the docs page links outside the service"
    for asset in ("/docs-assets/swagger-ui-bundle.js", "/docs-assets/swagger-ui.css", "/openapi.json"):
        assert server.get(asset).status_code == 200, asset
    schema = server.get("/openapi.json").json()
    assert {"/localize", "/map", "/health"} <= set(schema["paths"])
    page = server.get("/")
    assert page.status_code == 200 and "default-src 'self'" in page.headers["content-security-policy"]
    for asset in ("/static/app.js", "/static/style.css"):
        body = server.get(asset).text
        assert "http://" not in body.replace("http://www.w3.org/2000/svg", "") and "https://" not in body, asset
    for ident in ('id="qvec"', 'id="tvec"', 'id="inliers"', 'id="photo"', 'id="map-plot"', 'id="retrieved"'):
        assert ident in page.text
    # the estimated focal length, the uncertainty and the confidence: on the page and in the response schema
    for ident in ('id="focal"', 'id="uncertainty"', 'id="confidence"', 'id="camera-mode"'):
        assert ident in page.text
    post = schema["paths"]["/localize"]["post"]
    record = post["responses"]["200"]["content"]["application/json"]["schema"]["properties"]
    new = {"focal_length", "position_uncertainty", "rotation_uncertainty_deg", "confidence", "camera_mode"}
    assert new <= set(record) and "estimated" in record["camera_source"]["enum"]
    form = post["requestBody"]["content"]["multipart/form-data"]["schema"]["properties"]
    assert form["camera"]["enum"] == ["fixed", "refine", "estimate"]
    assert form["normalize"]["enum"] == ["none", "clahe", "gamma", "auto"] and "normalized" in record
    assert 'id="normalize"' in page.text


# -- bad input ------------------------------------------------------------------------------------


def _truncated_jpeg() -> bytes:
    data = PHOTO.read_bytes()
    return data[: len(data) // 3]


def _one_pixel_png() -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (1, 1), (200, 10, 10)).save(buf, format="PNG")
    return buf.getvalue()


@pytest.mark.parametrize(
    "case, status, words",
    [
        ("text", 415, ["notes.txt", "not an image"]),
        ("truncated", 422, ["truncated.jpg"]),
        ("one-pixel", 422, ["1×1"]),
        ("oversized", 413, ["too large"]),
        ("oversized-chunked", 413, ["too large"]),
        ("missing-field", 422, ["missing", "image"]),
        ("not-multipart", 415, ["multipart"]),
        ("bad-intrinsics-json", 422, ["intrinsics", "JSON"]),
        ("wrong-intrinsics", 422, ["intrinsics"]),
        ("empty-file", 422, ["empty"]),
        ("bad-camera-mode", 422, ["camera", "estimate"]),
        ("bad-picture", 422, ["picture", "maybe"]),
        ("bad-normalize", 422, ["normalize", "histeq", "auto"]),
    ],
)
def test_bad_upload_gets_a_one_line_4xx_and_the_service_keeps_answering(server, case, status, words):
    photo = PHOTO.read_bytes()
    if case == "text":
        res = server.post("/localize", **_upload(data=b"just some notes\nnot a photo\n", filename="notes.txt"))
    elif case == "truncated":
        res = server.post("/localize", **_upload(data=_truncated_jpeg(), filename="truncated.jpg"))
    elif case == "one-pixel":
        res = server.post("/localize", **_upload(data=_one_pixel_png(), filename="dot.png"))
    elif case == "oversized":
        # a valid JPEG followed by junk: too large by its declared length already
        big = photo + b"\0" * (UPLOAD_LIMIT_MB * 1024 * 1024 + 1)
        res = server.post("/localize", **_upload(data=big, filename="big.jpg"))
    elif case == "oversized-chunked":
        # no Content-Length: the limit is enforced on the bytes streamed so far
        def body() -> Iterator[bytes]:
            yield b'--bnd\r\nContent-Disposition: form-data; name="image"; filename="big.jpg"\r\n\r\n'
            yield photo
            for _ in range(4 * UPLOAD_LIMIT_MB * 16):
                yield b"\0" * 65536
            yield b"\r\n--bnd--\r\n"

        res = server.post("/localize", content=body(), headers={"content-type": "multipart/form-data; boundary=bnd"})
    elif case == "missing-field":
        res = server.post("/localize", files={"photo": ("x.jpg", photo, "image/jpeg")})
    elif case == "not-multipart":
        res = server.post("/localize", content=photo, headers={"content-type": "image/jpeg"})
    elif case == "bad-camera-mode":
        res = server.post("/localize", **_upload(PHOTO, camera="guess"))
    elif case == "bad-normalize":
        res = server.post("/localize", **_upload(PHOTO, normalize="histeq"))
    elif case == "bad-picture":
        res = server.post("/localize", **_upload(PHOTO, picture="maybe"))
    elif case == "bad-intrinsics-json":
        res = server.post("/localize", **_upload(PHOTO, intrinsics="{model: PINHOLE"))
    elif case == "wrong-intrinsics":
        intr = {"model": "PINHOLE", "width": 10, "height": 10, "params": [10, 10, 5, 5]}
        res = server.post("/localize", **_upload(PHOTO, intrinsics=json.dumps(intr)))
    elif case == "empty-file":
        res = server.post("/localize", **_upload(data=b"", filename="empty.jpg"))
    else:
        raise AssertionError(case)
    _assert_one_line_error(res, status, *words)
    _assert_healthy(server)
    # nothing of a refused upload stays in the temporary area
    (area,) = list(server.temp_parent.iterdir())
    assert not list(area.glob("upload-*")), list(area.iterdir())


def test_full_queue_answers_503(server):
    """With one worker and no queue, a request whose upload is still streaming holds the only slot:
    the next request gets 503 at once; the held one then completes (a 1×1 image: answered 422
    without a localization, which keeps this test fast)."""
    held = _one_pixel_png()
    release = threading.Event()
    result: dict = {}

    def held_body() -> Iterator[bytes]:
        yield b'--bnd\r\nContent-Disposition: form-data; name="image"; filename="dot.png"\r\n\r\n'
        yield held[:20]
        release.wait(120)
        yield held[20:]
        yield b"\r\n--bnd--\r\n"

    def held_request() -> None:
        result["res"] = server.post(
            "/localize", content=held_body(), headers={"content-type": "multipart/form-data; boundary=bnd"}
        )

    thread = threading.Thread(target=held_request)
    thread.start()
    try:
        deadline = time.time() + 60
        while time.time() < deadline:
            health = server.get("/health").json()
            if health["running"] + health["queued"] == 1:
                break
            time.sleep(0.05)
        else:
            raise AssertionError("the held request was never admitted")
        busy = server.post("/localize", **_upload(PHOTO))
        _assert_one_line_error(busy, 503, "busy")
        assert busy.headers.get("retry-after") == "1"
        _assert_healthy(server)
    finally:
        release.set()
        thread.join(300)
    _assert_one_line_error(result["res"], 422, "1×1")
    assert server.get("/health").json()["refused_busy"] >= 1
    _assert_healthy(server)


# -- shutdown -------------------------------------------------------------------------------------


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_signal_stops_the_service_cleanly(lund_map, tmp_path, sig):
    srv = start_server(lund_map, tmp_path)
    (area,) = list(srv.temp_parent.iterdir())
    assert area.name.startswith("semloc-serve-")
    # an upload goes through the temp area (the module's server covers full localizations)
    _assert_one_line_error(srv.post("/localize", **_upload(data=_one_pixel_png(), filename="dot.png")), 422)
    code = srv.stop(sig)
    log = srv.log_text()
    assert code == 0, log[-3000:]
    assert "removed" in log and f"stopped on {signal.Signals(sig).name}" in log, log[-3000:]
    assert not area.exists() and list(srv.temp_parent.iterdir()) == []
    assert list(srv.system_tmp.iterdir()) == [], (
        f"files written outside the temp area: {list(srv.system_tmp.iterdir())}"
    )
    assert "Traceback" not in log and "SIGTERM (@" not in log, log[-3000:]


# -- the web page in a headless Chromium -----------------------------------------------------------


CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"


def _page_numbers(text: str) -> list[float]:
    return [float(v) for v in text.split(",")]


def test_web_page_shows_the_pose_of_the_api(server, api_record, hold_out_intrinsics, tmp_path):
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    for exe in (CHROMIUM, CHROMEDRIVER):
        assert shutil.which(exe), f"{exe} missing: scripts/setup.sh installs Debian's chromium and chromium-driver"
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--window-size=1500,1100",
        # offline: every request goes to a dead proxy, except the service on loopback
        "--proxy-server=127.0.0.1:9",
        "--proxy-bypass-list=127.0.0.1;localhost;[::1]",
    ):
        opts.add_argument(arg)
    # the browser's profile and temp files in a short-named folder of its own (Chromium's socket paths
    # must stay under ~100 characters, too short for pytest's tmp_path), removed afterwards
    browser_tmp = Path(tempfile.mkdtemp(prefix="semloc-chromium-"))
    opts.add_argument(f"--user-data-dir={browser_tmp / 'profile'}")
    service = Service(CHROMEDRIVER, env={**os.environ, "TMPDIR": str(browser_tmp)})
    try:
        driver = webdriver.Chrome(service=service, options=opts)
    except BaseException:
        shutil.rmtree(browser_tmp, ignore_errors=True)
        raise
    try:
        driver.get(server.base + "/")
        WebDriverWait(driver, 60).until(lambda d: d.find_element(By.ID, "map-summary").text not in ("", "loading"))
        driver.find_element(By.CSS_SELECTOR, "#intrinsics-box summary").click()
        driver.find_element(By.ID, "intrinsics").send_keys(hold_out_intrinsics)
        driver.find_element(By.ID, "file-input").send_keys(str(PHOTO))
        WebDriverWait(driver, 300).until(
            lambda d: d.find_element(By.ID, "status").get_attribute("data-state") in ("done", "error")
        )
        status = driver.find_element(By.ID, "status")
        assert status.get_attribute("data-state") == "done", status.text
        qvec = _page_numbers(driver.find_element(By.ID, "qvec").text)
        tvec = _page_numbers(driver.find_element(By.ID, "tvec").text)
        inliers = int(driver.find_element(By.ID, "inliers").text)
        # the page shows 6 decimals; the API's record is deterministic (seeded RANSAC)
        assert np.allclose(qvec, api_record["qvec"], atol=1e-6) and np.allclose(tvec, api_record["tvec"], atol=1e-6)
        assert inliers == api_record["num_inliers"]
        assert driver.find_element(By.ID, "photo").get_attribute("data-keypoints") == str(len(api_record["inliers"]))
        shown = [img.get_attribute("alt") for img in driver.find_elements(By.CSS_SELECTOR, "#retrieved img")]
        assert shown == api_record["retrieved"]
        WebDriverWait(driver, 30).until(
            lambda d: all(
                d.execute_script("return arguments[0].complete && arguments[0].naturalWidth > 0", img)
                for img in d.find_elements(By.CSS_SELECTOR, "#retrieved img")
            )
        )

        # the service's semloc.viz pictures: the result (picture=1) and, once opened, the map from above
        def loaded(d, css):
            return d.execute_script(
                "const i = document.querySelector(arguments[0]); return !!i && i.complete && i.naturalWidth > 0", css
            )

        WebDriverWait(driver, 60).until(lambda d: loaded(d, "#result-picture"))
        driver.find_element(By.CSS_SELECTOR, "#topdown-box summary").click()
        WebDriverWait(driver, 60).until(lambda d: loaded(d, "#map-topdown"))
        assert len(driver.find_elements(By.CSS_SELECTOR, "#plot-new-camera circle")) == 1
        assert len(driver.find_elements(By.CSS_SELECTOR, "#plot-references circle")) == 11
        # every resource the page loaded came from the service itself
        urls = driver.execute_script("return performance.getEntriesByType('resource').map(e => e.name)")
        assert urls and all(u.startswith(server.base) for u in urls), urls
        shot = Path(os.environ.get("SEMLOC_SCREENSHOT_DIR", tmp_path)) / "service-page.png"
        shot.parent.mkdir(parents=True, exist_ok=True)
        driver.save_screenshot(str(shot))
        assert shot.stat().st_size > 10_000
    finally:
        driver.quit()
        shutil.rmtree(browser_tmp, ignore_errors=True)
    _assert_healthy(server)


def test_serve_refuses_a_folder_that_is_not_a_map(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": SRC}
    cmd = [sys.executable, "-m", "semloc.cli", "serve", "--map", str(tmp_path), "--port", str(_free_port())]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr[-2000:]
    errors = [line for line in proc.stderr.splitlines() if "ERROR semloc:" in line]
    assert len(errors) == 1 and "not a semloc map" in errors[0] and "Traceback" not in proc.stderr, proc.stderr
