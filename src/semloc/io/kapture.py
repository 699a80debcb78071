"""kapture folders (NAVER LABS' pivot format) read and written through the ``kapture`` package's own API.

A kapture folder keeps its images' cameras in ``sensors/sensors.txt``, which image each camera took
at which timestamp in ``sensors/records_camera.txt`` (paths relative to ``sensors/records_data/``),
and poses in ``sensors/trajectories.txt`` (world → device, quaternion w first — COLMAP's
convention, so no conversion), possibly of a rig (``sensors/rigs.txt``: rig → camera).

Camera models: kapture's camera types are COLMAP's models with the same parameter order, each
line prefixed by the image width and height; they map one to one onto :class:`semloc.geometry.Camera`.
kapture's ``UNKNOWN_CAMERA`` (no calibration) and names kapture does not know are refused with
one line naming ``sensors.txt`` and the sensor.

Only this module imports ``kapture`` (installed with ``--no-deps``: ``scripts/setup.sh``, extra ``kapture``).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from semloc.errors import SemlocError
from semloc.geometry import Camera, Pose
from semloc.io.names import check_name

#: the files of a kapture folder that semloc reads and writes, relative to the folder
SENSORS_FILE = "sensors/sensors.txt"
RECORDS_FILE = "sensors/records_camera.txt"
TRAJECTORIES_FILE = "sensors/trajectories.txt"
RIGS_FILE = "sensors/rigs.txt"
RECORDS_DATA = "sensors/records_data"

#: kapture camera types semloc maps onto COLMAP models (kapture's UNKNOWN_CAMERA is not among them)
KAPTURE_CAMERA_MODELS = (
    "SIMPLE_PINHOLE",
    "PINHOLE",
    "SIMPLE_RADIAL",
    "RADIAL",
    "OPENCV",
    "OPENCV_FISHEYE",
    "FULL_OPENCV",
    "FOV",
    "SIMPLE_RADIAL_FISHEYE",
    "RADIAL_FISHEYE",
    "THIN_PRISM_FISHEYE",
)


class KaptureFormatError(SemlocError, ValueError):
    """A kapture folder is missing a file or holds something semloc cannot use; the message names the file."""


@dataclass
class KaptureImage:
    """One camera record: the image (path relative to ``sensors/records_data``), when and by which
    camera sensor it was taken, that camera, and its pose (world → camera) when known."""

    name: str
    timestamp: int
    sensor_id: str
    camera: Camera
    pose: Pose | None = None
    sensor_name: str = ""


def is_kapture(folder: Path) -> bool:
    """Whether ``folder`` is a kapture folder (it has ``sensors/sensors.txt``)."""
    return (Path(folder) / SENSORS_FILE).is_file()


def _kapture():
    """The ``kapture`` package and its CSV module (a missing package names its install command)."""
    import kapture
    import kapture.io.csv

    return kapture, kapture.io.csv


def camera_from_kapture(sensor: Any, where: str, sensor_id: str) -> Camera:
    """A kapture camera sensor → :class:`Camera` (COLMAP model and parameter order)."""
    model = sensor.camera_type.name
    if model not in KAPTURE_CAMERA_MODELS:
        raise KaptureFormatError(
            f"{where}: sensor {sensor_id!r}: camera model {model} is not supported (known: {', '.join(KAPTURE_CAMERA_MODELS)})"
        )
    values = np.asarray(sensor.camera_params, np.float64)
    return Camera(model, int(values[0]), int(values[1]), values[2:])


def camera_to_kapture(camera: Camera, name: str = "") -> Any:
    """A :class:`Camera` → a kapture camera sensor (``[width, height, *params]``)."""
    kapture, _ = _kapture()
    if camera.model not in KAPTURE_CAMERA_MODELS:
        raise KaptureFormatError(f"camera model {camera.model} has no kapture camera type")
    params = [camera.width, camera.height, *camera.params.tolist()]
    return kapture.Camera(kapture.CameraType[camera.model], params, name=name or None)


def pose_to_kapture(pose: Pose) -> Any:
    kapture, _ = _kapture()
    return kapture.PoseTransform(r=pose.qvec.tolist(), t=pose.t.tolist())


def pose_from_kapture(transform: Any) -> Pose | None:
    """A kapture pose (world → device) → :class:`Pose`; None for a pose without rotation or translation."""
    if transform.r is None or transform.t is None:
        return None
    q = np.asarray(transform.r_raw, np.float64)
    t = np.asarray(transform.t_raw, np.float64)
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))) or np.linalg.norm(q) < 1e-8:
        raise ValueError(f"non-finite or zero pose {q.tolist()} {t.tolist()}")
    return Pose.from_qt(q / np.linalg.norm(q), t)


def _check_sensors(folder: Path) -> None:
    """Line checks of ``sensors.txt`` before kapture parses it (kapture's own errors are bare
    KeyErrors and assertions): every camera's model is one semloc knows, with kapture's number of values."""
    kapture, kcsv = _kapture()
    path = folder / SENSORS_FILE
    with open(path) as file:
        rows = kcsv.table_from_file(file)
    for row in rows:
        if len(row) < 3:
            raise KaptureFormatError(f"{path}: expected 'sensor_id, name, sensor_type, [params]+', got {row}")
        sensor_id, _, sensor_type, *params = row
        if sensor_type != "camera":
            continue
        model = params[0] if params else ""
        if model not in KAPTURE_CAMERA_MODELS:
            raise KaptureFormatError(
                f"{path}: sensor {sensor_id!r}: camera model {model!r} is not supported "
                f"(known: {', '.join(KAPTURE_CAMERA_MODELS)})"
            )
        expected = kapture.CAMERA_TYPE_PARAMS_COUNT_FROM_NAME[model]
        if len(params) - 1 != expected:
            raise KaptureFormatError(
                f"{path}: sensor {sensor_id!r}: {model} takes {expected} values (width, height, parameters), "
                f"got {len(params) - 1}"
            )
        try:
            values = [float(v) for v in params[1:]]
        except ValueError:
            raise KaptureFormatError(
                f"{path}: sensor {sensor_id!r}: cannot parse the camera values {params[1:]}"
            ) from None
        if not all(np.isfinite(values)) or values[0] <= 0 or values[1] <= 0:
            raise KaptureFormatError(f"{path}: sensor {sensor_id!r}: non-finite or non-positive camera values {values}")


def _load_kapture(folder: Path) -> Any:
    """kapture's own reader on ``folder``, for what semloc uses (features, matches and 3D points of
    the folder are left alone); its failures become one line naming the folder."""
    kapture, kcsv = _kapture()
    skip = [
        kapture.RecordsDepth,
        kapture.RecordsLidar,
        kapture.RecordsWifi,
        kapture.RecordsBluetooth,
        kapture.RecordsGnss,
        kapture.RecordsAccelerometer,
        kapture.RecordsGyroscope,
        kapture.RecordsMagnetic,
        kapture.Keypoints,
        kapture.Descriptors,
        kapture.GlobalFeatures,
        kapture.Matches,
        kapture.Points3d,
        kapture.Observations,
    ]
    try:
        return kcsv.kapture_from_dir(str(folder), skip_list=skip)
    except (ValueError, KeyError, AssertionError, TypeError, FileNotFoundError) as err:
        detail = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise KaptureFormatError(f"{folder}: kapture cannot read the folder: {detail}") from None


def _rig_poses(folder: Path, data: Any) -> dict[str, list[tuple[str, Pose]]]:
    """camera → [(rig, rig → camera)]: a record's pose is its camera's own trajectory, else its rig's
    composed with the rig → camera pose (as kapture's rigs_remove, without its numba compile at first use)."""
    rigs: dict[str, list[tuple[str, Pose]]] = {}
    for rig_id, rig in (data.rigs or {}).items():
        for sensor_id, transform in rig.items():
            try:
                cam_from_rig = pose_from_kapture(transform)
            except ValueError as err:
                raise KaptureFormatError(f"{folder / RIGS_FILE}: rig {rig_id!r}, sensor {sensor_id!r}: {err}") from None
            if cam_from_rig is None:
                raise KaptureFormatError(f"{folder / RIGS_FILE}: rig {rig_id!r}, sensor {sensor_id!r}: a partial pose")
            rigs.setdefault(sensor_id, []).append((rig_id, cam_from_rig))
    return rigs


def _record_pose(
    folder: Path, trajectories: Any, rigs: dict[str, list[tuple[str, Pose]]], timestamp: int, sensor_id: str
) -> Pose | None:
    """The world → camera pose of one record (its own trajectory, or its rig's), None without one."""
    if trajectories is None:
        return None
    device: str = sensor_id
    cam_from_device: Pose | None = Pose.identity()
    if (timestamp, sensor_id) not in trajectories:
        device, cam_from_device = next(
            ((rig, p) for rig, p in rigs.get(sensor_id, []) if (timestamp, rig) in trajectories), (device, None)
        )
    if cam_from_device is None or (timestamp, device) not in trajectories:
        return None
    where = f"{folder / TRAJECTORIES_FILE}: {(timestamp, device)}"
    try:
        device_pose = pose_from_kapture(trajectories[timestamp, device])
    except ValueError as err:
        raise KaptureFormatError(f"{where}: {err}") from None
    if device_pose is None:
        raise KaptureFormatError(f"{where}: a pose without rotation or translation")
    return cam_from_device * device_pose


def read_kapture(folder: str | Path) -> list[KaptureImage]:
    """Every camera record of the kapture ``folder`` with its camera and pose (rig poses composed
    with the rig's camera poses; None where the trajectories have none), sorted by name."""
    folder = Path(folder)
    if not is_kapture(folder):
        raise KaptureFormatError(f"{folder}: not a kapture folder (no {SENSORS_FILE})")
    if not (folder / RECORDS_FILE).is_file():
        raise KaptureFormatError(f"{folder}: no {RECORDS_FILE} (which camera took which image)")
    _check_sensors(folder)
    data = _load_kapture(folder)
    rigs = _rig_poses(folder, data)
    cameras: dict[str, Camera] = {}
    images: list[KaptureImage] = []
    seen: dict[str, tuple[int, str]] = {}
    where = f"{folder / RECORDS_FILE}"
    for timestamp, sensor_id in sorted(data.records_camera.key_pairs()):
        name = check_name(data.records_camera[timestamp, sensor_id], where)
        if name in seen:
            raise KaptureFormatError(
                f"{where}: image {name!r} is recorded twice ({seen[name]} and {(timestamp, sensor_id)})"
            )
        seen[name] = (timestamp, sensor_id)
        sensor = data.sensors.get(sensor_id) if data.sensors is not None else None
        if sensor is None or sensor.sensor_type != "camera":
            raise KaptureFormatError(
                f"{where}: image {name!r} is recorded by {sensor_id!r}, not a camera of {SENSORS_FILE}"
            )
        if sensor_id not in cameras:
            cameras[sensor_id] = camera_from_kapture(sensor, str(folder / SENSORS_FILE), sensor_id)
        pose = _record_pose(folder, data.trajectories, rigs, timestamp, sensor_id)
        images.append(KaptureImage(name, int(timestamp), sensor_id, cameras[sensor_id], pose, sensor.name or ""))
    return sorted(images, key=lambda im: im.name)


def write_kapture(folder: str | Path, images: Iterable[KaptureImage]) -> Path:
    """``sensors.txt`` (one camera sensor per sensor id), ``records_camera.txt`` (every image) and
    ``trajectories.txt`` (the images with a pose) of ``folder``, written by kapture. Returns the
    trajectories file. The images themselves are not copied."""
    kapture, kcsv = _kapture()
    folder = Path(folder)
    sensors = kapture.Sensors()
    records = kapture.RecordsCamera()
    trajectories = kapture.Trajectories()
    cameras: dict[str, Camera] = {}
    for im in images:
        if "," in im.name or "," in im.sensor_id or im.name != im.name.strip():
            raise KaptureFormatError(
                f"{folder}: image {im.name!r} / sensor {im.sensor_id!r}: kapture files are comma-separated"
            )
        known = cameras.get(im.sensor_id)
        if known is None:
            cameras[im.sensor_id] = im.camera
            sensors[im.sensor_id] = camera_to_kapture(im.camera, im.sensor_name)
        elif known.model != im.camera.model or not np.array_equal(known.params, im.camera.params):
            raise KaptureFormatError(f"{folder}: sensor {im.sensor_id!r} is given two different cameras")
        if (im.timestamp, im.sensor_id) in records:
            raise KaptureFormatError(f"{folder}: two images at timestamp {im.timestamp} of sensor {im.sensor_id!r}")
        records[im.timestamp, im.sensor_id] = im.name
        if im.pose is not None:
            trajectories[im.timestamp, im.sensor_id] = pose_to_kapture(im.pose)
    (folder / "sensors").mkdir(parents=True, exist_ok=True)
    kcsv.kapture_to_dir(
        str(folder), kapture.Kapture(sensors=sensors, records_camera=records, trajectories=trajectories)
    )
    return folder / TRAJECTORIES_FILE


def camera_ids(cameras: Iterable[Camera]) -> list[str]:
    """A sensor id per camera: equal cameras (model, size, parameters) share one, numbered ``cam0``, ``cam1``..."""
    ids: list[str] = []
    keys: dict[tuple, str] = {}
    for cam in cameras:
        key = (cam.model, cam.width, cam.height, tuple(cam.params.tolist()))
        if key not in keys:
            keys[key] = f"cam{len(keys)}"
        ids.append(keys[key])
    return ids
