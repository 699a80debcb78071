"""The dataset interface every reader returns: reference and query images with cameras and poses.

A reader (built-in benchmark, Aachen Day-Night, 4Seasons, a plain folder) produces a
:class:`LocalizationDataset`. Image names are paths relative to ``image_dir`` (posix style); the
pipeline keys features, matches and results by these names.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, TypeGuard, get_args

from semloc.geometry import Camera, Pose
from semloc.io.names import check_name
from semloc.io.poses import NameStyle, write_submission
from semloc.registry import Registry


@dataclass
class ImageRecord:
    name: str
    camera: Camera
    pose: Pose | None = None  # world → camera; None when unknown (e.g. secret query poses)
    sequence: str = ""
    condition: str = ""  # e.g. day / night / winter; used to split evaluation
    timestamp: str = ""
    #: where ``camera`` came from: "" or given (calibrated), exif, default-fov — with the latter two
    #: the localization estimates the focal length with the pose (``localization.camera_mode``)
    camera_source: str = ""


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


def _is_name_style(value: str) -> TypeGuard[NameStyle]:
    """Whether ``value`` is one of the submission name styles of :func:`semloc.io.poses.write_submission`."""
    return value in get_args(NameStyle)


#: dataset readers: one module per kind in ``semloc.datasets`` (found by the registry, see
#: :mod:`semloc.registry`), third-party ones under the entry-point group ``semloc.datasets``
DATASETS: Registry[type[DatasetReader]] = Registry(
    "dataset kind", package="semloc.datasets", entry_points="semloc.datasets", skip=("base", "common")
)


class DatasetReader(abc.ABC):
    """One class per kind of dataset: how to recognise its folder, read it, which pipeline preset
    suits it, and which submission files its benchmark wants.

    Register with ``@DATASETS.register("kind")``; :func:`semloc.datasets.load_dataset` then detects
    and reads it, and the pipeline writes its submissions, without a branch for it anywhere.
    """

    kind: ClassVar[str] = ""
    #: the packaged pipeline preset (``semloc run --config NAME``) this kind is meant to run with
    default_preset: ClassVar[str] = "default"
    #: readers are tried for detection in increasing order
    detect_order: ClassVar[int] = 100

    @classmethod
    @abc.abstractmethod
    def detect(cls, root: Path) -> bool:
        """Whether ``root`` holds a dataset of this kind (from its marker files)."""

    @classmethod
    def describe_markers(cls) -> str:
        """The marker files :meth:`detect` looks for (for the "cannot tell the kind" message)."""
        return cls.__doc__.splitlines()[0] if cls.__doc__ else cls.kind

    @abc.abstractmethod
    def load(self, root: Path, **options: Any) -> LocalizationDataset:
        """Read the dataset in ``root``."""

    def write_submissions(
        self, dataset: LocalizationDataset, estimates: Mapping[str, Pose], output_dir: Path, name_style: str = "full"
    ) -> list[Path]:
        """The benchmark's submission files; by default visuallocalization.net's ``submission.txt``."""
        if not _is_name_style(name_style):
            raise ValueError(f"unknown submission name style {name_style!r}; use full, basename or camera")
        return [write_submission(output_dir / "submission.txt", dict(estimates), name_style=name_style)]


def reader_for(dataset: LocalizationDataset) -> DatasetReader:
    """The reader that made ``dataset`` (``meta["kind"]``; the built-in benchmark when unset)."""
    kind = str(dataset.meta.get("kind") or "synth")
    return DATASETS.get(kind)()
