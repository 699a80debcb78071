"""Pose files: the visuallocalization.net submission format, 4Seasons poses and relative-pose submissions.

Conventions (see also :mod:`semloc.geometry`):

* :class:`~semloc.geometry.Pose` is world → camera (``X_cam = R @ X_world + t``).
* **visuallocalization.net submission** (Aachen Day-Night, ...): one line per query,
  ``name qw qx qy qz tx ty tz``; the quaternion (w first) and ``t`` are the world → camera rotation and
  translation (``t`` is *not* the camera centre). The benchmark identifies Aachen queries by their
  basename (``IMG_20161227_173116.jpg``), others (RobotCar, CMU) by ``camera/basename``: see
  :func:`submission_name`.
* **4Seasons ``poses.txt``**: ``timestamp tx ty tz qx qy qz qw`` (quaternion w *last*; commas are
  accepted as separators) holding cam0 → world, i.e. the *inverse* of a semloc pose. The reader
  returns world → camera poses; the writer inverts back.
* **4Seasons relocalization files / relative-pose submission**: ``ref_ts q_ts [tx ty tz qx qy qz qw]``.
  The pose is ``T_query_from_ref``: it maps points from the reference frame's cam0 coordinates to the
  query's cam0 coordinates, ``T_query_from_ref = T_query_from_world @ T_world_from_ref``
  (:func:`relative_pose`). Given a reference pose, the query pose is
  ``T_query_from_world = T_query_from_ref @ T_ref_from_world`` (:func:`absolute_from_relative`).
  Ground-truth files carry the pose, test files only the two timestamps.

Every reader raises :class:`PoseFileError` naming the file and line of a malformed entry.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Literal

import numpy as np

from semloc.errors import SemlocError
from semloc.geometry import Pose, qvec_to_rotmat, rotmat_to_qvec
from semloc.io.atomic import atomic_write_text

NameStyle = Literal["full", "basename", "camera"]

#: significant digits written for every pose number (round-trips float64 to ~1e-15 relative)
_FMT = "{:.17g}"


class PoseFileError(SemlocError, ValueError):
    """A pose file is malformed; the message names the file and line."""


@dataclass(frozen=True)
class RelocalizationEntry:
    """One line of a 4Seasons relocalization file: a query frame and its reference frame."""

    ref_ts: str
    query_ts: str
    #: ``T_query_from_ref`` (see module docstring); None in files without poses (test splits)
    relative: Pose | None = None


# -- parsing helpers ---------------------------------------------------------------------------


def _lines(path: Path, sep_commas: bool = False) -> Iterator[tuple[int, list[str]]]:
    """(line number, fields) of every non-empty, non-comment line of ``path``."""
    if not path.exists():
        raise FileNotFoundError(f"pose file not found: {path}")
    for lineno, raw in enumerate(path.read_text().splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if sep_commas:
            line = line.replace(",", " ")
        yield lineno, line.split()


def _floats(path: Path, lineno: int, fields: list[str], what: str) -> np.ndarray:
    try:
        values = np.array([float(v) for v in fields], np.float64)
    except ValueError as err:
        raise PoseFileError(f"{path}:{lineno}: {what}: cannot parse numbers {fields} ({err})") from None
    if not np.all(np.isfinite(values)):
        raise PoseFileError(f"{path}:{lineno}: {what}: non-finite value in {fields}")
    return values


def _quaternion(path: Path, lineno: int, q: np.ndarray) -> np.ndarray:
    norm = float(np.linalg.norm(q))
    if norm < 1e-8:
        raise PoseFileError(f"{path}:{lineno}: zero quaternion")
    if abs(norm - 1.0) > 1e-2:
        raise PoseFileError(f"{path}:{lineno}: quaternion {q.tolist()} is not unit length (norm {norm:.6f})")
    return q / norm


def _fmt(values: Iterable[float]) -> str:
    return " ".join(_FMT.format(float(v)) for v in values)


# -- visuallocalization.net submission ---------------------------------------------------------


def submission_name(name: str, style: NameStyle = "basename") -> str:
    """The name a query is written under: ``full`` relative path, ``basename``, or ``camera`` (parent/basename)."""
    parts = PurePosixPath(name).parts
    if style == "full":
        return name
    if style == "basename":
        return parts[-1]
    if style == "camera":
        return "/".join(parts[-2:])
    raise ValueError(f"unknown submission name style {style!r}; use full, basename or camera")


def format_pose_line(name: str, pose: Pose) -> str:
    """``name qw qx qy qz tx ty tz`` (world → camera). The name may contain spaces: a reader takes
    everything before the last seven numbers as the name (tabs, line breaks and outer whitespace are refused)."""
    if name != name.strip() or any(c in name for c in "\t\r\n"):
        raise ValueError(f"image name {name!r} cannot be written to a pose file (tab, line break or outer whitespace)")
    return f"{name} {_fmt(pose.qvec)} {_fmt(pose.t)}"


def write_submission(path: str | Path, poses: dict[str, Pose], name_style: NameStyle = "full") -> Path:
    """Write poses in the visuallocalization.net format, sorted by name, atomically.

    ``name_style="basename"`` is what the Aachen Day-Night benchmark expects. Two queries mapping to the
    same written name are an error.
    """
    lines: dict[str, str] = {}
    for name in sorted(poses):
        out = submission_name(name, name_style)
        if out in lines:
            raise ValueError(f"{path}: two queries are written as {out!r} with name style {name_style!r}")
        lines[out] = format_pose_line(out, poses[name])
    return atomic_write_text(path, "".join(line + "\n" for line in lines.values()))


def read_submission(path: str | Path) -> dict[str, Pose]:
    """Read ``name qw qx qy qz tx ty tz`` lines → {name: world → camera pose}."""
    path = Path(path)
    poses: dict[str, Pose] = {}
    if not path.exists():
        raise FileNotFoundError(f"pose file not found: {path}")
    for lineno, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.rsplit(None, 7)  # the name is everything before the last seven numbers: it may hold spaces
        if len(fields) < 8:
            raise PoseFileError(f"{path}:{lineno}: expected 'name qw qx qy qz tx ty tz' (8 fields), got {len(fields)}")
        name, numbers = fields[0], fields[1:]
        values = _floats(path, lineno, numbers, "pose")
        if name in poses:
            raise PoseFileError(f"{path}:{lineno}: duplicate entry for {name!r}")
        q = _quaternion(path, lineno, values[:4])
        poses[name] = Pose(qvec_to_rotmat(q), values[4:])
    return poses


CSV_HEADER = ("name", "qw", "qx", "qy", "qz", "tx", "ty", "tz")


def read_csv_poses(path: str | Path) -> dict[str, Pose]:
    """CSV ``name,qw,qx,qy,qz,tx,ty,tz`` (world → camera, w first; an optional header line with these
    column names) → {name: pose}. Malformed lines raise :class:`PoseFileError` with ``file:line``."""
    path = Path(path)
    if not path.exists():
        raise PoseFileError(f"pose file not found: {path}")
    poses: dict[str, Pose] = {}
    for lineno, raw in enumerate(path.read_text().splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        fields = [f.strip() for f in line.split(",")]
        if [f.lower() for f in fields] == list(CSV_HEADER):
            continue
        if len(fields) != 8:
            raise PoseFileError(f"{path}:{lineno}: expected 'name,qw,qx,qy,qz,tx,ty,tz' (8 fields), got {len(fields)}")
        values = _floats(path, lineno, fields[1:], "pose")
        if fields[0] in poses:
            raise PoseFileError(f"{path}:{lineno}: duplicate entry for {fields[0]!r}")
        poses[fields[0]] = Pose(qvec_to_rotmat(_quaternion(path, lineno, values[:4])), values[4:])
    return poses


def line_of(path: str | Path, name: str) -> int:
    """The number of the first line of a pose file whose first field is ``name`` (0 if none)."""
    for lineno, raw in enumerate(Path(path).read_text().splitlines(), 1):
        first = raw.strip().replace(",", " ").split(maxsplit=1)
        if first and first[0] == name:
            return lineno
    return 0


# -- 4Seasons ----------------------------------------------------------------------------------


def _pose_from_t_xyzw(path: Path, lineno: int, values: np.ndarray) -> Pose:
    """``tx ty tz qx qy qz qw`` → the transform it describes (no inversion)."""
    t, q_xyzw = values[:3], values[3:7]
    q_wxyz = np.array([q_xyzw[3], q_xyzw[0], q_xyzw[1], q_xyzw[2]])
    return Pose(qvec_to_rotmat(_quaternion(path, lineno, q_wxyz)), t)


def _t_xyzw(pose: Pose) -> list[float]:
    w, x, y, z = rotmat_to_qvec(pose.R)
    return [*pose.t.tolist(), x, y, z, w]


def read_fourseasons_poses(path: str | Path) -> dict[str, Pose]:
    """4Seasons ``poses.txt`` (``ts tx ty tz qx qy qz qw``, cam0 → world) → {timestamp: world → camera pose}."""
    path = Path(path)
    poses: dict[str, Pose] = {}
    for lineno, fields in _lines(path, sep_commas=True):
        if len(fields) != 8:
            raise PoseFileError(f"{path}:{lineno}: expected 'timestamp tx ty tz qx qy qz qw', got {len(fields)} fields")
        cam_to_world = _pose_from_t_xyzw(path, lineno, _floats(path, lineno, fields[1:], "pose"))
        if fields[0] in poses:
            raise PoseFileError(f"{path}:{lineno}: duplicate timestamp {fields[0]}")
        poses[fields[0]] = cam_to_world.inverse()
    return poses


def write_fourseasons_poses(path: str | Path, poses: dict[str, Pose]) -> Path:
    """Write {timestamp: world → camera pose} as a 4Seasons ``poses.txt`` (cam0 → world), sorted by timestamp."""
    lines = [f"{ts} {_fmt(_t_xyzw(poses[ts].inverse()))}\n" for ts in sorted(poses)]
    return atomic_write_text(path, "".join(lines))


def relative_pose(ref: Pose, query: Pose) -> Pose:
    """``T_query_from_ref`` from two world → camera poses (the 4Seasons submission pose)."""
    return query * ref.inverse()


def absolute_from_relative(ref: Pose, relative: Pose) -> Pose:
    """The query's world → camera pose from its reference pose and ``T_query_from_ref``."""
    return relative * ref


def read_relocalization(path: str | Path) -> list[RelocalizationEntry]:
    """4Seasons relocalization file or relative-pose submission: ``ref_ts q_ts [tx ty tz qx qy qz qw]``."""
    path = Path(path)
    entries: list[RelocalizationEntry] = []
    for lineno, fields in _lines(path, sep_commas=True):
        if len(fields) == 2:
            entries.append(RelocalizationEntry(fields[0], fields[1]))
        elif len(fields) == 9:
            rel = _pose_from_t_xyzw(path, lineno, _floats(path, lineno, fields[2:], "relative pose"))
            entries.append(RelocalizationEntry(fields[0], fields[1], rel))
        else:
            raise PoseFileError(
                f"{path}:{lineno}: expected 'ref_ts q_ts' or 'ref_ts q_ts tx ty tz qx qy qz qw', got {len(fields)} fields"
            )
    return entries


def write_relocalization(path: str | Path, entries: Iterable[RelocalizationEntry]) -> Path:
    """Write a 4Seasons relative-pose submission (entries keep their order; poses are required)."""
    lines = []
    for e in entries:
        if e.relative is None:
            raise ValueError(f"{path}: entry {e.ref_ts} {e.query_ts} has no relative pose")
        lines.append(f"{e.ref_ts} {e.query_ts} {_fmt(_t_xyzw(e.relative))}\n")
    return atomic_write_text(path, "".join(lines))


# -- ground truth --------------------------------------------------------------------------------

DetectedPoseFormat = Literal["submission", "fourseasons", "relocalization", "colmap"]
PoseFormat = Literal["auto", DetectedPoseFormat]


def detect_pose_format(path: str | Path) -> DetectedPoseFormat:
    """Guess a pose file's format from its first entry (a folder is a COLMAP model)."""
    path = Path(path)
    if path.is_dir():
        return "colmap"
    for lineno, fields in _lines(path, sep_commas=True):
        if len(fields) == 9:
            return "relocalization"
        if len(fields) == 2:
            return "relocalization"
        if len(fields) == 8:
            try:
                float(fields[0])
            except ValueError:
                return "submission"
            return "fourseasons"
        raise PoseFileError(f"{path}:{lineno}: unrecognised pose line with {len(fields)} fields")
    raise PoseFileError(f"{path}: no pose entries")


def read_colmap_poses(path: str | Path) -> dict[str, Pose]:
    """{image name: world → camera pose} of a COLMAP model folder (text or binary)."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(path))
    return {img.name: Pose.from_pycolmap(img.cam_from_world()) for img in rec.images.values()}


def read_poses(path: str | Path, fmt: PoseFormat = "auto") -> dict[str, Pose]:
    """Read a ground-truth or result pose file into {name: world → camera pose}.

    Formats: ``submission`` (``name qw qx qy qz tx ty tz``), ``fourseasons`` (``poses.txt``, keyed by
    timestamp), ``colmap`` (a model folder), ``relocalization`` (keyed ``"ref_ts/q_ts"``, the values being
    the relative poses ``T_query_from_ref``). ``auto`` detects it from the first line.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"pose file not found: {path}")
    fmt = detect_pose_format(path) if fmt == "auto" else fmt
    if fmt == "submission":
        return read_submission(path)
    if fmt == "fourseasons":
        return read_fourseasons_poses(path)
    if fmt == "colmap":
        return read_colmap_poses(path)
    if fmt == "relocalization":
        out = {}
        for e in read_relocalization(path):
            if e.relative is None:
                raise PoseFileError(f"{path}: entry {e.ref_ts} {e.query_ts} has no pose (a test split file?)")
            out[f"{e.ref_ts}/{e.query_ts}"] = e.relative
        return out
    raise ValueError(f"unknown pose format {fmt!r}")
