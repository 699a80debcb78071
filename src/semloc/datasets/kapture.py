"""A kapture dataset (NAVER LABS' pivot format): cameras, camera records and trajectories.

Two layouts, found by their ``sensors/sensors.txt``:

* **split**: ``mapping/`` (the references; every record needs a pose) beside one or more query
  parts ``query/``, ``query_day/``, ``query_night/``... (the queries, with poses when the ground
  truth is known; the part name after ``query_`` is the query's condition). Each part is a kapture
  folder with its own ``sensors/records_data/``; image names are their paths relative to the dataset
  folder (``mapping/sensors/records_data/<image path>``);
* **single**: the dataset folder itself is one kapture folder; records with a pose are references,
  records without one are queries. Image names are the records' image paths.

Read through the ``kapture`` package (:mod:`semloc.io.kapture`). The pipeline's results are written
back as a kapture folder ``kapture/`` (the queries' sensors and records with the estimated
trajectories) next to ``submission.txt`` (named by the records' image paths).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from semloc.datasets.base import DATASETS, DatasetReader, ImageRecord, LocalizationDataset
from semloc.datasets.common import DatasetFormatError
from semloc.geometry import Pose
from semloc.io.images import ImageReadError, image_size
from semloc.io.kapture import RECORDS_DATA, RECORDS_FILE, KaptureImage, is_kapture, read_kapture, write_kapture

logger = logging.getLogger(__name__)

MAPPING = "mapping"


def query_parts(root: Path) -> list[str]:
    """The query parts of a split kapture dataset: ``query`` and ``query_*`` kapture folders, sorted."""
    return sorted(
        p.name
        for p in root.iterdir()
        if p.is_dir() and (p.name == "query" or p.name.startswith("query_")) and is_kapture(p)
    )


def _condition(part: str) -> str:
    return part[len("query_") :] if part.startswith("query_") else part


def _records(part_dir: Path, prefix: str, condition: str, check_images: bool) -> list[tuple[ImageRecord, KaptureImage]]:
    out = []
    for im in read_kapture(part_dir):
        path = part_dir / RECORDS_DATA / im.name
        if check_images:
            if not path.is_file():
                raise DatasetFormatError(
                    f"{part_dir / RECORDS_FILE}: image {im.name!r} is not in {part_dir / RECORDS_DATA}"
                )
            try:
                size = image_size(path)
            except ImageReadError as err:
                raise DatasetFormatError(str(err)) from None
            if size != (im.camera.width, im.camera.height):
                raise DatasetFormatError(
                    f"{part_dir / RECORDS_FILE}: image {im.name!r} is {size[0]}x{size[1]} (EXIF orientation applied) "
                    f"but its camera {im.sensor_id!r} is {im.camera.width}x{im.camera.height}"
                )
        rec = ImageRecord(prefix + im.name, im.camera, im.pose, im.sensor_id, condition, str(im.timestamp))
        out.append((rec, im))
    return out


def load_kapture(
    root: str | Path, parts: list[str] | None = None, name: str = "", check_images: bool = True
) -> LocalizationDataset:
    """The kapture dataset in ``root`` (split or single layout, see the module docs). ``parts``: only
    these parts of a split dataset (e.g. ``["mapping"]``); a single part's images are then named by
    their image paths, relative to its ``sensors/records_data``."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetFormatError(f"kapture dataset folder not found: {root}")
    refs: list[tuple[ImageRecord, KaptureImage]] = []
    queries: list[tuple[ImageRecord, KaptureImage]] = []
    part_of: dict[str, str] = {}
    if is_kapture(root / MAPPING):
        chosen = parts if parts is not None else [MAPPING, *query_parts(root)]
        for part in chosen:
            if not is_kapture(root / part):
                raise DatasetFormatError(f"{root}: no kapture part {part!r} (no {part}/sensors/sensors.txt)")
        single = len(chosen) == 1
        image_dir = root / chosen[0] / RECORDS_DATA if single else root
        for part in chosen:
            prefix = "" if single else f"{part}/{RECORDS_DATA}/"
            recs = _records(root / part, prefix, _condition(part), check_images)
            for rec, _ in recs:
                part_of[rec.name] = part
            if part == MAPPING:
                unposed = [rec.name for rec, _ in recs if rec.pose is None]
                if unposed:
                    raise DatasetFormatError(
                        f"{root / MAPPING / RECORDS_FILE}: {len(unposed)} mapping image(s) have no pose in "
                        f"trajectories.txt (first: {unposed[0]!r})"
                    )
                refs += recs
            else:
                queries += recs
    elif is_kapture(root):
        if parts is not None:
            raise DatasetFormatError(f"{root}: a single kapture folder has no parts (asked for {parts})")
        image_dir = root / RECORDS_DATA
        for rec, im in _records(root, "", "query", check_images):
            part_of[rec.name] = ""
            if rec.pose is not None:
                refs.append((rec, im))
            else:
                rec.condition = "query"
                queries.append((rec, im))
    else:
        raise DatasetFormatError(f"{root}: no kapture here (needs sensors/sensors.txt or mapping/sensors/sensors.txt)")
    if not refs:
        raise DatasetFormatError(f"{root}: the kapture dataset has no images with a pose (references)")
    logger.info("kapture %s: %d references, %d queries", root, len(refs), len(queries))
    return LocalizationDataset(
        name=name or root.name,
        root=root,
        image_dir=image_dir,
        references=[r for r, _ in refs],
        queries=[r for r, _ in queries],
        meta={
            "kind": "kapture",
            "camera_sources": {r.name: "kapture" for r, _ in refs + queries},
            # name → [part, timestamp, sensor id, image path, sensor name]: to write results back as kapture
            "kapture_records": {
                r.name: [part_of[r.name], im.timestamp, im.sensor_id, im.name, im.sensor_name]
                for r, im in refs + queries
            },
        },
    )


def write_kapture_results(dataset: LocalizationDataset, estimates: Mapping[str, Pose], folder: Path) -> list[Path]:
    """The queries of a kapture ``dataset`` as kapture: their sensors and records (image paths,
    timestamps and sensor ids as in the dataset) and the ``estimates`` as trajectories, in ``folder``
    (one query part) or ``folder/<part>`` (several). Returns the trajectories files."""
    records = dataset.meta.get("kapture_records", {})
    by_part: dict[str, list[KaptureImage]] = {}
    for q in dataset.queries:
        part, timestamp, sensor_id, image_path, sensor_name = records[q.name]
        by_part.setdefault(part, []).append(
            KaptureImage(image_path, int(timestamp), sensor_id, q.camera, estimates.get(q.name), sensor_name)
        )
    if len(by_part) <= 1:
        return [write_kapture(folder, next(iter(by_part.values()), []))]
    return [write_kapture(folder / part, images) for part, images in sorted(by_part.items())]


@DATASETS.register("kapture")
class KaptureReader(DatasetReader):
    """mapping/sensors/sensors.txt (+ query*/sensors/...) or sensors/sensors.txt: a kapture dataset"""

    kind = "kapture"
    default_preset = "default"
    detect_order = 35

    @classmethod
    def detect(cls, root: Path) -> bool:
        return is_kapture(root / MAPPING) or is_kapture(root)

    def load(self, root: Path, **options: Any) -> LocalizationDataset:
        return load_kapture(root, **options)

    def write_submissions(
        self, dataset: LocalizationDataset, estimates: Mapping[str, Pose], output_dir: Path, name_style: str = "full"
    ) -> list[Path]:
        """``submission.txt`` named by the records' image paths, and ``kapture/`` with the estimated trajectories."""
        records = dataset.meta.get("kapture_records", {})
        by_path = {records[name][3]: pose for name, pose in estimates.items() if name in records}
        written = super().write_submissions(dataset, by_path, output_dir, name_style)
        written += write_kapture_results(dataset, estimates, output_dir / "kapture")
        return written
