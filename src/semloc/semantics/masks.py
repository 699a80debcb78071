"""Masks files: one HDF5 file, ``/<image name>/<group>`` = binary mask at full image resolution.

Masks are stored as uint8 0/1, gzip-compressed, written through :class:`~semloc.io.h5.H5Store`
(incremental, crash-safe: a killed ``semloc segment`` resumes where it stopped). Readers accept any
non-zero value as set, so 0/255 masks (the thesis author's layout) read the same. The root
attribute ``semloc_masks`` records the provider and the class list of every group.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np
from tqdm import tqdm

from semloc.errors import SemlocError
from semloc.io.h5 import EntryReader, H5Store, StoreError, read_attrs
from semloc.io.images import list_images, read_image
from semloc.semantics.cityscapes import group_mask, resolve_groups
from semloc.semantics.providers import Segmenter

logger = logging.getLogger(__name__)


class MaskError(SemlocError, KeyError):
    """A mask (image or group) is missing from a masks file; the message names both."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def label_map_to_masks(label_map: np.ndarray, groups: Mapping[str, Iterable[str]]) -> dict[str, np.ndarray]:
    """uint8 0/1 mask per group of a labelIds map."""
    return {g: group_mask(label_map, g, groups).astype(np.uint8) for g in groups}


def write_masks(
    images: str | Path,
    segmenter: Segmenter,
    output: str | Path,
    names: Iterable[str] | None = None,
    groups: Mapping[str, Iterable[str]] | None = None,
    overwrite: bool = False,
) -> Path:
    """Segment ``names`` (default: all images under ``images``) and store one mask per group.

    ``groups`` defaults to the thesis's four groups. Images already in ``output`` are skipped unless
    ``overwrite``; an existing file made with another provider or groups is refused.
    """
    images, output = Path(images), Path(output)
    names = sorted(names) if names is not None else list_images(images)
    groups = {g: tuple(c) for g, c in (groups or resolve_groups()).items()}
    info = {**segmenter.info(), "groups": {g: list(c) for g, c in groups.items()}}
    if output.exists() and not overwrite:
        stored = read_attrs(output).get("semloc_masks")
        if isinstance(stored, dict) and stored != info:
            raise StoreError(
                f"{output} holds masks made with another provider or groups; use another output or --overwrite"
            )
    with H5Store(output, overwrite=overwrite, attrs={"semloc_masks": info}) as store:
        todo = [n for n in names if n not in store]
        if len(todo) < len(names):
            logger.info("%s: %d of %d images already done", output.name, len(names) - len(todo), len(names))
        for name in tqdm(todo, desc=f"segment {segmenter.name}", unit="img", disable=None):
            image = read_image(images / name)  # ImageReadError names the file
            store.put(name, label_map_to_masks(segmenter(name, image), groups))
    return output


def masks_info(path: str | Path) -> dict:
    info = read_attrs(path).get("semloc_masks")
    return info if isinstance(info, dict) else {}


class MaskReader:
    """Reads masks from a masks file; keep one open while filtering many images.

    with MaskReader(path) as masks:
        dyn = masks.union("img.png", ["human", "vehicle"])   # bool H×W
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._entries = EntryReader(self.path, "masks file", " (make it with `semloc segment`)")

    def __enter__(self) -> MaskReader:
        self._entries.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self._entries.close()

    def groups(self, name: str) -> list[str]:
        if name not in self._entries:
            raise MaskError(f"image {name!r} has no masks in {self.path}")
        return self._entries.array_names(name)

    def mask(self, name: str, group: str) -> np.ndarray:
        if name not in self._entries:
            raise MaskError(f"image {name!r} has no masks in {self.path}")
        if not self._entries.has(name, group):
            raise MaskError(
                f"group {group!r} of image {name!r} is not in {self.path} (has: {', '.join(self.groups(name))}); "
                "re-run `semloc segment` with that group"
            )
        return self._entries.array(name, group) > 0

    def union(self, name: str, groups: Iterable[str]) -> np.ndarray:
        """Boolean union of the masks of ``groups`` (all False when ``groups`` is empty)."""
        groups = list(groups)
        if not groups:
            return np.zeros(self._entries.shape(name, self.groups(name)[0]), bool)
        out = self.mask(name, groups[0]).copy()
        for g in groups[1:]:
            out |= self.mask(name, g)
        return out

    def close(self) -> None:
        self._entries.close()


def read_mask(path: str | Path, name: str, groups: Iterable[str]) -> np.ndarray:
    """Union of the masks of ``groups`` for one image (bool, full resolution)."""
    with MaskReader(path) as reader:
        return reader.union(name, groups)


def dataset_masks(dataset, conf, output_dir: str | Path) -> Path:
    """Masks of every image of a :class:`~semloc.datasets.base.LocalizationDataset` for a
    :class:`~semloc.semantics.config.SemanticsConfig`, cached under ``output_dir/masks/<hash>/``."""
    from semloc.config import config_hash, to_dict
    from semloc.semantics.providers import build_segmenter

    groups = conf.all_groups()
    key = {
        "image_dir": str(Path(dataset.image_dir).resolve()),
        "label_dir": str(dataset.label_dir or ""),
        "segmentation": to_dict(conf.segmentation),
        "groups": {g: list(c) for g, c in groups.items()},
    }
    out = Path(output_dir) / "masks" / config_hash(key) / "masks.h5"
    names = sorted({r.name for r in dataset.references + dataset.queries})
    return write_masks(dataset.image_dir, build_segmenter(conf.segmentation, dataset.label_dir), out, names, groups)
