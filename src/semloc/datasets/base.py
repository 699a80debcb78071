"""The dataset interface every reader returns: reference and query images with cameras and poses.

A reader (built-in benchmark, Aachen Day-Night, 4Seasons, a plain folder) produces a
:class:`LocalizationDataset`. Image names are paths relative to ``image_dir`` (posix style); the
pipeline keys features, matches and results by these names.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from semloc.geometry import Camera, Pose
from semloc.io.names import check_name


@dataclass
class ImageRecord:
    name: str
    camera: Camera
    pose: Pose | None = None  # world → camera; None when unknown (e.g. secret query poses)
    sequence: str = ""
    condition: str = ""  # e.g. day / night / winter; used to split evaluation
    timestamp: str = ""


@dataclass
class LocalizationDataset:
    name: str
    root: Path
    image_dir: Path
    references: list[ImageRecord]
    queries: list[ImageRecord]
    label_dir: Path | None = None  # Cityscapes labelIds PNGs named like the images (``.png``)
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        # every reader returns one of these: no image name may leave image_dir (docs/reliability.md, case 8)
        for rec in self.references + self.queries:
            check_name(rec.name, f"dataset {self.name} ({self.root})")

    def record(self, name: str) -> ImageRecord:
        for rec in self.references + self.queries:
            if rec.name == name:
                return rec
        raise KeyError(f"image {name!r} is not in dataset {self.name}")

    def conditions(self) -> list[str]:
        return sorted({q.condition for q in self.queries})
