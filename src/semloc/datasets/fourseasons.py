"""4Seasons relocalization (the MLAD challenge layout used by hloc and the thesis).

::

    ROOT/
      reference/                                   the mapping sequence
        poses.txt                                  'timestamp tx ty tz qx qy qz qw' (cam0 → world)
        Calibration/undistorted_calib_0.txt        'Pinhole fx fy cx cy 0' then 'width height'
        undistorted_images/cam0/<timestamp>.png
        RelocalizationFilesTrain/relocalizationFile_recording_2020-03-24_17-36-22.txt
        RelocalizationFilesVal/relocalizationFile_recording_2020-03-03_12-03-23.txt
        RelocalizationFilesTest/relocalizationFile_recording_2020-03-24_17-45-31_{hard,moderate,easy}.txt
      training/ validation/ test0/ test1/           query sequences
        Calibration/undistorted_calib_0.txt
        undistorted_images/cam0/<timestamp>.png
        poses.txt                                  (optional)

Relocalization files list ``ref_ts q_ts`` (test) or ``ref_ts q_ts tx ty tz qx qy qz qw`` (training /
validation: the ground-truth ``T_query_from_ref``, see :mod:`semloc.io.poses`). A query's ground truth
is ``T_query_from_ref @ T_ref_from_world``; without a relative pose it comes from the query sequence's
``poses.txt`` if there is one, else it is None (secret). The condition of a query is the split of its
file (``hard`` / ``moderate`` / ``easy``; the easiest wins when a query is in several, as in hloc) or the
sequence name. Image names are relative to ROOT: ``<sequence>/undistorted_images/cam0/<ts>.png``.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from semloc.datasets.base import DATASETS, DatasetReader, ImageRecord, LocalizationDataset
from semloc.datasets.common import DatasetFormatError, finite_values, first_existing
from semloc.geometry import Camera, Pose
from semloc.io.poses import (
    RelocalizationEntry,
    absolute_from_relative,
    read_fourseasons_poses,
    read_relocalization,
    relative_pose,
    write_relocalization,
)

logger = logging.getLogger(__name__)

#: the recordings behind the MLAD challenge's query sequence folders
MLAD_SEQUENCES = {
    "training": "recording_2020-03-24_17-36-22",
    "validation": "recording_2020-03-03_12-03-23",
    "test0": "recording_2020-03-24_17-45-31",
    "test1": "recording_2020-04-23_19-37-00",
}
SPLITS = ("hard", "moderate", "easy")  # later ones win, as in hloc
RELOC_GLOB = "Relocalization*/relocalizationFile_*.txt"
IMAGE_SUBDIR = "undistorted_images/cam0"


def read_calibration(path: str | Path) -> Camera:
    """A 4Seasons ``undistorted_calib_*.txt``: ``Pinhole fx fy cx cy [0]`` then ``width height``."""
    path = Path(path)
    if not path.exists():
        raise DatasetFormatError(f"calibration file not found: {path}")
    lines = [line.split() for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")]
    if len(lines) < 2 or len(lines[0]) < 5 or len(lines[1]) < 2:
        raise DatasetFormatError(f"{path}: expected 'Pinhole fx fy cx cy 0' and 'width height' lines")
    if lines[0][0].lower() != "pinhole":
        raise DatasetFormatError(
            f"{path}:1: only the undistorted Pinhole calibration is supported, got {lines[0][0]!r}"
        )
    try:
        fx, fy, cx, cy = (float(v) for v in lines[0][1:5])
        width, height = int(lines[1][0]), int(lines[1][1])
    except ValueError as err:
        raise DatasetFormatError(f"{path}: cannot parse calibration numbers ({err})") from None
    finite_values([fx, fy, cx, cy], f"{path}:1", "fx fy cx cy")
    if width <= 0 or height <= 0:
        raise DatasetFormatError(f"{path}:2: image size {width}x{height} must be positive")
    return Camera.pinhole(fx, fy, cx, cy, width, height)


def _calibration(seq_dir: Path, root: Path) -> Path:
    found = first_existing(
        seq_dir / "Calibration" / "undistorted_calib_0.txt",
        seq_dir / "calibration" / "undistorted_calib_0.txt",
        root / "calibration" / "undistorted_calib_0.txt",
        root / "Calibration" / "undistorted_calib_0.txt",
    )
    if found is None:
        raise DatasetFormatError(f"{seq_dir}: no Calibration/undistorted_calib_0.txt")
    return found


def image_name(sequence: str, ts: str) -> str:
    return f"{sequence}/{IMAGE_SUBDIR}/{ts}.png"


def _split_of(path: Path) -> str | None:
    m = re.search(r"_(hard|moderate|easy)\.txt$", path.name)
    return m.group(1) if m else None


def _sequence_of(path: Path, sequences: list[str]) -> str | None:
    """The query sequence folder a relocalization file belongs to."""
    for seq in sequences:
        recording = MLAD_SEQUENCES.get(seq, seq)
        if recording in path.name:
            return seq
    return None


def _reference_dir(root: Path) -> Path:
    if (root / "reference" / "poses.txt").exists():
        return root / "reference"
    if (root / "poses.txt").exists():
        return root
    raise DatasetFormatError(f"{root}: no reference/poses.txt (4Seasons layout)")


def is_fourseasons(root: Path) -> bool:
    return (root / "reference" / "poses.txt").exists() or (
        (root / "poses.txt").exists() and (root / IMAGE_SUBDIR).is_dir()
    )


def read_stereo_extrinsics(path: str | Path) -> Pose:
    """``undistorted_calib_stereo.txt``: the 4×4 matrix ``T_cam1_from_cam0``."""
    path = Path(path)
    if not path.exists():
        raise DatasetFormatError(f"stereo calibration file not found: {path}")
    try:
        T = np.loadtxt(path, dtype=np.float64)
    except ValueError as err:
        raise DatasetFormatError(f"{path}: cannot parse the 4x4 stereo transform ({err})") from None
    finite_values(np.ravel(T), str(path), "stereo transform")
    if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        raise DatasetFormatError(f"{path}: expected a 4x4 rigid transform, got shape {T.shape}")
    return Pose.from_matrix(T)


def _cam1_references(ref_dir: Path, root: Path, refs: list[ImageRecord]) -> list[ImageRecord]:
    """cam1 reference images: pose ``T_cam1_from_cam0 @ T_cam0_from_world``, camera from ``undistorted_calib_1.txt``."""
    calib0 = _calibration(ref_dir, root)
    cam1 = read_calibration(calib0.with_name("undistorted_calib_1.txt"))
    T_1_0 = read_stereo_extrinsics(calib0.with_name("undistorted_calib_stereo.txt"))
    out = []
    for r in refs:
        name = r.name.replace(f"{IMAGE_SUBDIR}/", "undistorted_images/cam1/")
        out.append(ImageRecord(name, cam1, T_1_0 * r.pose, r.sequence, "reference", r.timestamp))  # type: ignore[operator]
    return out


def load_fourseasons(root: str | Path, sequences: list[str] | None = None, stereo: bool = False) -> LocalizationDataset:
    """4Seasons reference + query sequences → :class:`LocalizationDataset` (see the module docstring).

    ``sequences`` restricts the query sequences (folder names, e.g. ``["training"]``). ``stereo`` adds
    the cam1 reference images (as hloc's 4Seasons reference model does); queries are cam0 only.
    """
    root = Path(root)
    ref_dir = _reference_dir(root)
    ref_prefix = "" if ref_dir == root else f"{ref_dir.name}/"
    ref_poses = read_fourseasons_poses(ref_dir / "poses.txt")
    ref_cam = read_calibration(_calibration(ref_dir, root))
    refs = [
        ImageRecord(f"{ref_prefix}{IMAGE_SUBDIR}/{ts}.png", ref_cam, pose, ref_dir.name, "reference", ts)
        for ts, pose in sorted(ref_poses.items())
    ]
    ref_by_ts = {r.timestamp: r for r in refs}  # cam0: the frames relocalization files refer to
    if stereo:
        refs = refs + _cam1_references(ref_dir, root, refs)
    available = sorted(p.name for p in root.iterdir() if p.is_dir() and p != ref_dir and (p / IMAGE_SUBDIR).is_dir())
    wanted = available if sequences is None else [s for s in sequences if s in available]
    if sequences is not None and len(wanted) != len(sequences):
        missing = sorted(set(sequences) - set(available))
        raise DatasetFormatError(f"{root}: query sequence(s) {missing} not found (have {available})")
    reloc_files = sorted(set(ref_dir.glob(RELOC_GLOB)) | set(root.glob(RELOC_GLOB)))
    queries: dict[str, ImageRecord] = {}
    rank: dict[str, int] = {}  # split rank of the entry a query was taken from (easy wins)
    reference_frame: dict[str, str] = {}
    relocalization: dict[str, dict] = {}
    for path in reloc_files:
        seq = _sequence_of(path, wanted)
        if seq is None:
            continue
        split = _split_of(path)
        seq_dir = root / seq
        q_cam = read_calibration(_calibration(seq_dir, root))
        q_poses = read_fourseasons_poses(seq_dir / "poses.txt") if (seq_dir / "poses.txt").exists() else {}
        entries = read_relocalization(path)
        relocalization[path.relative_to(root).as_posix()] = {
            "sequence": seq,
            "split": split or seq,
            "pairs": [[e.ref_ts, e.query_ts] for e in entries],
        }
        for e in entries:
            if e.ref_ts not in ref_by_ts:
                raise DatasetFormatError(f"{path}: reference timestamp {e.ref_ts} is not in {ref_dir / 'poses.txt'}")
            name = image_name(seq, e.query_ts)
            r = SPLITS.index(split) if split in SPLITS else len(SPLITS)
            if name in rank and r < rank[name]:
                continue  # keep the easier split's reference frame, as hloc does
            ref = ref_by_ts[e.ref_ts]
            pose = absolute_from_relative(ref.pose, e.relative) if e.relative is not None else q_poses.get(e.query_ts)
            if pose is None and name in queries:
                pose = queries[name].pose
            queries[name] = ImageRecord(name, q_cam, pose, seq, split or seq, e.query_ts)
            rank[name] = r
            reference_frame[name] = ref.name
    if wanted and not queries:
        logger.warning("%s: no relocalization files for query sequences %s", root, wanted)
    logger.info("4Seasons: %d references, %d queries in %s", len(refs), len(queries), ", ".join(wanted) or "-")
    return LocalizationDataset(
        name="4seasons",
        root=root,
        image_dir=root,
        references=refs,
        queries=[queries[n] for n in sorted(queries)],
        meta={
            "kind": "fourseasons",
            "reference_frame": reference_frame,
            "relocalization": relocalization,
            "evaluation": "4seasons",
            "num_loc": 10,
        },
    )


def relative_submission(dataset: LocalizationDataset, estimates: dict[str, Pose], output_dir: str | Path) -> list[Path]:
    """Write one 4Seasons relative-pose submission per relocalization file of ``dataset``.

    Each line is ``ref_ts q_ts tx ty tz qx qy qz qw`` with ``T_query_from_ref`` computed from the
    estimated query pose and the reference frame's known pose. Queries without an estimate are
    skipped (and logged). Files are named like the relocalization files they answer.
    """
    output_dir = Path(output_dir)
    ref_by_ts = {r.timestamp: r for r in dataset.references if "cam0/" in r.name}
    query_name = {(q.sequence, q.timestamp): q.name for q in dataset.queries}
    written = []
    for rel_path, info in dataset.meta.get("relocalization", {}).items():
        entries, missing = [], 0
        for ref_ts, q_ts in info["pairs"]:
            name = query_name.get((info["sequence"], q_ts))
            if name is None or name not in estimates:
                missing += 1
                continue
            entries.append(RelocalizationEntry(ref_ts, q_ts, relative_pose(ref_by_ts[ref_ts].pose, estimates[name])))
        if missing:
            logger.warning("%s: %d of %d queries have no estimate", rel_path, missing, len(info["pairs"]))
        written.append(write_relocalization(output_dir / Path(rel_path).name, entries))
    return written


@DATASETS.register("fourseasons")
class FourSeasonsReader(DatasetReader):
    """reference/poses.txt (4Seasons)"""

    kind = "fourseasons"
    default_preset = "4seasons"
    detect_order = 30

    @classmethod
    def detect(cls, root: Path) -> bool:
        return is_fourseasons(root)

    def load(self, root: Path, **options: Any) -> LocalizationDataset:
        return load_fourseasons(root, **options)

    def write_submissions(
        self, dataset: LocalizationDataset, estimates: Mapping[str, Pose], output_dir: Path, name_style: str = "full"
    ) -> list[Path]:
        written = super().write_submissions(dataset, estimates, output_dir, name_style)
        if dataset.meta.get("relocalization"):  # the relocalization task's relative-pose files
            written += relative_submission(dataset, dict(estimates), output_dir / "4seasons")
        return written
