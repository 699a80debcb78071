"""Dataset readers: one class per kind, found by the registry (:data:`DATASETS`).

    from semloc.datasets import load_dataset
    ds = load_dataset("datasets/aachen")          # kind detected from the folder's files
    ds.references, ds.queries                     # ImageRecord(name, camera, pose, sequence, condition)

A new kind is one module in this package defining a :class:`DatasetReader` subclass registered with
``@DATASETS.register("kind")`` (detect, load, default preset, submission files).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from semloc.datasets.base import DATASETS, DatasetReader, ImageRecord, LocalizationDataset, reader_for
from semloc.datasets.common import DatasetFormatError


def dataset_kinds() -> list[str]:
    """``auto`` and every registered kind."""
    return ["auto", *DATASETS.names()]


def _readers() -> list[type[DatasetReader]]:
    return sorted((DATASETS.get(k) for k in DATASETS.names()), key=lambda r: (r.detect_order, r.kind))


def detect_kind(root: str | Path) -> str:
    """The kind of dataset in ``root`` from its marker files (each reader's :meth:`~DatasetReader.detect`)."""
    root = Path(root)
    for reader in _readers():
        if reader.detect(root):
            return reader.kind
    markers = "; ".join(f"{r.describe_markers()}" for r in _readers())
    raise DatasetFormatError(f"{root}: cannot tell the dataset kind (looked for: {markers}); pass the kind explicitly")


def load_dataset(root: str | Path, kind: str = "auto", **kwargs: Any) -> LocalizationDataset:
    """Read the dataset in ``root``; ``kind`` is ``auto`` or a registered kind. Extra kwargs go to the reader."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"dataset folder not found: {root}")
    if kind != "auto" and kind not in DATASETS:
        raise DatasetFormatError(f"unknown dataset kind {kind!r}; use one of {', '.join(dataset_kinds())}")
    if kind == "auto":
        kind = detect_kind(root)
    return DATASETS.get(kind)().load(root, **kwargs)


__all__ = [
    "DATASETS",
    "DatasetFormatError",
    "DatasetReader",
    "ImageRecord",
    "LocalizationDataset",
    "dataset_kinds",
    "detect_kind",
    "load_dataset",
    "reader_for",
]
