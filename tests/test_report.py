"""The HTML report: self-contained, offline, every referenced image exists, renders in Chromium."""

from __future__ import annotations

import re
import shutil
import subprocess
import tempfile

import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def experiment_report(killed_experiment):
    from semloc.report.html import write_report

    page = write_report(killed_experiment["folder"])
    return page, page.read_text()


def _referenced(html: str) -> list[str]:
    return re.findall(r"""(?:src|href)\s*=\s*['"]([^'"]+)['"]""", html)


def test_report_is_offline_and_complete(experiment_report, killed_experiment):
    page, html = experiment_report
    refs = _referenced(html)
    assert refs, "the report shows figures"
    for ref in refs:
        assert not re.match(r"^[a-z]+:", ref), f"non-local reference {ref}"
        assert (page.parent / ref).is_file(), f"missing {ref}"
    assert not re.search(r"https?://", html)
    assert "<script" not in html.lower() and "@import" not in html and "url(" not in html
    for section in (
        "At a glance",
        "Results and ranking",
        "Significance",
        "Recall vs error threshold",
        "Parameter sweeps",
        "Matches and inliers per query",
        "Keypoint statistics",
        "Why queries fail",
        "Failure gallery",
    ):
        assert section in html
    names = {s["label"] for s in killed_experiment["analysis"]["configs"].values()}
    assert all(n in html for n in names)
    assert "Combined (best per condition)" in html
    gallery = [r for r in refs if "gallery/" in r]
    assert len(gallery) == 6  # the six worst queries
    assert "inliers" in html and "min_inliers" in html  # failure reasons from the localization log


def test_gallery_marks_inliers_and_dynamic_keypoints(killed_experiment):
    from semloc.experiments.sweep import collect_records
    from semloc.report.gallery import collect_entries

    _, records = collect_records(killed_experiment["folder"])
    winner = killed_experiment["analysis"]["ranking"]["order"][0]
    record = min((r for r in records if r.config_id == winner), key=lambda r: r.seed)
    entries = collect_entries(record, n_worst=len(record.queries), top_k=2)
    assert len(entries) == len(record.queries)
    localized = [e for e in entries if not e.fallback]
    assert localized
    for e in localized:  # a localized query's logged inliers are recovered by reprojection
        n = sum(int(v.inlier.sum()) for v in e.views)
        assert n >= 0.5 * e.num_inliers > 0
    for e in entries:
        if e.fallback:  # a fallback pose is not RANSAC's: no inliers are claimed for it
            assert all(v.inlier is None for v in e.views)
    errs = [e.t_err for e in entries]
    assert errs[0] == max(errs)
    assert all(e.retrieval_known for e in entries)  # retrieval diagnosed against the true poses
    # the tiny benchmark has label images: keypoints on cars and people are found
    assert sum(len(e.dynamic_kp) for e in entries if e.dynamic_kp is not None) > 0


def test_single_run_report(killed_experiment, tmp_path):
    from semloc.report.html import write_report

    page = write_report(killed_experiment["folder"] / "work", tmp_path / "single")
    html = page.read_text()
    for ref in _referenced(html):
        assert (page.parent / ref).is_file()
    assert "inlier status unknown" in html  # no dataset given: no query cameras


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt: chromium)")
def test_report_renders_in_headless_chromium(experiment_report, tmp_path):
    page, _ = experiment_report
    shot = tmp_path / "shot.png"
    profile = tempfile.mkdtemp(dir=tmp_path)
    cmd = [
        CHROMIUM,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        f"--user-data-dir={profile}",
        f"--screenshot={shot}",
        "--window-size=1280,2000",
        page.resolve().as_uri(),
    ]
    proc = subprocess.run(cmd, capture_output=True, timeout=120)
    assert proc.returncode == 0, proc.stderr.decode()[-2000:]
    import cv2

    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (2000, 1280)
    # a rendered page, not a blank or error page: text and figures give many distinct pixel values
    assert img.std() > 20
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 500


def test_sweep_series_puts_the_base_on_every_one_factor_row():
    """One factor at a time: the base joins each row at its own value (from its full config);
    keys set together form one row; a grid gets one row per key averaged over the others."""
    from semloc.report.figures import sweep_series

    def cfg(params, values):
        return {"params": params, "values": values, "recall": {}}

    values = {"features.max_keypoints": 1024, "features.resize_max": 640, "features.resize_force": False}
    configs = {
        "base": cfg({}, values),
        "kp512": cfg({"features.max_keypoints": 512}, {**values, "features.max_keypoints": 512}),
        "kp2048": cfg({"features.max_keypoints": 2048}, {**values, "features.max_keypoints": 2048}),
        "up": cfg(
            {"features.resize_max": 1024, "features.resize_force": True},
            {**values, "features.resize_max": 1024, "features.resize_force": True},
        ),
    }
    rows = {keys: (vals, ids) for keys, vals, ids in sweep_series(configs)}
    assert rows[("features.max_keypoints",)] == ([512, 1024, 2048], [["kp512"], ["base"], ["kp2048"]])
    vals, ids = rows[("features.resize_force", "features.resize_max")]
    assert vals == [(True, 1024), (False, 640)] and ids == [["up"], ["base"]]
    assert len(rows) == 2

    grid = {f"{a}-{b}": cfg({"x": a, "y": b}, {"x": a, "y": b}) for a in (1, 2) for b in (10, 20)}
    rows = {keys: (vals, ids) for keys, vals, ids in sweep_series(grid)}
    assert rows[("x",)] == ([1, 2], [["1-10", "1-20"], ["2-10", "2-20"]])
    assert rows[("y",)][0] == [10, 20]
