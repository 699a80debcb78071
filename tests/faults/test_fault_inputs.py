"""Cases 5, 7, 8, 9, 10: bad numbers, hostile or odd names, ordinary errors — one line each, before any work."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import cli_errors, copy_benchmark, read_only, run_args
from semloc.datasets import load_dataset
from semloc.datasets.common import DatasetFormatError
from semloc.features.extract import read_features
from semloc.geometry import Pose
from semloc.io.h5 import list_entries, read_matches
from semloc.io.names import UnsafeNameError
from semloc.io.pairs import read_pairs, write_pairs
from semloc.io.poses import read_submission, write_submission
from semloc.testing import save_png

pytestmark = pytest.mark.faults

LUND = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "lund_door" / "images"
if not LUND.is_dir():
    LUND = Path("/work/shared/data/lund_door/images")


def _one_error(rc: int, errors: list[str], *needles: str) -> str:
    assert rc == 2, errors
    assert len(errors) == 1 and "\n" not in errors[0], errors
    for needle in needles:
        assert needle in errors[0], errors
    return errors[0]


def _edit_line(path: Path, startswith: str, fields: dict[int, str]) -> int:
    """Replace fields of the first line starting with ``startswith``; returns its line number."""
    lines = path.read_text().splitlines()
    for i, line in enumerate(lines):
        if line.startswith(startswith):
            parts = line.split()
            for k, v in fields.items():
                parts[k] = v
            lines[i] = " ".join(parts)
            path.write_text("\n".join(lines) + "\n")
            return i + 1
    raise AssertionError(f"no line {startswith} in {path}")


# -- case 5: non-finite numbers in datasets ------------------------------------------------------------


@pytest.mark.parametrize(
    ("what", "fields", "needle"),
    [
        ("nan reference pose", {5: "nan"}, "non-finite"),
        ("zero quaternion", {1: "0", 2: "0", 3: "0", 4: "0"}, "zero quaternion"),
        ("inf translation", {7: "inf"}, "non-finite"),
    ],
)
def test_non_finite_reference_pose_is_rejected_at_load(mini_benchmark, tmp_path, caplog, what, fields, needle):
    bench = copy_benchmark(mini_benchmark, tmp_path / "bench")
    lineno = _edit_line(bench / "poses.txt", "ref_car/00003.png", fields)
    rc, errors = cli_errors(caplog, run_args(bench, tmp_path / "out"))
    _one_error(rc, errors, f"poses.txt:{lineno}", needle, "ref_car/00003.png")
    assert not (tmp_path / "out" / "features").exists()  # refused before any work


def test_nan_query_ground_truth_is_rejected_not_counted_as_a_failure(mini_benchmark, tmp_path, caplog):
    bench = copy_benchmark(mini_benchmark, tmp_path / "bench")
    lineno = _edit_line(bench / "poses.txt", "q_day_car/00001.png", {2: "nan"})
    with pytest.raises(DatasetFormatError, match=rf"poses.txt:{lineno}: .*q_day_car/00001.png"):
        load_dataset(bench)
    # the same through `semloc evaluate` with a ground-truth file
    gt = tmp_path / "gt.txt"
    gt.write_text("q.png nan 0 0 0 0 0 0\n")
    est = write_submission(tmp_path / "est.txt", {"q.png": Pose(np.eye(3), np.zeros(3))})
    rc, errors = cli_errors(
        caplog, ["evaluate", "--results", str(est), "--gt", str(gt), "--output", str(tmp_path / "e")]
    )
    _one_error(rc, errors, f"{gt}:1", "non-finite")


def test_non_finite_camera_numbers_are_rejected(mini_benchmark, tmp_path):
    bench = copy_benchmark(mini_benchmark, tmp_path / "bench")
    lineno = _edit_line(bench / "cameras.txt", "ref_car/00002.png", {4: "nan"})
    with pytest.raises(DatasetFormatError, match=rf"cameras.txt:{lineno}: .*non-finite"):
        load_dataset(bench)


def test_aachen_and_fourseasons_readers_reject_non_finite_numbers(tmp_path):
    aachen = tmp_path / "aachen"
    (aachen / "3D-models").mkdir(parents=True)
    (aachen / "queries").mkdir()
    (aachen / "images/images_upright/db").mkdir(parents=True)
    (aachen / "3D-models/aachen_cvpr2018_db.nvm").write_text("NVM_V3\n\n1\ndb/1.jpg 1400 nan 0 0 0 0 0 0 0.01 0\n\n0\n")
    (aachen / "3D-models/database_intrinsics.txt").write_text("db/1.jpg SIMPLE_RADIAL 1600 1200 1400 800 600 0.01\n")
    (aachen / "queries/day_time_queries_with_intrinsics.txt").write_text(
        "query/q.jpg SIMPLE_RADIAL 1600 1200 inf 800 600 0\n"
    )
    with pytest.raises(DatasetFormatError, match=r"aachen_cvpr2018_db.nvm:4: .*non-finite"):
        load_dataset(aachen)
    (aachen / "3D-models/aachen_cvpr2018_db.nvm").write_text("NVM_V3\n\n1\ndb/1.jpg 1400 0 0 0 0 0 0 0 0.01 0\n\n0\n")
    with pytest.raises(DatasetFormatError, match=r"aachen_cvpr2018_db.nvm:4: .*zero quaternion"):
        load_dataset(aachen)
    (aachen / "3D-models/aachen_cvpr2018_db.nvm").write_text("NVM_V3\n\n1\ndb/1.jpg 1400 1 0 0 0 0 0 0 0.01 0\n\n0\n")
    with pytest.raises(DatasetFormatError, match=r"day_time_queries_with_intrinsics.txt:1: .*non-finite"):
        load_dataset(aachen)

    seasons = tmp_path / "4Seasons"
    (seasons / "reference/Calibration").mkdir(parents=True)
    (seasons / "reference/undistorted_images/cam0").mkdir(parents=True)
    (seasons / "reference/poses.txt").write_text(
        "1585063002000000000 10 0 0 0 0 0 1\n1585063003000000000 nan 0 0 0 0 0 1\n"
    )
    (seasons / "reference/Calibration/undistorted_calib_0.txt").write_text("Pinhole 500 500 400 200 0\n800 400\n")
    with pytest.raises(Exception, match=r"poses.txt:2: .*non-finite"):
        load_dataset(seasons)
    (seasons / "reference/poses.txt").write_text("1585063002000000000 10 0 0 0 0 0 0\n")
    with pytest.raises(Exception, match=r"poses.txt:1: zero quaternion"):
        load_dataset(seasons)
    (seasons / "reference/poses.txt").write_text("1585063002000000000 10 0 0 0 0 0 1\n")
    (seasons / "reference/Calibration/undistorted_calib_0.txt").write_text("Pinhole 500 nan 400 200 0\n800 400\n")
    with pytest.raises(DatasetFormatError, match=r"undistorted_calib_0.txt:1: .*non-finite"):
        load_dataset(seasons)


# -- case 7: names with whitespace and non-ASCII letters ----------------------------------------------


def _lund_folder(root: Path, names: list[str]) -> Path:
    for src, name in zip(sorted(LUND.glob("*.JPG"))[4:], names):
        img = cv2.imread(str(src))
        img = cv2.resize(img, (img.shape[1] // 4, img.shape[0] // 4), interpolation=cv2.INTER_AREA)
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        ok, data = cv2.imencode(Path(name).suffix, img)
        (root / name).write_bytes(data.tobytes())
    return root


def test_names_with_spaces_and_umlauts_work_end_to_end(tmp_path, caplog):
    names = ["with space ü.png", "sub dir/ö b.jpg", "plain.png"]
    images = _lund_folder(tmp_path / "images", names)
    feats = tmp_path / "f.h5"
    rc, errors = cli_errors(
        caplog,
        ["extract", "--images", str(images), "--output", str(feats), "--preset", "sift", "--set", "max_keypoints=1024"],
    )
    assert rc == 0, errors
    assert sorted(list_entries(feats)) == sorted(names)
    pairs = write_pairs(tmp_path / "pairs.txt", [(names[0], names[1]), (names[0], names[2]), (names[2], names[1])])
    assert "with space ü.png\tsub dir/ö b.jpg" in pairs.read_text(encoding="utf-8")
    assert "plain.png\tsub dir/ö b.jpg" in pairs.read_text(encoding="utf-8")
    assert read_pairs(pairs) == [(names[0], names[1]), (names[0], names[2]), (names[2], names[1])]
    matches = tmp_path / "m.h5"
    rc, errors = cli_errors(
        caplog,
        ["match", "--pairs", str(pairs), "--features", str(feats), "--output", str(matches), "--preset", "nn-ratio"],
    )
    assert rc == 0, errors
    for a, b in read_pairs(pairs):
        m, _ = read_matches(matches, a, b)
        assert len(m) > 20, (a, b, len(m))
    assert len(read_features(feats, names[0])) > 100
    # pose files keep such names too (name = everything before the last seven numbers)
    poses = {names[0]: Pose(np.eye(3), np.array([1.0, 2, 3])), names[2]: Pose(np.eye(3), np.zeros(3))}
    back = read_submission(write_submission(tmp_path / "poses.txt", poses))
    assert sorted(back) == sorted(poses) and np.allclose(back[names[0]].t, [1, 2, 3])


def test_a_space_separated_pairs_line_with_a_spaced_name_is_refused_not_split(tmp_path, caplog):
    images = _lund_folder(tmp_path / "images", ["with space ü.png", "plain.png"])
    feats = tmp_path / "f.h5"
    assert cli_errors(caplog, ["extract", "--images", str(images), "--output", str(feats), "--preset", "sift"])[0] == 0
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("plain.png plain.png\nwith space ü.png plain.png\n", encoding="utf-8")
    rc, errors = cli_errors(
        caplog,
        [
            "match",
            "--pairs",
            str(pairs),
            "--features",
            str(feats),
            "--output",
            str(tmp_path / "m.h5"),
            "--preset",
            "nn-ratio",
        ],
    )
    _one_error(rc, errors, f"{pairs}:2", "4 field(s)", "tab")
    assert not (tmp_path / "m.h5").exists()


# -- case 8: names that leave their folder ---------------------------------------------------------------


@pytest.mark.parametrize("bad", ["../secret.png", "/etc/hostname", "a/../../b.png"])
def test_names_leaving_their_folder_are_refused(tmp_path, caplog, bad):
    images = tmp_path / "images"
    images.mkdir()
    save_png(images / "ok.png", np.full((32, 32, 3), 0.5, np.float32))
    save_png(tmp_path / "secret.png", np.full((32, 32, 3), 0.5, np.float32))
    names = tmp_path / "names.txt"
    names.write_text(f"ok.png\n{bad}\n")
    out = tmp_path / "f.h5"
    rc, errors = cli_errors(
        caplog, ["extract", "--images", str(images), "--output", str(out), "--preset", "sift", "--names", str(names)]
    )
    _one_error(rc, errors, f"{names}:2", repr(bad))
    assert not out.exists()
    # a pairs file and a dataset list refuse them the same way
    pairs = tmp_path / "pairs.txt"
    pairs.write_text(f"ok.png {bad}\n")
    with pytest.raises(UnsafeNameError, match=rf"{pairs}:1"):
        read_pairs(pairs)


def test_a_dataset_list_with_an_escaping_name_is_refused(mini_benchmark, tmp_path, caplog):
    bench = copy_benchmark(mini_benchmark, tmp_path / "bench")
    lineno = _edit_line(bench / "sequences.txt", "ref_car/00001.png", {0: "../../../etc/hostname"})
    rc, errors = cli_errors(caplog, run_args(bench, tmp_path / "out"))
    _one_error(rc, errors, f"sequences.txt:{lineno}", "'..'")


# -- case 9: invalid numbers and names in the config ----------------------------------------------------


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("localization.ransac_max_error=nan", "localization.ransac_max_error"),
        ("localization.ransac_max_error=.inf", "localization.ransac_max_error"),
        ("mapping.epipolar_max_error=-1", "mapping.epipolar_max_error"),
        ("mapping.min_tri_angle=-3", "mapping.min_tri_angle"),
        ("features.max_keypoints=0", "features.max_keypoints"),
        ("features.max_keypoints=-5", "features.max_keypoints"),
        ("matching.ratio_threshold=1.5", "matching.ratio_threshold"),
        ("matching.model=lightglu", "matching.model"),
        ("features.model=alikd", "features.model"),
        ("retrieval.num_loc=0", "num_loc"),
    ],
)
def test_invalid_config_values_are_rejected_before_any_work(mini_benchmark, tmp_path, caplog, override, key):
    rc, errors = cli_errors(caplog, run_args(mini_benchmark, tmp_path / "out", override))
    _one_error(rc, errors, key)
    assert not (tmp_path / "out").exists()


def test_minus_one_still_means_all_keypoints():
    from semloc.features.base import ExtractorConfig

    assert ExtractorConfig(max_keypoints=-1).max_keypoints == -1
    assert math.isfinite(ExtractorConfig().max_pixels)


# -- case 10: ordinary errors are one line; --debug shows the traceback ---------------------------------


@pytest.fixture()
def small_features(tmp_path) -> tuple[Path, Path]:
    images = _lund_folder(tmp_path / "images", ["a.png", "b.png"])
    feats = tmp_path / "f.h5"
    from semloc.cli import main

    assert (
        main(
            [
                "extract",
                "--images",
                str(images),
                "--output",
                str(feats),
                "--preset",
                "sift",
                "--set",
                "max_keypoints=256",
            ]
        )
        == 0
    )
    return images, feats


def test_a_pairs_line_with_one_name(small_features, tmp_path, caplog):
    _, feats = small_features
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a.png b.png\na.png\n")
    rc, errors = cli_errors(
        caplog,
        [
            "match",
            "--pairs",
            str(pairs),
            "--features",
            str(feats),
            "--output",
            str(tmp_path / "m.h5"),
            "--preset",
            "nn-ratio",
        ],
    )
    _one_error(rc, errors, f"{pairs}:2", "1 field(s)")


def test_a_pairs_name_missing_from_the_features_file(small_features, tmp_path, caplog):
    _, feats = small_features
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a.png b.png\na.png c.png\n")
    rc, errors = cli_errors(
        caplog,
        [
            "match",
            "--pairs",
            str(pairs),
            "--features",
            str(feats),
            "--output",
            str(tmp_path / "m.h5"),
            "--preset",
            "nn-ratio",
        ],
    )
    _one_error(rc, errors, "'c.png'", str(feats))


def test_a_read_only_output_folder(small_features, mini_benchmark, tmp_path, caplog):
    images, _ = small_features
    ro = tmp_path / "ro"
    ro.mkdir()
    with read_only(ro):
        out = ro / "run" / "f.h5"
        rc, errors = cli_errors(caplog, ["extract", "--images", str(images), "--output", str(out), "--preset", "sift"])
        _one_error(rc, errors, str(ro / "run"))
        rc, errors = cli_errors(caplog, run_args(mini_benchmark, ro / "run"))
        _one_error(rc, errors, str(ro / "run"))


def test_debug_shows_the_traceback(small_features, tmp_path, capsys):
    import logging

    _, feats = small_features
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a.png\n")
    from semloc.cli import main

    root = logging.getLogger()
    records: list[logging.LogRecord] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append(record)

    handler = Keep()
    root.addHandler(handler)
    try:
        rc = main(
            [
                "--debug",
                "match",
                "--pairs",
                str(pairs),
                "--features",
                str(feats),
                "--output",
                str(tmp_path / "m.h5"),
                "--preset",
                "nn-ratio",
            ]
        )
    finally:
        root.removeHandler(handler)
    errors = [r for r in records if r.levelno >= logging.ERROR]
    assert rc == 2 and len(errors) == 1 and errors[0].exc_info is not None
    shutil.rmtree(tmp_path / "images", ignore_errors=True)
