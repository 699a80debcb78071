"""semloc.viz on real data: the Lund door photos (tests/data/lund_door, see its README for origin and
licence), SIFT keypoints, nearest-neighbour matches and a map built from eleven of the photos.

Every picture is rendered and checked for what it must show: the drawn marks at the keypoints, the
inlier/outlier colours, the matched references framed, the cameras and the localized query on the
map; the 3D page holds the points and cameras and makes no network request.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import tempfile
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from semloc import viz
from semloc.testing import LUND_SIFT_MAP, with_overrides

LUND = Path(__file__).parent / "data" / "lund_door"
IMAGES = LUND / "images"
HOLD_OUT = "DSC_0006.JPG"
#: the own-place tests' cheap map settings (tests/test_ownplace.py FAST) with fewer keypoints
MAP_SETTINGS = with_overrides(LUND_SIFT_MAP, "features.max_keypoints=1024")


def near(pixels: np.ndarray, color: tuple[int, int, int], tol: int = 40) -> np.ndarray:
    """Mask of the pixels within ``tol`` (per channel) of ``color``."""
    return (np.abs(pixels.astype(int) - np.array(color)) <= tol).all(axis=-1)


def not_blank(pixels: np.ndarray) -> None:
    assert pixels.ndim == 3 and pixels.shape[2] == 3
    assert pixels.std() > 20, "the picture is (nearly) one colour"
    assert len(np.unique(pixels.reshape(-1, 3)[::7], axis=0)) > 500, "too few distinct colours for a photo"


def display_pixels(fig, ax, xy: np.ndarray) -> np.ndarray:
    """Row, column of data points ``xy`` in the figure rendered by :func:`viz.figure_to_array`."""
    fig.canvas.draw()
    disp = ax.transData.transform(np.asarray(xy, np.float64))
    height = fig.canvas.get_width_height()[1]
    return np.stack([height - disp[:, 1], disp[:, 0]], axis=1).round().astype(int)


# -- features and matches (fast) --------------------------------------------------------------------


@pytest.fixture(scope="module")
def lund_pair():
    """SIFT features of two Lund photos two positions apart, their mutual-NN matches and the inliers of a
    fundamental matrix fitted to them (OpenCV USAC, fixed seed)."""
    from semloc.features.base import ExtractorConfig, build_extractor
    from semloc.io.images import read_image
    from semloc.matching.base import MatcherConfig, build_matcher

    conf = ExtractorConfig(model="sift", variant="", max_keypoints=1024, resize_max=0, grayscale=True, remove_borders=0)
    ext = build_extractor(conf)
    a, b = read_image(IMAGES / "DSC_0001.JPG"), read_image(IMAGES / "DSC_0003.JPG")
    fa, fb = ext(a), ext(b)
    matcher = build_matcher(MatcherConfig(model="nn", features="", mutual=True))
    m0, _ = matcher(fa, fb)
    p0, p1 = viz.match_pairs(fa, fb, m0)
    cv2.setRNGSeed(0)
    _, mask = cv2.findFundamentalMat(p0, p1, cv2.USAC_MAGSAC, 1.0, 0.999, 10000)
    return a, b, fa, fb, m0, mask.ravel().astype(bool)


def test_keypoints_are_drawn_where_they_are(lund_pair):
    a, _, fa, _, _, _ = lund_pair
    fig = viz.plot_keypoints(a, fa)
    ax = fig.axes[0]
    pixels = viz.figure_to_array(fig)
    not_blank(pixels)
    rc = display_pixels(fig, ax, fa.keypoints)
    at_keypoints = near(pixels[rc[:, 0], rc[:, 1]], viz.KEYPOINT)
    assert at_keypoints.mean() > 0.9, f"only {at_keypoints.mean():.0%} of the keypoints are marked"
    # the photo alone has (almost) none of the mark colour there: the marks are what was drawn
    plain = viz.figure_to_array(viz.plot_keypoints(a, np.zeros((0, 2))))
    assert near(plain[rc[:, 0], rc[:, 1]], viz.KEYPOINT).mean() < 0.1
    assert ax.get_title() == f"{len(fa)} keypoints"
    # a path and a downscaled display give the same frame (keypoints stay in original pixels)
    small = viz.plot_keypoints(IMAGES / "DSC_0001.JPG", fa, max_side=200).axes[0]
    assert small.get_xlim() == ax.get_xlim() and small.get_ylim() == ax.get_ylim()


def test_matches_colour_inliers_and_outliers(lund_pair):
    a, b, fa, fb, m0, inliers = lund_pair
    assert 100 < inliers.sum() < len(inliers), "the pair needs both inliers and outliers"
    fig = viz.plot_matches(a, b, fa, fb, m0, inliers)
    pixels = viz.figure_to_array(fig)
    not_blank(pixels)
    green, red, blue = (near(pixels, c, 30).sum() for c in (viz.INLIER, viz.OUTLIER, viz.UNKNOWN))
    assert green > 2000 and red > 50 and red < green
    assert fig.axes[0].get_title() == f"{int((m0 >= 0).sum())} matches, {int(inliers.sum())} inliers"
    # inlier status unknown: every match blue, none green or red
    unknown = viz.figure_to_array(viz.plot_matches(a, b, fa, fb, m0))
    assert near(unknown, viz.UNKNOWN, 30).sum() > green / 2
    assert near(unknown, viz.OUTLIER, 30).sum() < red / 4
    # the same picture from an M×2 index array
    pairs = np.stack([np.flatnonzero(m0 >= 0), m0[m0 >= 0]], axis=1)
    again = viz.figure_to_array(viz.plot_matches(a, b, fa, fb, pairs, inliers))
    assert np.array_equal(again, pixels)
    assert blue < green


def test_bad_matches_are_one_line_errors(lund_pair):
    a, b, fa, fb, m0, inliers = lund_pair
    with pytest.raises(viz.VizError, match="inliers has 3 entries"):
        viz.plot_matches(a, b, fa, fb, m0, inliers[:3])
    with pytest.raises(viz.VizError, match="past the keypoints"):
        viz.plot_matches(a, b, fa, fb, np.array([[0, len(fb) + 5]]))
    with pytest.raises(viz.VizError, match="image not found"):
        viz.plot_keypoints(IMAGES / "missing.jpg", fa)


def test_results_files_and_cli_refusals_are_one_line(tmp_path, caplog):
    from semloc.cli import main

    bad = tmp_path / "results.jsonl"
    bad.write_text('{"name": "a.jpg", "success": false}\n{"name": "b.jpg"\n')
    with pytest.raises(viz.VizError, match=r"results.jsonl:2: not a JSON record"):
        viz.read_results(bad)
    bad.write_text('{"name": "a.jpg", "success": false, "retrieved": []}\n')
    assert list(viz.read_results(bad)) == ["a.jpg"]
    assert main(["viz", "map", str(tmp_path / "no-map"), "--output", str(tmp_path / "m.png")]) == 2
    assert "map folder not found" in caplog.text
    assert main(["viz", "query", "--map", str(LUND / "colmap"), "--result", str(bad), "c.jpg"]) == 2
    assert "no record named 'c.jpg'" in caplog.text
    assert not list(tmp_path.glob("*.png"))


def test_ground_truth_cameras_top_down_and_in_3d(tmp_path):
    """The Lund ground-truth model (cameras only, no points): twelve cameras along the facade."""
    fig = viz.plot_map_topdown(LUND / "colmap")
    pixels = viz.figure_to_array(fig)
    assert near(pixels, viz.CAMERA, 30).sum() > 12 * 20
    assert "12 cameras, 0 points" in fig.axes[0].get_title()
    page = viz.map_html(LUND / "colmap", tmp_path / "gt.html")
    data = json.loads(re.search(r'id="semloc-map-data">(.*?)</script>', page, re.S).group(1))
    assert [c["name"] for c in data["cameras"]] == sorted(f"DSC_{i:04d}.JPG" for i in range(1, 13))
    assert (tmp_path / "gt.html").read_text() == page
    # the CLI draws a COLMAP model folder too
    from semloc.cli import main

    assert main(["viz", "map", str(LUND / "colmap"), "--output", str(tmp_path / "gt.png")]) == 0
    drawn = cv2.imread(str(tmp_path / "gt.png"))[..., ::-1]
    assert near(drawn, viz.CAMERA, 30).sum() > 12 * 20


# -- a map and a localization (slow: the map build takes about a minute on 2 shared cores) ----------


@pytest.fixture(scope="module")
def lund_map(tmp_path_factory) -> Path:
    from semloc.datasets.colmap import load_colmap
    from semloc.map import build_map

    data = load_colmap(IMAGES, LUND / "colmap")
    refs = [r for r in data.references if r.name != HOLD_OUT]
    out = tmp_path_factory.mktemp("viz-map") / "lund"
    return build_map(IMAGES, replace(data, references=refs), out, overrides=MAP_SETTINGS)


@pytest.fixture(scope="module")
def localized(lund_map, tmp_path_factory):
    """The held-out photo localized against the map, and its results.jsonl."""
    from semloc.map import Map

    the_map = Map.load(lund_map)
    result = the_map.localize(IMAGES / HOLD_OUT)
    assert result.success and result.num_inliers > 100
    results = tmp_path_factory.mktemp("viz-results") / "results.jsonl"
    results.write_text(result.to_json() + "\n")
    return the_map, result, results


@pytest.mark.slow
def test_localization_result_shows_inliers_and_matched_references(localized):
    the_map, result, _ = localized
    fig = viz.plot_localization(result, IMAGES / HOLD_OUT, the_map)
    pixels = viz.figure_to_array(fig)
    not_blank(pixels)
    query_ax, *ref_axes = fig.axes
    assert len(ref_axes) == min(4, len(result.retrieved))
    rc = display_pixels(fig, query_ax, np.array(result.inliers))
    assert near(pixels[rc[:, 0], rc[:, 1]], viz.INLIER).mean() > 0.9
    matched = [ax for ax, name in zip(ref_axes, result.retrieved) if name in result.matched]
    assert matched and all("matched" in ax.get_title() for ax in matched)
    # the frame of a matched reference is green, drawn along its border
    box = matched[0].get_window_extent()
    h = pixels.shape[0]
    top, left, right = int(round(h - box.y1)), int(round(box.x0)), int(round(box.x1))
    band = pixels[max(0, top - 2) : top + 3, left:right]
    assert near(band, viz.INLIER).mean(axis=1).max() > 0.8
    # the JSON record of results.jsonl draws the same picture
    again = viz.figure_to_array(viz.plot_localization(result.to_dict(), IMAGES / HOLD_OUT, the_map))
    assert np.array_equal(again, pixels)


@pytest.mark.slow
def test_map_top_down_shows_points_cameras_and_the_query(localized):
    the_map, result, _ = localized
    fig = viz.plot_map_topdown(the_map, result)
    pixels = viz.figure_to_array(fig)
    assert pixels.std() > 10
    assert near(pixels, viz.CAMERA, 30).sum() > 11 * 20
    assert near(pixels, viz.QUERY, 30).sum() > 30
    n_points = len(the_map.points_xyz())
    assert n_points > 500 and f"11 cameras, {n_points} points, 1 localized" in fig.axes[0].get_title()
    # the points are drawn: a picture without them has far fewer non-white pixels
    bare = viz.figure_to_array(viz.plot_map_topdown(the_map, result, max_points=0))
    assert (pixels < 200).any(axis=-1).sum() > 1.5 * (bare < 200).any(axis=-1).sum()
    # the same picture from the map folder and from the map's model
    assert np.array_equal(viz.figure_to_array(viz.plot_map_topdown(the_map.path, result)), pixels)


@pytest.mark.slow
def test_map_html_holds_points_and_cameras_offline(localized, tmp_path):
    the_map, result, _ = localized
    page = viz.map_html(the_map, tmp_path / "map.html", query=result)
    assert not re.search(r"https?://", page)
    assert "<script src" not in page and "<link" not in page and "@import" not in page
    data = json.loads(re.search(r'id="semloc-map-data">(.*?)</script>', page, re.S).group(1))
    pts = np.array(data["points"]).reshape(-1, 3)
    assert len(pts) == data["num_points"] == len(the_map.points_xyz())
    assert len(data["colors"]) == 3 * len(pts)
    assert sorted(c["name"] for c in data["cameras"]) == the_map.reference_names
    assert [q["name"] for q in data["queries"]] == [HOLD_OUT]
    # the frame is the top-down one: the query sits between its neighbours, 4 frustum corners each
    assert all(len(c["frustum"]) == 4 for c in data["cameras"] + data["queries"])
    b = data["basis"]
    frame = (np.asarray(result.center) - b["origin"]) @ np.array([b["right"], b["forward"], b["up"]]).T
    assert np.allclose(frame, data["queries"][0]["center"], atol=1e-3)


@pytest.mark.slow
def test_cli_writes_the_pictures(localized, tmp_path, capsys):
    from semloc.cli import main

    the_map, _, results = localized
    out = tmp_path / "out"
    query_png, map_png, map_page = out / "q.png", out / "map.png", out / "map.html"
    args = ["viz", "query", "--map", the_map.path, "--result", results, HOLD_OUT, "--images", IMAGES]
    assert main([str(a) for a in [*args, "--output", query_png]]) == 0
    assert main(["viz", "map", str(the_map.path), "--output", str(map_png), "--result", str(results)]) == 0
    assert main(["viz", "map", str(the_map.path), "--output", str(map_page)]) == 0
    for png in (query_png, map_png):
        img = cv2.imread(str(png))
        assert img is not None and img.shape[0] > 200 and img.std() > 20
    assert "semloc-map-data" in map_page.read_text() and not re.search(r"https?://", map_page.read_text())
    capsys.readouterr()
    assert main(["viz", "query", "--map", str(the_map.path), "--result", str(results), "nope.jpg"]) == 2
    assert main(["viz", "map", str(the_map.path), "--output", str(out / "map.txt")]) == 2


@pytest.mark.slow
def test_service_serves_the_top_down_picture(lund_map):
    pytest.importorskip("fastapi")
    from fastapi.testclient import TestClient

    from semloc.map import Map
    from semloc.service.app import create_app

    with TestClient(create_app(lund_map, loader=Map.load)) as client:
        res = client.get("/map/topdown.png")
        assert res.status_code == 200 and res.headers["content-type"] == "image/png"
        img = cv2.imdecode(np.frombuffer(res.content, np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.std() > 10
        assert near(img[..., ::-1], viz.CAMERA, 30).sum() > 11 * 20
        assert client.get("/map/topdown.png").content == res.content  # drawn once, kept


@pytest.mark.slow
@pytest.mark.skipif(not (shutil.which("chromium") or shutil.which("chromium-browser")), reason="no Chromium")
def test_map_html_draws_in_headless_chromium(localized, tmp_path):
    """The page's own viewer runs: cameras (blue) and the query (red) exist only once its script drew them."""
    the_map, result, _ = localized
    page = viz.map_html(the_map, tmp_path / "map.html", query=result)
    assert near_count_in_page_colours(page) == 0
    shot = tmp_path / "shot.png"
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    cmd = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]
    cmd += ["--no-first-run", f"--user-data-dir={tempfile.mkdtemp(dir=tmp_path)}", f"--screenshot={shot}"]
    cmd += ["--window-size=800,600", (tmp_path / "map.html").resolve().as_uri()]
    proc = subprocess.run(cmd, capture_output=True, timeout=120)
    assert proc.returncode == 0, proc.stderr.decode()[-2000:]
    img = cv2.imread(str(shot))[..., ::-1]
    assert near(img, viz.CAMERA, 30).sum() > 11 * 10
    assert near(img, viz.QUERY, 30).sum() > 10
    assert (img < 150).all(axis=-1).sum() > 300  # the points (dark stone colours)


def near_count_in_page_colours(page: str) -> int:
    """How often the camera / query colours are written in the page's CSS (they must come from the data)."""
    return sum(page.count(f"rgb({','.join(map(str, c))})") for c in (viz.CAMERA, viz.QUERY))
