"""Reader of the rendered benchmark written by ``semloc synth`` (layout: docs/benchmark.md).

ds = load_synth_dataset("data/synth-tiny")
ds.references[0].name         # "ref_car/00000.png" (relative to ds.image_dir)
ds.queries[0].condition       # "day" / "night" / "winter" / ...
read_labels(ds, name)         # uint8 Cityscapes labelIds
read_depth(ds, name)          # float32 metres (0 = sky / invalid)
read_instances(ds, name)      # uint16 ids (0 = none)
image_stats(ds)[name]         # {"human": share, "vehicle": ..., "sky": ..., "nature": ..., "dynamic": ...}
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from semloc.datasets.base import DATASETS, DatasetReader, ImageRecord, LocalizationDataset
from semloc.datasets.common import DatasetFormatError, finite_values, unit_quaternion
from semloc.geometry import Camera, Pose
from semloc.io.names import check_name

REQUIRED = ("poses.txt", "cameras.txt", "sequences.txt", "dataset.json")


class SynthDatasetError(DatasetFormatError):
    """A synth dataset file is missing or malformed; the message names the file and line."""


def _lines(path: Path) -> list[tuple[int, list[str]]]:
    out = []
    for k, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if line and not line.startswith("#"):
            out.append((k, line.split()))
    return out


def _read_poses(path: Path) -> dict[str, Pose]:
    poses = {}
    for k, f in _lines(path):
        if len(f) != 8:
            raise SynthDatasetError(f"{path}:{k}: expected 'name qw qx qy qz tx ty tz', got {len(f)} fields")
        try:
            vals = [float(v) for v in f[1:]]
        except ValueError as err:
            raise SynthDatasetError(f"{path}:{k}: {err}") from err
        where = f"{path}:{k}"
        q = unit_quaternion(vals[:4], where, f"pose of {f[0]}: qw qx qy qz")
        poses[check_name(f[0], where)] = Pose.from_qt(q, finite_values(vals[4:], where, f"pose of {f[0]}: tx ty tz"))
    return poses


def _read_cameras(path: Path) -> dict[str, Camera]:
    cams = {}
    for k, f in _lines(path):
        if len(f) < 5:
            raise SynthDatasetError(f"{path}:{k}: expected 'name MODEL width height params...'")
        try:
            params = finite_values([float(v) for v in f[4:]], f"{path}:{k}", f"camera of {f[0]}: params")
            cams[f[0]] = Camera(f[1], int(f[2]), int(f[3]), params)
        except ValueError as err:
            raise SynthDatasetError(f"{path}:{k}: {err}") from err
    return cams


def load_synth_dataset(root: str | Path, sequences: list[str] | None = None) -> LocalizationDataset:
    """The benchmark at ``root`` as a :class:`LocalizationDataset` (GT poses for references and queries).

    ``sequences`` restricts the images to those sequences. ``meta`` carries the dataset info
    (``dataset.json``) plus ``depth_dir``, ``instance_dir`` and ``depth_scale``.
    """
    root = Path(root)
    for name in REQUIRED:
        if not (root / name).exists():
            raise FileNotFoundError(f"{root / name} not found: is {root} a dataset written by 'semloc synth'?")
    info = json.loads((root / "dataset.json").read_text())
    if info.get("format") != "semloc-synth":
        raise SynthDatasetError(f"{root / 'dataset.json'}: not a semloc-synth dataset")
    poses = _read_poses(root / "poses.txt")
    cams = _read_cameras(root / "cameras.txt")
    refs, queries = [], []
    for k, f in _lines(root / "sequences.txt"):
        if len(f) != 4:
            raise SynthDatasetError(f"{root / 'sequences.txt'}:{k}: expected 'name sequence condition role'")
        name, seq, cond, role = f
        check_name(name, f"{root / 'sequences.txt'}:{k}")
        if sequences is not None and seq not in sequences:
            continue
        if name not in poses or name not in cams:
            raise SynthDatasetError(f"{root}: image {name} has no pose or camera")
        rec = ImageRecord(name=name, camera=cams[name], pose=poses[name], sequence=seq, condition=cond)
        if role == "reference":
            refs.append(rec)
        elif role == "query":
            queries.append(rec)
        else:
            raise SynthDatasetError(f"{root / 'sequences.txt'}:{k}: role must be reference or query, got {role!r}")
    meta = dict(info)
    meta["kind"] = "synth"
    meta.update(depth_dir=root / "depth", instance_dir=root / "instances", depth_scale=float(info["depth_scale"]))
    return LocalizationDataset(
        name=info.get("name", root.name),
        root=root,
        image_dir=root / "images",
        references=refs,
        queries=queries,
        label_dir=root / "labels",
        meta=meta,
    )


def _read_png(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FileNotFoundError(f"cannot read {path}")
    return img


def read_labels(ds: LocalizationDataset, name: str) -> np.ndarray:
    """uint8 H×W Cityscapes labelIds of image ``name``."""
    return _read_png(ds.label_dir / Path(name).with_suffix(".png"))


def read_instances(ds: LocalizationDataset, name: str) -> np.ndarray:
    """uint16 H×W instance ids (one per dynamic object in its sequence; 0 = static scene)."""
    return _read_png(Path(ds.meta["instance_dir"]) / Path(name).with_suffix(".png"))


def read_depth(ds: LocalizationDataset, name: str) -> np.ndarray:
    """float32 H×W depth in metres along the optical axis (0 where unknown: sky, beyond 65.5 m)."""
    raw = _read_png(Path(ds.meta["depth_dir"]) / Path(name).with_suffix(".png"))
    return raw.astype(np.float32) / float(ds.meta["depth_scale"])


def image_stats(ds: LocalizationDataset) -> dict[str, dict[str, float]]:
    """Per-image pixel shares (``stats.csv``): human, vehicle, sky, nature, dynamic, dynamic_instances."""
    path = ds.root / "stats.csv"
    rows = path.read_text().splitlines()
    cols = rows[0].split(",")[1:]
    out = {}
    for k, row in enumerate(rows[1:], 2):
        f = row.split(",")
        if len(f) != len(cols) + 1:
            raise SynthDatasetError(f"{path}:{k}: expected {len(cols) + 1} columns")
        out[f[0]] = {c: float(v) for c, v in zip(cols, f[1:])}
    return out


def backproject(camera: Camera, pose: Pose, depth: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """World points of integer ``pixels`` (N×2 x, y in semloc convention) with depth along the optical axis."""
    K = camera.K()
    px = np.asarray(pixels, np.float64)
    z = depth[px[:, 1].astype(int), px[:, 0].astype(int)].astype(np.float64)
    rays = np.stack([(px[:, 0] - K[0, 2]) / K[0, 0], (px[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(px))], 1)
    Xc = rays * z[:, None]
    return pose.inverse().transform(Xc)


@DATASETS.register("synth")
class SynthReader(DatasetReader):
    """dataset.json (the semloc benchmark, written by ``semloc synth``)"""

    kind = "synth"
    default_preset = "synth-small"
    detect_order = 10

    @classmethod
    def detect(cls, root: Path) -> bool:
        return (root / "dataset.json").exists()

    def load(self, root: Path, **options: Any) -> LocalizationDataset:
        return load_synth_dataset(root, **options)
