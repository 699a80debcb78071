"""Dataset readers on small fixtures written in the public Aachen Day-Night and 4Seasons formats."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from semloc.datasets import DatasetFormatError, detect_kind, load_dataset
from semloc.datasets.aachen import read_nvm
from semloc.datasets.fourseasons import read_calibration, relative_submission
from semloc.evaluation import EvaluationConfig, evaluate
from semloc.geometry import Pose
from semloc.io.poses import read_poses, read_relocalization

S = math.sqrt(0.5)
# world → camera rotation Rz(90°): quaternion (w, x, y, z) = (S, 0, 0, S)
R_Z90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def write_query_lists(root: Path) -> None:
    write(
        root / "queries/day_time_queries_with_intrinsics.txt",
        "query/day/milestone/2010-10-30_17-47-25_73.jpg SIMPLE_RADIAL 1600 1200 1469.2 800 600 -0.0353\n"
        "query/day/nexus4/IMG_20130210_163145.jpg SIMPLE_RADIAL 1600 1200 1300.0 800 600 0.01\n",
    )
    write(
        root / "queries/night_time_queries_with_intrinsics.txt",
        "query/night/nexus5x/IMG_20161227_173116.jpg SIMPLE_RADIAL 1600 1200 1400.0 800 600 0.02\n",
    )


@pytest.fixture()
def aachen_v10(tmp_path) -> Path:
    root = tmp_path / "aachen"
    # NVM_V3: name focal qw qx qy qz cx cy cz radial 0 — quaternion world→camera, c the camera centre
    write(
        root / "3D-models/aachen_cvpr2018_db.nvm",
        "NVM_V3\n\n2\n"
        "db/1000.jpg 1400.5 1 0 0 0 0 0 0 0.01 0\n"
        f"db/1001.jpg 1380 {S} 0 0 {S} 5 -2 1.5 -0.02 0\n"
        "\n3\n"
        "1 2 10 255 0 0 2 0 0 10.5 -3.25 1 4 -20 8\n"
        "0 1 12 0 255 0 1 1 7 3 3\n"
        "-1 0 8 0 0 255 0\n\n0\n",
    )
    write(
        root / "3D-models/database_intrinsics.txt",
        "db/1000.jpg SIMPLE_RADIAL 1600 1200 1400.5 800 600 0.01\n"
        "db/1001.jpg SIMPLE_RADIAL 1200 1600 1380 600 800 -0.02\n",
    )
    write_query_lists(root)
    (root / "images/images_upright/db").mkdir(parents=True)
    return root


def test_aachen_v10(aachen_v10):
    assert detect_kind(aachen_v10) == "aachen"
    ds = load_dataset(aachen_v10)
    assert ds.name == "aachen_v1.0" and ds.image_dir == aachen_v10 / "images/images_upright"
    assert [r.name for r in ds.references] == ["db/1000.jpg", "db/1001.jpg"]
    ref = ds.record("db/1001.jpg")
    # by hand: R = Rz(90°) world → camera, centre (5, -2, 1.5), t = -R c = -(2, 5, 1.5)
    np.testing.assert_allclose(ref.pose.R, R_Z90, atol=1e-12)
    np.testing.assert_allclose(ref.pose.center, [5, -2, 1.5], atol=1e-12)
    np.testing.assert_allclose(ref.pose.t, [-2, -5, -1.5], atol=1e-12)
    assert ref.camera.model == "SIMPLE_RADIAL" and (ref.camera.width, ref.camera.height) == (1200, 1600)
    assert {q.condition for q in ds.queries} == {"day", "night"}
    night = ds.record("query/night/nexus5x/IMG_20161227_173116.jpg")
    assert night.pose is None and night.condition == "night" and night.camera.params[0] == 1400.0
    assert ds.meta["submission_name_style"] == "basename" and ds.meta["num_loc"] == 50
    model = read_nvm(aachen_v10 / "3D-models/aachen_cvpr2018_db.nvm", read_points=True)
    assert model.points.shape == (3, 3) and model.colors[1].tolist() == [0, 255, 0]
    np.testing.assert_allclose(model.observations[0], [[0, 0, 10.5, -3.25], [1, 4, -20, 8]])
    assert model.observations[2].shape == (0, 4)


def test_aachen_errors_name_the_file(aachen_v10):
    nvm = aachen_v10 / "3D-models/aachen_cvpr2018_db.nvm"
    nvm.write_text(nvm.read_text().replace("db/1001.jpg 1380", "db/1001.jpg x1380"))
    with pytest.raises(DatasetFormatError, match=r"aachen_cvpr2018_db.nvm:5"):
        load_dataset(aachen_v10)
    nvm.write_text("NVM_V3\n\n2\ndb/1000.jpg 1400.5 1 0 0 0 0 0 0 0.01 0\n")
    with pytest.raises(DatasetFormatError, match="truncated"):
        load_dataset(aachen_v10)
    nvm.write_text("NVM_V3\n\n1\ndb/9.jpg 1400.5 1 0 0 0 0 0 0 0.01 0\n0\n")
    with pytest.raises(
        DatasetFormatError, match=r"database_intrinsics.txt: no intrinsics for reference image db/9.jpg"
    ):
        load_dataset(aachen_v10)
    write(aachen_v10 / "queries/night_time_queries_with_intrinsics.txt", "query/night/a.jpg PINHOLE 10 10 1 2 3\n")
    nvm.write_text("NVM_V3\n\n0\n\n0\n")
    with pytest.raises(DatasetFormatError, match=r"night_time_queries_with_intrinsics.txt:1: PINHOLE takes 4"):
        load_dataset(aachen_v10)


def test_aachen_v11_colmap_text_model(tmp_path):
    root = tmp_path / "aachen_v1.1"
    model = root / "3D-models/aachen_v_1_1"
    write(
        model / "cameras.txt",
        "# CAMERA_ID MODEL WIDTH HEIGHT PARAMS\n1 SIMPLE_RADIAL 1600 1200 1400 800 600 0.01\n"
        "2 PINHOLE 1280 720 900 900 640 360\n",
    )
    # IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, then a (here empty) line of 2D points
    write(
        model / "images.txt",
        "# image list\n"
        "1 1 0 0 0 1 2 3 1 db/1000.jpg\n\n"
        f"2 {S} 0 0 {S} 0 0 5 2 sequences/gopro3_undistorted/frame_001.png\n\n",
    )
    write(model / "points3D.txt", "")
    write_query_lists(root)
    ds = load_dataset(root)
    assert ds.name == "aachen_v1.1" and len(ds.references) == 2 and len(ds.queries) == 3
    seq = ds.record("sequences/gopro3_undistorted/frame_001.png")
    np.testing.assert_allclose(seq.pose.R, R_Z90, atol=1e-9)
    np.testing.assert_allclose(seq.pose.t, [0, 0, 5], atol=1e-9)
    assert seq.camera.model == "PINHOLE" and seq.sequence == "sequences/gopro3_undistorted"
    np.testing.assert_allclose(ds.record("db/1000.jpg").pose.center, [-1, -2, -3], atol=1e-9)


REF_TS = ["1585063002000000000", "1585063003000000000", "1585063004000000000"]
TRAIN = "recording_2020-03-24_17-36-22"
TEST0 = "recording_2020-03-24_17-45-31"


@pytest.fixture()
def fourseasons(tmp_path) -> Path:
    root = tmp_path / "4Seasons"
    calib = "Pinhole 501.5 502.25 399.5 199.75 0\n800 400\n"
    # cam0 → world: identity rotations, centres 10, 11, 12 m along x
    write(root / "reference/poses.txt", "".join(f"{ts} {10 + i} 0 0 0 0 0 1\n" for i, ts in enumerate(REF_TS)))
    write(root / "reference/Calibration/undistorted_calib_0.txt", calib)
    for ts in REF_TS:
        write(root / f"reference/undistorted_images/cam0/{ts}.png", "")
    # training: ground-truth relative poses T_query_from_ref (tx ty tz qx qy qz qw)
    write(
        root / f"reference/RelocalizationFilesTrain/relocalizationFile_{TRAIN}.txt",
        f"{REF_TS[0]} 1585000000100000000 0 0 -2 0 0 0 1\n{REF_TS[2]} 1585000000200000000 0.5 0 0 0 0 {S} {S}\n",
    )
    write(root / "training/Calibration/undistorted_calib_0.txt", calib.replace("501.5", "480"))
    (root / "training/undistorted_images/cam0").mkdir(parents=True)
    # test0: no poses; query 3 is in the hard and easy splits with different reference frames
    tdir = root / "reference/RelocalizationFilesTest"
    write(tdir / f"relocalizationFile_{TEST0}_hard.txt", f"{REF_TS[0]} 1585000000300000000\n")
    write(tdir / f"relocalizationFile_{TEST0}_moderate.txt", f"{REF_TS[1]} 1585000000400000000\n")
    write(tdir / f"relocalizationFile_{TEST0}_easy.txt", f"{REF_TS[2]} 1585000000300000000\n")
    write(root / "test0/Calibration/undistorted_calib_0.txt", calib)
    (root / "test0/undistorted_images/cam0").mkdir(parents=True)
    return root


def test_fourseasons_reader(fourseasons):
    assert detect_kind(fourseasons) == "fourseasons"
    ds = load_dataset(fourseasons)
    assert len(ds.references) == 3 and ds.image_dir == fourseasons
    ref = ds.record(f"reference/undistorted_images/cam0/{REF_TS[1]}.png")
    np.testing.assert_allclose(ref.pose.center, [11, 0, 0])
    assert ref.timestamp == REF_TS[1]
    cam = ref.camera
    assert cam.model == "PINHOLE" and (cam.width, cam.height) == (800, 400)
    np.testing.assert_allclose(cam.params, [501.5, 502.25, 399.5, 199.75])
    q1 = ds.record("training/undistorted_images/cam0/1585000000100000000.png")
    # by hand: the reference frame is at x = 10 looking along +z; T_query_from_ref moves the
    # reference origin to z = -2 in the query frame, so the query camera sits 2 m ahead: (10, 0, 2)
    np.testing.assert_allclose(q1.pose.center, [10, 0, 2], atol=1e-12)
    assert q1.condition == "training" and q1.camera.params[0] == 480
    assert ds.meta["reference_frame"][q1.name] == f"reference/undistorted_images/cam0/{REF_TS[0]}.png"
    q3 = ds.record("test0/undistorted_images/cam0/1585000000300000000.png")
    assert q3.pose is None and q3.condition == "easy"
    assert ds.meta["reference_frame"][q3.name].endswith(f"{REF_TS[2]}.png")
    assert ds.record("test0/undistorted_images/cam0/1585000000400000000.png").condition == "moderate"
    assert len(ds.queries) == 4 and ds.meta["num_loc"] == 10
    only_train = load_dataset(fourseasons, sequences=["training"])
    assert {q.sequence for q in only_train.queries} == {"training"}


def test_fourseasons_stereo_references(fourseasons, tmp_path):
    calib = fourseasons / "reference/Calibration"
    write(calib / "undistorted_calib_1.txt", "Pinhole 505 505 400 200 0\n800 400\n")
    # T_cam1_from_cam0: cam1 sits 0.3 m to the right (+x) of cam0
    write(calib / "undistorted_calib_stereo.txt", "1 0 0 -0.3\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    ds = load_dataset(fourseasons, stereo=True)
    assert len(ds.references) == 6
    cam1 = ds.record(f"reference/undistorted_images/cam1/{REF_TS[0]}.png")
    np.testing.assert_allclose(cam1.pose.center, [10.3, 0, 0], atol=1e-12)
    assert cam1.camera.params[0] == 505
    (path,) = relative_submission(
        load_dataset(fourseasons, sequences=["training"], stereo=True),
        {q.name: q.pose for q in ds.queries if q.sequence == "training"},
        tmp_path,
    )
    for got in read_relocalization(path):  # still relative to the cam0 reference frames
        assert np.linalg.norm(got.relative.t) in (pytest.approx(2.0), pytest.approx(0.5))


def test_fourseasons_relative_submission_round_trip(fourseasons, tmp_path):
    ds = load_dataset(fourseasons, sequences=["training"])
    estimates = {q.name: q.pose for q in ds.queries}
    (path,) = relative_submission(ds, estimates, tmp_path / "submission")
    gt_file = fourseasons / f"reference/RelocalizationFilesTrain/relocalizationFile_{TRAIN}.txt"
    assert path.name == gt_file.name
    for got, want in zip(read_relocalization(path), read_relocalization(gt_file)):
        assert (got.ref_ts, got.query_ts) == (want.ref_ts, want.query_ts)
        np.testing.assert_allclose(got.relative.matrix(), want.relative.matrix(), atol=1e-12)
    # a 15 cm error on one query: the relative translation differs by 15 cm (no rotation error)
    shifted = dict(estimates)
    name = "training/undistorted_images/cam0/1585000000200000000.png"
    shifted[name] = Pose(estimates[name].R, estimates[name].t + [0.15, 0, 0])
    (path,) = relative_submission(ds, shifted, tmp_path / "shifted")
    m = evaluate(read_poses(path), read_poses(gt_file), conf=EvaluationConfig.fourseasons(relative=True))
    assert list(m["recall"]["all"].values()) == pytest.approx([0.5, 1.0, 1.0])
    # the CLI on the submission folder against the GT folder (test splits without poses are skipped)
    from semloc.cli import main

    assert (
        main(
            [
                "evaluate",
                "--results",
                str(tmp_path / "shifted"),
                "--gt",
                str(fourseasons / "reference"),
                "--output",
                str(tmp_path / "eval"),
            ]
        )
        == 0
    )
    assert "| all | 2 | 50.0 | 100.0 | 100.0 |" in (tmp_path / "eval" / "recall.md").read_text()


def test_fourseasons_errors(fourseasons):
    with pytest.raises(DatasetFormatError, match="Pinhole"):
        write(fourseasons / "x/undistorted_calib_0.txt", "KannalaBrandt 1 2 3 4\n10 10\n")
        read_calibration(fourseasons / "x/undistorted_calib_0.txt")
    write(
        fourseasons / f"reference/RelocalizationFilesTrain/relocalizationFile_{TRAIN}.txt", "999 1585000000100000000\n"
    )
    with pytest.raises(DatasetFormatError, match="reference timestamp 999"):
        load_dataset(fourseasons)
    with pytest.raises(DatasetFormatError, match="nosuch"):
        load_dataset(fourseasons, sequences=["nosuch"])
    (fourseasons / "reference/poses.txt").write_text(f"{REF_TS[0]} 1 2 3 0 0 0\n")
    with pytest.raises(ValueError, match=r"poses.txt:1"):
        load_dataset(fourseasons)


def test_load_dataset_rejects_bad_arguments(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_dataset(tmp_path / "missing")
    with pytest.raises(ValueError, match="unknown dataset kind"):
        load_dataset(tmp_path, kind="kitti")


def test_unknown_folder_is_a_clear_error(tmp_path):
    (tmp_path / "photos").mkdir()
    with pytest.raises(DatasetFormatError, match="cannot tell the dataset kind"):
        load_dataset(tmp_path / "photos")


def test_cli_evaluate_against_a_dataset(fourseasons, tmp_path, capsys):
    from semloc.cli import main
    from semloc.io.poses import write_submission

    ds = load_dataset(fourseasons)
    est = {q.name: q.pose for q in ds.queries if q.pose is not None}
    first = sorted(est)[0]
    est[first] = Pose(est[first].R, est[first].t + [0, 0.3, 0])  # 30 cm off: fails 0.1 / 0.2 m
    write_submission(tmp_path / "res.txt", est, name_style="basename")
    assert (
        main(
            [
                "evaluate",
                "--results",
                str(tmp_path / "res.txt"),
                "--dataset",
                str(fourseasons),
                "--output",
                str(tmp_path / "eval"),
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "(4seasons)" in out and "| training | 2 | 50.0 | 50.0 | 100.0 |" in out
