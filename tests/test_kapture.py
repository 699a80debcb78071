"""kapture in and out: the ``kapture`` dataset kind, ``semloc map build --kapture``, ``semloc localize
--format kapture`` and the pipeline's kapture submission.

Real data: tests/data/lund_door (12 photos of a door and their COLMAP ground truth, downscaled; its
README gives the origin and licence), turned into kapture here by :func:`lund_to_kapture`, written
with the ``kapture`` package's own API (not semloc's writer): the photos DSC_0004, DSC_0008 and
DSC_0011 are the queries, the other nine the mapping images.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import kapture
import kapture.io.csv as kcsv
import numpy as np
import pytest

from semloc.datasets import detect_kind, load_dataset, reader_for
from semloc.datasets.colmap import read_colmap_model
from semloc.datasets.kapture import load_kapture
from semloc.errors import SemlocError
from semloc.geometry import Camera, Pose, pose_error
from semloc.io.kapture import KaptureImage, read_kapture, write_kapture
from semloc.io.poses import read_submission
from test_ownplace import LUND_IMAGES, LUND_MODEL, SET_FAST, cli, gt_camera, gt_poses, intrinsics_json

QUERIES = ["DSC_0004.JPG", "DSC_0008.JPG", "DSC_0011.JPG"]
SENSOR = "nikon_d60"


def kapture_pose(pose: Pose) -> kapture.PoseTransform:
    return kapture.PoseTransform(r=pose.qvec.tolist(), t=pose.t.tolist())


def lund_to_kapture(dst: Path, query_poses: bool = True, parts: dict[str, list[str]] | None = None) -> Path:
    """The Lund door as a split kapture dataset (``mapping/`` + ``query/``, or the query ``parts``
    given), written with kapture's API from the COLMAP model as pycolmap reads it; the photos are
    copied into each part's records_data."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(LUND_MODEL))
    images = sorted(rec.images.values(), key=lambda im: im.name)
    parts = parts or {"query": QUERIES}
    mapping = sorted(im.name for im in images if im.name not in QUERIES)
    for part, names in {"mapping": mapping, **parts}.items():
        sensors, records, trajectories = kapture.Sensors(), kapture.RecordsCamera(), kapture.Trajectories()
        data = dst / part / "sensors" / "records_data"
        data.mkdir(parents=True)
        chosen = [im for im in images if im.name in names]
        for timestamp, im in enumerate(chosen, start=1000):
            cam = rec.cameras[im.camera_id]
            sensors[SENSOR] = kapture.Camera(
                cam.model.name, [cam.width, cam.height, *np.asarray(cam.params).tolist()], name="Nikon D60"
            )
            records[timestamp, SENSOR] = im.name
            if part == "mapping" or query_poses:
                rigid = im.cam_from_world()
                x, y, z, w = np.asarray(rigid.rotation.quat, np.float64)
                trajectories[timestamp, SENSOR] = kapture.PoseTransform(
                    r=[w, x, y, z], t=np.asarray(rigid.translation, np.float64)
                )
            shutil.copy(LUND_IMAGES / im.name, data / im.name)
        kcsv.kapture_to_dir(
            str(dst / part), kapture.Kapture(sensors=sensors, records_camera=records, trajectories=trajectories)
        )
    return dst


@pytest.fixture(scope="module")
def lund_kapture(tmp_path_factory) -> Path:
    return lund_to_kapture(tmp_path_factory.mktemp("lund-kapture") / "lund")


def assert_same_pose(a: Pose, b: Pose, tol: float = 1e-9) -> None:
    assert np.allclose(a.R, b.R, atol=tol) and np.allclose(a.t, b.t, atol=tol), (a, b)


# -- reading ---------------------------------------------------------------------------------------


def test_lund_kapture_reads_back_the_colmap_cameras_and_poses(lund_kapture):
    assert detect_kind(lund_kapture) == "kapture"
    ds = load_dataset(lund_kapture)
    cameras, poses = read_colmap_model(LUND_MODEL)
    assert ds.image_dir == lund_kapture
    assert len(ds.references) == 9 and len(ds.queries) == 3
    prefix = {"mapping": "mapping/sensors/records_data/", "query": "query/sensors/records_data/"}
    for part, recs in (("mapping", ds.references), ("query", ds.queries)):
        for rec in recs:
            assert rec.name.startswith(prefix[part]) and (ds.image_dir / rec.name).is_file()
            colmap_name = rec.name[len(prefix[part]) :]
            assert (colmap_name in QUERIES) == (part == "query")
            cam = cameras[colmap_name]
            assert (rec.camera.model, rec.camera.width, rec.camera.height) == (cam.model, cam.width, cam.height)
            assert np.array_equal(rec.camera.params, cam.params)
            assert rec.pose is not None
            assert_same_pose(rec.pose, poses[colmap_name])
            assert rec.sequence == SENSOR
    assert {q.condition for q in ds.queries} == {"query"}
    assert [q.timestamp for q in ds.queries] == ["1000", "1001", "1002"]
    # one part alone: names are the records' image paths, relative to its records_data
    mapping = load_kapture(lund_kapture, parts=["mapping"])
    assert mapping.image_dir == lund_kapture / "mapping" / "sensors" / "records_data"
    assert sorted(r.name for r in mapping.references) == sorted(set(poses) - set(QUERIES))
    assert not mapping.queries


def test_queries_without_poses(tmp_path):
    ds = load_dataset(lund_to_kapture(tmp_path / "k", query_poses=False))
    assert len(ds.queries) == 3 and all(q.pose is None for q in ds.queries)
    assert all(r.pose is not None for r in ds.references)


def test_single_kapture_folder_with_a_rig(tmp_path):
    """One kapture folder (no parts): posed records are references, the others queries; a rig's
    trajectory is composed with the rig → camera pose (kapture's rigs_remove)."""
    root = tmp_path / "single"
    (root / "sensors" / "records_data" / "left").mkdir(parents=True)
    cam = gt_camera()
    sensors = kapture.Sensors()
    sensors["left"] = kapture.Camera(cam.model, [cam.width, cam.height, *cam.params.tolist()])
    rigs = kapture.Rigs()
    rig_from_world_truth = gt_poses()
    cam_from_rig = Pose.from_qt(
        np.array([0.98, 0.1, -0.15, 0.05]) / np.linalg.norm([0.98, 0.1, -0.15, 0.05]), [0.2, 0, 0]
    )
    rigs["rig", "left"] = kapture_pose(cam_from_rig)
    records, trajectories = kapture.RecordsCamera(), kapture.Trajectories()
    names = ["DSC_0001.JPG", "DSC_0002.JPG", "DSC_0003.JPG"]
    for ts, name in enumerate(names):
        shutil.copy(LUND_IMAGES / name, root / "sensors" / "records_data" / "left" / name)
        records[ts, "left"] = f"left/{name}"
        if ts < 2:
            trajectories[ts, "rig"] = kapture_pose(rig_from_world_truth[name])
    kcsv.kapture_to_dir(
        str(root), kapture.Kapture(sensors=sensors, rigs=rigs, records_camera=records, trajectories=trajectories)
    )
    ds = load_dataset(root)
    assert ds.meta["kind"] == "kapture" and ds.image_dir == root / "sensors" / "records_data"
    assert [r.name for r in ds.references] == ["left/DSC_0001.JPG", "left/DSC_0002.JPG"]
    assert [q.name for q in ds.queries] == ["left/DSC_0003.JPG"] and ds.queries[0].pose is None
    for rec, name in zip(ds.references, names, strict=False):
        assert rec.pose is not None
        assert_same_pose(rec.pose, cam_from_rig * rig_from_world_truth[name], tol=1e-6)


# -- writing ---------------------------------------------------------------------------------------


def test_write_then_read_with_kaptures_own_reader(tmp_path):
    """semloc's writer → kapture.io.csv.kapture_from_dir: the same sensors, records and poses; and
    back through semloc's reader unchanged."""
    cams = [gt_camera(), Camera("OPENCV", 640, 480, [500.5, 501.25, 319.5, 239.5, 0.01, -0.002, 1e-4, -2e-4])]
    poses = gt_poses()
    images = [
        KaptureImage(f"seq/{name}", 10 * i, f"cam{i % 2}", cams[i % 2], poses[name] if i % 3 else None)
        for i, name in enumerate(sorted(poses))
    ]
    write_kapture(tmp_path / "k", images)
    data = kcsv.kapture_from_dir(str(tmp_path / "k"))
    assert set(data.sensors) == {"cam0", "cam1"}
    for i, cam in enumerate(cams):
        sensor = data.sensors[f"cam{i}"]
        assert sensor.camera_type.name == cam.model
        assert sensor.camera_params == [cam.width, cam.height, *cam.params.tolist()]
    assert len(list(data.records_camera.key_pairs())) == len(images)
    for im in images:
        assert data.records_camera[im.timestamp, im.sensor_id] == im.name
        if im.pose is None:
            assert (im.timestamp, im.sensor_id) not in data.trajectories
        else:
            got = data.trajectories[im.timestamp, im.sensor_id]
            assert np.allclose(got.r_raw, im.pose.qvec, atol=1e-12) and np.allclose(got.t_raw, im.pose.t, atol=1e-12)
    back = read_kapture(tmp_path / "k")
    assert [b.name for b in back] == sorted(im.name for im in images)
    by_name = {im.name: im for im in images}
    for b in back:
        im = by_name[b.name]
        assert (b.timestamp, b.sensor_id, b.camera.model) == (im.timestamp, im.sensor_id, im.camera.model)
        assert np.array_equal(b.camera.params, im.camera.params)
        assert (b.pose is None) == (im.pose is None)
        if b.pose is not None and im.pose is not None:
            assert_same_pose(b.pose, im.pose, tol=1e-12)


def test_submissions_of_a_kapture_dataset(lund_kapture, tmp_path):
    """The pipeline's submissions for the kapture kind: submission.txt by image path and a kapture
    folder with the query part's sensors, records (timestamps, sensor ids) and the estimates."""
    ds = load_dataset(lund_kapture)
    estimates = {q.name: q.pose for q in ds.queries[:2] if q.pose is not None}
    written = reader_for(ds).write_submissions(ds, estimates, tmp_path)
    assert written == [tmp_path / "submission.txt", tmp_path / "kapture" / "sensors" / "trajectories.txt"]
    sub = read_submission(tmp_path / "submission.txt")
    assert sorted(sub) == QUERIES[:2]
    data = kcsv.kapture_from_dir(str(tmp_path / "kapture"))
    query = kcsv.kapture_from_dir(str(lund_kapture / "query"))
    assert dict(data.records_camera.items()) == dict(query.records_camera.items())
    assert data.sensors[SENSOR].sensor_params == query.sensors[SENSOR].sensor_params
    assert sorted(data.trajectories.key_pairs()) == [(1000, SENSOR), (1001, SENSOR)]
    for (ts, sid), name in zip(sorted(data.trajectories.key_pairs()), QUERIES[:2], strict=True):
        got = data.trajectories[ts, sid]
        assert_same_pose(Pose.from_qt(got.r_raw, got.t_raw), gt_poses()[name])


def test_several_query_parts(tmp_path):
    """query_day/ and query_night/: conditions from the part names, one results kapture per part."""
    root = lund_to_kapture(tmp_path / "k", parts={"query_day": QUERIES[:2], "query_night": QUERIES[2:]})
    ds = load_dataset(root)
    assert {q.name: q.condition for q in ds.queries} == {
        "query_day/sensors/records_data/DSC_0004.JPG": "day",
        "query_day/sensors/records_data/DSC_0008.JPG": "day",
        "query_night/sensors/records_data/DSC_0011.JPG": "night",
    }
    estimates = {q.name: q.pose for q in ds.queries if q.pose is not None}
    written = reader_for(ds).write_submissions(ds, estimates, tmp_path / "out")
    assert written[1:] == [
        tmp_path / "out" / "kapture" / part / "sensors" / "trajectories.txt" for part in ("query_day", "query_night")
    ]
    for part, names in (("query_day", QUERIES[:2]), ("query_night", QUERIES[2:])):
        data = kcsv.kapture_from_dir(str(tmp_path / "out" / "kapture" / part))
        assert sorted(data.records_camera[ts, sid] for ts, sid in data.trajectories.key_pairs()) == names
    assert sorted(read_submission(written[0])) == QUERIES


# -- bad input -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "line, what",
    [
        ("{s}, Nikon D60, camera, EQUIRECTANGULAR, 648, 968, 1217.69, 324, 484", "camera model 'EQUIRECTANGULAR'"),
        ("{s}, Nikon D60, camera, UNKNOWN_CAMERA, 648, 968", "camera model 'UNKNOWN_CAMERA'"),
        ("{s}, Nikon D60, camera, SIMPLE_RADIAL, 648, 968, 1217.69, 324, 484", "SIMPLE_RADIAL takes 6 values"),
        ("{s}, Nikon D60, camera, PINHOLE, 648, 968, nan, 1217, 324, 484", "non-finite"),
    ],
)
def test_unsupported_cameras_give_one_line_errors(lund_kapture, tmp_path, caplog, line, what):
    root = tmp_path / "bad"
    shutil.copytree(lund_kapture, root)
    sensors = root / "query" / "sensors" / "sensors.txt"
    lines = sensors.read_text().splitlines()
    sensors.write_text("\n".join([*lines[:2], line.format(s=SENSOR)]) + "\n")
    with pytest.raises(SemlocError) as err:
        load_dataset(root)
    msg = str(err.value)
    assert msg.startswith(f"{sensors}: sensor '{SENSOR}': ") and what in msg and "\n" not in msg
    with caplog.at_level(logging.ERROR, logger="semloc"):
        assert cli("run", "--dataset", root, "--output", tmp_path / "out") == 2
    errors = [r.getMessage() for r in caplog.records if r.levelno == logging.ERROR]
    assert errors == [msg]


def test_other_bad_kapture_inputs(lund_kapture, tmp_path):
    root = tmp_path / "bad"
    shutil.copytree(lund_kapture, root)
    (root / "mapping" / "sensors" / "records_data" / "DSC_0001.JPG").unlink()
    with pytest.raises(SemlocError, match=r"records_camera.txt: image 'DSC_0001.JPG' is not in .*records_data$"):
        load_dataset(root)
    shutil.copy(LUND_IMAGES / "DSC_0001.JPG", root / "mapping" / "sensors" / "records_data" / "DSC_0001.JPG")
    traj = root / "mapping" / "sensors" / "trajectories.txt"
    traj.write_text("\n".join(ln for ln in traj.read_text().splitlines() if not ln.strip().startswith("1003,")) + "\n")
    with pytest.raises(SemlocError, match=r"1 mapping image\(s\) have no pose in trajectories.txt"):
        load_dataset(root)
    traj.write_text(traj.read_text() + "    1003, nikon_d60, nan, 0, 0, 0, 1, 2, 3\n")
    with pytest.raises(SemlocError, match=r"trajectories.txt: \(1003, 'nikon_d60'\): non-finite or zero pose"):
        load_dataset(root)
    records = root / "query" / "sensors" / "records_camera.txt"
    records.write_text(
        records.read_text().replace("DSC_0004.JPG", "../../../mapping/sensors/records_data/DSC_0001.JPG")
    )
    shutil.copy(lund_kapture / "mapping" / "sensors" / "trajectories.txt", traj)
    with pytest.raises(SemlocError, match=r"query/sensors/records_camera.txt: image name '\.\./\.\./"):
        load_dataset(root)
    with pytest.raises(SemlocError, match="no kapture part 'query_night'"):
        load_kapture(lund_kapture, parts=["query_night"])
    assert cli("map", "build", "--kapture", lund_kapture, "--images", LUND_IMAGES, "--output", tmp_path / "m") == 2
    assert cli("map", "build", "--colmap", LUND_MODEL, "--output", tmp_path / "m") == 2
    assert not (tmp_path / "m").exists()


# -- end to end ------------------------------------------------------------------------------------


@pytest.mark.slow  # the whole pipeline on 12 photos: 34 s on the loaded shared machine
def test_semloc_run_on_a_kapture_dataset(lund_kapture, tmp_path):
    out = tmp_path / "run"
    assert cli("run", "--dataset", lund_kapture, "--output", out, *SET_FAST) == 0
    summary = json.loads((out / "result.json").read_text())
    run_dir = out / "runs" / summary["config_hash"]
    assert summary["submissions"] == [
        str(run_dir / "submission.txt"),
        str(run_dir / "kapture" / "sensors" / "trajectories.txt"),
    ]
    assert summary["metrics"]["num_missing"]["all"] == 0
    assert summary["metrics"]["recall"]["query"]["0.25m,2deg"] == 1.0
    data = kcsv.kapture_from_dir(str(run_dir / "kapture"))
    gt = gt_poses()
    assert len(list(data.trajectories.key_pairs())) == 3
    for ts, sid in data.trajectories.key_pairs():
        name = data.records_camera[ts, sid]
        got = data.trajectories[ts, sid]
        dt, dr = pose_error(Pose.from_qt(got.r_raw, got.t_raw), gt[name])
        assert dt < 0.05 and dr < 0.5, (name, dt, dr)
    assert sorted(read_submission(run_dir / "submission.txt")) == QUERIES
    # the query part's timestamps and sensor ids
    assert sorted(data.trajectories.key_pairs()) == [(1000, SENSOR), (1001, SENSOR), (1002, SENSOR)]


def _colmap_model_without(dst: Path, names: list[str]) -> Path:
    """The ground-truth text model without ``names``."""
    dst.mkdir(parents=True)
    shutil.copy(LUND_MODEL / "cameras.txt", dst / "cameras.txt")
    shutil.copy(LUND_MODEL / "points3D.txt", dst / "points3D.txt")
    lines = [ln for ln in (LUND_MODEL / "images.txt").read_text().splitlines() if not ln.startswith("#")]
    kept = [f"{lines[i]}\n\n" for i in range(0, len(lines), 2) if lines[i].split()[-1] not in names]
    (dst / "images.txt").write_text("".join(kept))
    return dst


@pytest.mark.slow  # two SIFT maps of 9 photos and 6 localizations: 60 s on the loaded shared machine
def test_a_kapture_map_localizes_like_the_colmap_map(lund_kapture, tmp_path):
    """``map build --kapture`` and ``map build --colmap`` over the same nine photos and poses give maps
    that localize the three held-out photos to the same poses; ``localize --format kapture`` writes
    a folder kapture's reader loads."""
    kmap, cmap = tmp_path / "kapture-map", tmp_path / "colmap-map"
    assert cli("map", "build", "--kapture", lund_kapture, "--output", kmap, *SET_FAST) == 0
    model = _colmap_model_without(tmp_path / "model", QUERIES)
    assert cli("map", "build", "--images", LUND_IMAGES, "--colmap", model, "--output", cmap, *SET_FAST) == 0
    photos = [LUND_IMAGES / n for n in QUERIES]
    cam = intrinsics_json(gt_camera())
    kout, cout = tmp_path / "loc-kapture", tmp_path / "loc.txt"
    assert cli("localize", "--map", kmap, *photos, "--intrinsics", cam, "--output", kout, "--format", "kapture") == 0
    assert cli("localize", "--map", cmap, *photos, "--intrinsics", cam, "--output", cout, "--format", "txt") == 0
    from_colmap = read_submission(cout)
    assert sorted(from_colmap) == QUERIES
    data = kcsv.kapture_from_dir(str(kout))
    assert list(data.sensors) == ["cam0"] and data.sensors["cam0"].camera_type.name == "SIMPLE_RADIAL"
    assert sorted(data.records_camera.key_pairs()) == [(0, "cam0"), (1, "cam0"), (2, "cam0")]
    records = [json.loads(line) for line in kout.with_name(kout.name + ".jsonl").read_text().splitlines()]
    assert [r["name"] for r in records] == QUERIES and all(r["success"] for r in records)
    gt = gt_poses()
    for ts, name in enumerate(QUERIES):
        assert data.records_camera[ts, "cam0"] == name
        got = data.trajectories[ts, "cam0"]
        est = Pose.from_qt(got.r_raw, got.t_raw)
        assert_same_pose(est, Pose.from_qt(records[ts]["qvec"], records[ts]["tvec"]), tol=1e-9)
        dt, dr = pose_error(est, from_colmap[name])
        dt_gt, dr_gt = pose_error(est, gt[name])
        logging.getLogger(__name__).info(
            "%s: kapture map vs colmap map %.2e units %.2e deg; vs ground truth %.4f units %.4f deg",
            name,
            dt,
            dr,
            dt_gt,
            dr_gt,
        )
        assert dt < 1e-6 and dr < 1e-3, (name, dt, dr)
        assert dt_gt < 0.05 and dr_gt < 0.5, (name, dt_gt, dr_gt)
