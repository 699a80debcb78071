"""Draw the pictures of docs/api.md's "Visualization" section (docs/figures/viz_*.png) with semloc.viz.

Usage: python scripts/make_viz_figures.py [--output docs/figures] [--work DIR]

Data: the Lund door photos of tests/data/lund_door (origin and licence in its README). SIFT keypoints
and mutual nearest-neighbour matches of DSC_0001/DSC_0003 (inliers: a fundamental matrix fitted by
OpenCV's USAC with a fixed seed); a map of the eleven photos other than DSC_0006 built with the test
suite's cheap SIFT settings (tests/test_viz.py), against which DSC_0006 is localized. The 3D page is
written to WORK/viz_map.html and, when a Chromium is installed, photographed headless as
viz_map_3d.png. Takes about a minute on two cores.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import subprocess
import tempfile
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from semloc import viz
from semloc.testing import LUND_SIFT_MAP, with_overrides

ROOT = Path(__file__).resolve().parents[1]
LUND = ROOT / "tests" / "data" / "lund_door"
IMAGES = LUND / "images"
HOLD_OUT = "DSC_0006.JPG"
MAP_SETTINGS = with_overrides(LUND_SIFT_MAP, "features.max_keypoints=1024")
DPI = 70
log = logging.getLogger("make_viz_figures")


def save(fig, path: Path, dpi: int = DPI) -> None:
    """Write the figure, then shrink the PNG to an adaptive 128-colour palette (docs stay small)."""
    from PIL import Image

    viz.save_figure(fig, path, dpi=dpi)
    with Image.open(path) as img:
        small = img.convert("RGB").quantize(colors=128, dither=Image.Dither.NONE)
    small.save(path, optimize=True)
    log.info("wrote %s (%d kB)", path, path.stat().st_size // 1024)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--output", type=Path, default=ROOT / "docs" / "figures")
    ap.add_argument("--work", type=Path, help="folder for the map and the 3D page (default: a temporary one)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from semloc.datasets.colmap import load_colmap
    from semloc.features.base import ExtractorConfig, build_extractor
    from semloc.io.images import read_image
    from semloc.map import Map, build_map
    from semloc.matching.base import MatcherConfig, build_matcher

    out = args.output
    work = args.work or Path(tempfile.mkdtemp(prefix="semloc-viz-figures-"))
    conf = ExtractorConfig(model="sift", variant="", max_keypoints=1024, resize_max=0, grayscale=True, remove_borders=0)
    ext = build_extractor(conf)
    a, b = read_image(IMAGES / "DSC_0001.JPG"), read_image(IMAGES / "DSC_0003.JPG")
    fa, fb = ext(a), ext(b)
    m0, _ = build_matcher(MatcherConfig(model="nn", features="", mutual=True))(fa, fb)
    p0, p1 = viz.match_pairs(fa, fb, m0)
    cv2.setRNGSeed(0)
    _, mask = cv2.findFundamentalMat(p0, p1, cv2.USAC_MAGSAC, 1.0, 0.999, 10000)
    save(viz.plot_keypoints(a, fa, max_side=480), out / "viz_keypoints.png")
    save(
        viz.plot_matches(a, b, fa, fb, m0, mask.ravel().astype(bool), max_lines=120, max_side=480),
        out / "viz_matches.png",
    )

    data = load_colmap(IMAGES, LUND / "colmap")
    refs = [r for r in data.references if r.name != HOLD_OUT]
    map_dir = work / "lund-map"
    build_map(IMAGES, replace(data, references=refs), map_dir, overrides=MAP_SETTINGS, overwrite=True)
    the_map = Map.load(map_dir)
    result = the_map.localize(IMAGES / HOLD_OUT)
    log.info("%s: success %s, %d inliers", HOLD_OUT, result.success, result.num_inliers)
    save(
        viz.plot_localization(result, IMAGES / HOLD_OUT, the_map, max_references=3, max_side=480),
        out / "viz_localization.png",
    )
    save(viz.plot_map_topdown(the_map, result), out / "viz_map_topdown.png", dpi=90)
    page = work / "viz_map.html"
    viz.map_html(the_map, page, query=result, title="Lund door map")
    log.info("wrote %s", page)
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        log.warning("no Chromium: %s not photographed", page)
        return
    shot = out / "viz_map_3d.png"
    cmd = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars"]
    cmd += [f"--screenshot={shot}", "--window-size=640,480", page.as_uri()]
    subprocess.run(cmd, check=True, capture_output=True, timeout=120)
    img = cv2.imread(str(shot))
    if img is None or float(np.std(img)) < 5:
        raise SystemExit(f"the screenshot {shot} is blank")
    log.info("wrote %s (%d kB)", shot, shot.stat().st_size // 1024)


if __name__ == "__main__":
    main()
