"""Dynamic-keypoint labelling (thesis Eq. 10.1), filtering and static-keypoint subsampling.

A keypoint is **dynamic** when any mask of the chosen dynamic groups (default human + vehicle) is
set at its position, else **static**. Conventions (the same as the extractors'): keypoint
``(x, y)`` is in original-image pixels with the centre of the top-left pixel at ``(0, 0)``, so the
pixel it falls in is ``(floor(x + 0.5), floor(y + 0.5))`` — rounding half up, so a keypoint exactly
on the border between two pixels reads the right/lower one — clamped to the image. A safety
``margin`` dilates the masks by that many pixels (a disc) first. Masks are at full image resolution;
a mask of another size is read through the same pixel-centre scaling.

Files written here are copies of a features file (same layout, same root attributes plus
``semloc_filter``) with, per image:

* drop mode: the dynamic keypoints removed from every per-keypoint dataset, and ``kept_index``
  (indices into the input file's keypoints);
* weight mode: all keypoints kept, plus ``weights`` (1 static, ``FilterConfig.weight`` dynamic)
  and ``dynamic`` (0/1), for weighted RANSAC.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from dataclasses import field as dc_field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from semloc.config import to_dict
from semloc.errors import MissingEntryError
from semloc.io.features import FeaturesFile
from semloc.io.h5 import H5Store, StoreError, list_entries, read_attrs
from semloc.semantics.config import FilterConfig
from semloc.semantics.masks import MaskReader
from semloc.semantics.providers import image_rng

logger = logging.getLogger(__name__)

#: per-image datasets indexed along axis 1 (hloc stores descriptors D×N)
_AXIS1 = {"descriptors"}
#: per-image datasets that are not per-keypoint
_NOT_PER_KEYPOINT = {"image_size"}


def dilate_mask(mask: np.ndarray, margin: int) -> np.ndarray:
    """Grow a boolean mask by ``margin`` pixels (disc structuring element)."""
    if margin <= 0:
        return mask.astype(bool)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin + 1, 2 * margin + 1))
    return cv2.dilate(mask.astype(np.uint8), kernel).astype(bool)


def keypoint_pixels(
    keypoints: np.ndarray, mask_shape: tuple[int, int], image_size: Sequence[int] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of the mask pixels under ``keypoints`` (N×2 x, y in image pixels).

    ``image_size`` (w, h) is the keypoints' image size; when it differs from the mask's, keypoints
    are scaled with pixel centres aligned: ``x_mask + 0.5 = (x + 0.5) * w_mask / w``.
    """
    kpts = np.asarray(keypoints, np.float64).reshape(-1, 2)
    mh, mw = mask_shape
    x, y = kpts[:, 0], kpts[:, 1]
    if image_size is not None and (int(image_size[0]), int(image_size[1])) != (mw, mh):
        x = (x + 0.5) * (mw / image_size[0]) - 0.5
        y = (y + 0.5) * (mh / image_size[1]) - 0.5
    cols = np.clip(np.floor(x + 0.5), 0, mw - 1).astype(np.int64)
    rows = np.clip(np.floor(y + 0.5), 0, mh - 1).astype(np.int64)
    return rows, cols


def label_keypoints(
    keypoints: np.ndarray, mask: np.ndarray, margin: int = 0, image_size: Sequence[int] | None = None
) -> np.ndarray:
    """Eq. 10.1: True where a keypoint is dynamic (``mask`` = union of the dynamic groups' masks)."""
    mask = dilate_mask(np.asarray(mask) > 0, margin)
    rows, cols = keypoint_pixels(keypoints, mask.shape, image_size)
    return mask[rows, cols]


def dynamic_labels(
    features_path: str | Path,
    masks_path: str | Path,
    groups: Iterable[str],
    names: Iterable[str] | None = None,
    margin: int = 0,
) -> dict[str, np.ndarray]:
    """Dynamic flag (bool, one per keypoint) of every image in ``names`` (default: all)."""
    groups = list(groups)
    out: dict[str, np.ndarray] = {}
    with FeaturesFile(features_path) as fh, MaskReader(masks_path) as masks:
        todo = list(names) if names is not None else list_entries(features_path)
        for name in tqdm(todo, desc="label keypoints", unit="img", disable=None):
            kpts, size = _keypoints_and_size(fh, name)
            out[name] = label_keypoints(kpts, masks.union(name, groups), margin, size)
    return out


def _keypoints_and_size(features: FeaturesFile, name: str) -> tuple[np.ndarray, tuple[int, ...]]:
    """An image's keypoints and ``image_size`` from an open features file."""
    if name not in features:
        raise MissingEntryError(f"image {name!r} not found in features file {features.path}")
    return features.array(name, "keypoints"), tuple(int(v) for v in features.array(name, "image_size"))


def _subset_arrays(arrays: dict[str, np.ndarray], index: np.ndarray) -> dict[str, np.ndarray]:
    n = len(arrays["keypoints"])
    out = {}
    for key, arr in arrays.items():
        if key in _AXIS1 and arr.ndim == 2 and arr.shape[1] == n:
            out[key] = arr[:, index]
        elif key not in _NOT_PER_KEYPOINT and arr.ndim >= 1 and arr.shape[0] == n:
            out[key] = arr[index]
        else:
            out[key] = arr
    return out


Selector = Callable[[str, dict[str, np.ndarray]], dict[str, np.ndarray]]


def _rewrite(
    features_path: Path,
    output: Path,
    names: Iterable[str] | None,
    select: Selector,
    meta: dict[str, Any],
    overwrite: bool,
    desc: str,
    only_selected: bool = False,
) -> Path:
    """Copy a features file, passing the entries of ``names`` (default: all) through ``select``;
    with ``only_selected`` the other entries are left out instead of copied."""
    if not features_path.is_file():
        raise FileNotFoundError(f"features file not found: {features_path}")
    if output.resolve() == features_path.resolve():
        raise StoreError(f"refusing to overwrite the input features file {features_path}")
    attrs = dict(read_attrs(features_path))
    attrs["semloc_filter"] = meta
    if output.exists() and not overwrite:
        stored = read_attrs(output).get("semloc_filter")
        if stored is not None and stored != meta:
            raise StoreError(f"{output} was written with other filter settings; use another output or overwrite")
    keys = list_entries(features_path)
    selected = set(keys) if names is None else set(names)
    missing = sorted(selected - set(keys))
    if missing:
        raise MissingEntryError(f"{len(missing)} image(s) not in features file {features_path}, e.g. {missing[0]!r}")
    with H5Store(output, overwrite=overwrite, attrs=attrs) as store, FeaturesFile(features_path) as fh:
        todo = [k for k in keys if k not in store and (k in selected or not only_selected)]
        for key in tqdm(todo, desc=desc, unit="img", disable=None):
            arrays = fh.arrays(key)
            store.put(key, select(key, arrays) if key in selected else arrays, fh.attrs(key))
    return output


def filter_features(
    features_path: str | Path,
    masks_path: str | Path,
    filter_conf: FilterConfig,
    names: Iterable[str] | None,
    output: str | Path,
    overwrite: bool = False,
) -> Path:
    """Write ``output``: ``features_path`` with the keypoints of ``names`` filtered (drop or weight mode).

    Images not in ``names`` are copied unchanged, so one features file can hold queries and
    references and only one side be filtered. Returns ``output``.
    """
    features_path, output = Path(features_path), Path(output)
    groups = list(filter_conf.groups)
    reader = MaskReader(masks_path)
    meta = {"kind": "filter", "masks": str(masks_path), "conf": to_dict(filter_conf)}
    counts = {"keypoints": 0, "dynamic": 0}

    def select(name: str, arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        size = tuple(int(v) for v in arrays["image_size"])
        dyn = label_keypoints(arrays["keypoints"], reader.union(name, groups), filter_conf.margin, size)
        counts["keypoints"] += len(dyn)
        counts["dynamic"] += int(dyn.sum())
        if filter_conf.mode == "weight":
            weights = np.where(dyn, np.float32(filter_conf.weight), np.float32(1.0)).astype(np.float32)
            return {**arrays, "weights": weights, "dynamic": dyn.astype(np.uint8)}
        index = np.flatnonzero(~dyn)
        out = _subset_arrays(arrays, index)
        prev = arrays.get("kept_index")
        out["kept_index"] = (prev[index] if prev is not None else index).astype(np.int32)
        return out

    try:
        _rewrite(features_path, output, names, select, meta, overwrite, f"filter {filter_conf.mode}")
    finally:
        reader.close()
    if counts["keypoints"]:
        logger.info(
            "%s: %d of %d keypoints dynamic (%.1f %%) -> %s",
            output.name,
            counts["dynamic"],
            counts["keypoints"],
            100 * counts["dynamic"] / counts["keypoints"],
            "dropped" if filter_conf.mode == "drop" else f"weight {filter_conf.weight}",
        )
    return output


def subsample_indices(
    dynamic: np.ndarray, static_keep: float, dynamic_keep: float, rng: np.random.Generator
) -> np.ndarray:
    """Sorted indices of a random subset: ``round(static_keep * #static)`` static keypoints and
    ``round(dynamic_keep * #dynamic)`` dynamic ones, drawn without replacement."""
    for name, value in (("static_keep", static_keep), ("dynamic_keep", dynamic_keep)):
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"{name} must lie in [0, 1], got {value}")
    static_idx, dynamic_idx = np.flatnonzero(~dynamic), np.flatnonzero(dynamic)
    keep_s = rng.choice(static_idx, int(round(static_keep * len(static_idx))), replace=False)
    keep_d = rng.choice(dynamic_idx, int(round(dynamic_keep * len(dynamic_idx))), replace=False)
    return np.sort(np.concatenate([keep_s, keep_d]).astype(np.int64))


def subsample_features(
    features_path: str | Path,
    masks: str | Path | Mapping[str, np.ndarray],
    static_keep: float,
    dynamic_keep: float,
    seed: int,
    names: Iterable[str] | None,
    output: str | Path,
    groups: Iterable[str] = ("human", "vehicle"),
    margin: int = 0,
    overwrite: bool = False,
    only_selected: bool = False,
) -> Path:
    """Write ``output``: the images in ``names`` keep a seeded random share of their static and dynamic
    keypoints (thesis §10.3). ``masks`` is a masks file or precomputed :func:`dynamic_labels`.
    With ``only_selected`` the file holds only ``names`` (e.g. the queries, matched against the
    unchanged reference features with ``match(..., features_ref=...)``).

    The draw of each image depends only on ``seed`` and its name, so a rerun gives the same subset.
    """
    features_path, output = Path(features_path), Path(output)
    names = list(names) if names is not None else None
    labels = masks if isinstance(masks, Mapping) else dynamic_labels(features_path, masks, groups, names, margin)
    meta = {
        "kind": "subsample",
        "static_keep": float(static_keep),
        "dynamic_keep": float(dynamic_keep),
        "seed": int(seed),
        "groups": list(groups),
        "margin": int(margin),
    }

    def select(name: str, arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        dyn = np.asarray(labels[name], bool)
        if len(dyn) != len(arrays["keypoints"]):
            raise ValueError(f"{name}: {len(dyn)} labels for {len(arrays['keypoints'])} keypoints")
        index = subsample_indices(dyn, static_keep, dynamic_keep, image_rng(seed, name))
        out = _subset_arrays(arrays, index)
        out["kept_index"] = index.astype(np.int32)
        out["dynamic"] = dyn[index].astype(np.uint8)
        return out

    return _rewrite(features_path, output, names, select, meta, overwrite, "subsample", only_selected)


# -- keypoint statistics (thesis Table 10.10) ------------------------------------------------------


@dataclass
class KeypointStats:
    images: int = 0
    total: int = 0
    static: int = 0
    dynamic: int = 0
    per_group: dict[str, int] = dc_field(default_factory=dict)  # dynamic keypoints in each group's mask
    max_keypoints: int = 0

    @property
    def utilisation(self) -> float:
        """Thesis footnote 17: total / (images × max keypoints) × 100."""
        denom = self.images * self.max_keypoints
        return 100.0 * self.total / denom if denom > 0 else float("nan")

    @property
    def major_group(self) -> str:
        return max(self.per_group, key=lambda g: self.per_group[g]) if any(self.per_group.values()) else "-"

    def rows(self) -> list[tuple[str, str]]:
        pct = lambda n: f"{100.0 * n / self.total:.2f} %" if self.total else "-"  # noqa: E731
        avg = lambda n: f"{n / self.images:.0f}" if self.images else "-"  # noqa: E731
        return [
            ("Count of images", f"{self.images:,}"),
            ("Count of KPs (total)", f"{self.total:,}"),
            ("Count of KPs (static)", f"{self.static:,}"),
            ("Count of KPs (dynamic)", f"{self.dynamic:,}"),
            ("Average count of KPs / image (static)", avg(self.static)),
            ("Average count of KPs / image (dynamic)", avg(self.dynamic)),
            ("Maximum KPs count utilization", f"{self.utilisation:.2f} %" if self.max_keypoints > 0 else "-"),
            ("% of KPs (static)", pct(self.static)),
            ("% of KPs (dynamic)", pct(self.dynamic)),
            ("Major dynamic group of classes", self.major_group),
        ]


def keypoint_statistics(
    features_path: str | Path,
    masks_path: str | Path,
    groups: Iterable[str] = ("human", "vehicle"),
    names: Iterable[str] | None = None,
    max_keypoints: int = 0,
    margin: int = 0,
) -> KeypointStats:
    """Counts of static / dynamic keypoints of ``names`` as in the thesis's Table 10.10.

    ``max_keypoints`` (default: the extractor's setting stored in the features file) gives the
    utilisation. A keypoint counts for every group whose mask it lies on.
    """
    groups = list(groups)
    if max_keypoints <= 0:
        conf = read_attrs(features_path).get("semloc_features", {})
        max_keypoints = int((conf.get("conf") or {}).get("max_keypoints", 0)) if isinstance(conf, dict) else 0
    stats = KeypointStats(per_group={g: 0 for g in groups}, max_keypoints=max(0, max_keypoints))
    with FeaturesFile(features_path) as fh, MaskReader(masks_path) as masks:
        todo = list(names) if names is not None else list_entries(features_path)
        for name in tqdm(todo, desc="keypoint statistics", unit="img", disable=None):
            kpts, size = _keypoints_and_size(fh, name)
            per = {g: label_keypoints(kpts, masks.mask(name, g), margin, size) for g in groups}
            dyn = np.zeros(len(kpts), bool)
            for g, flags in per.items():
                dyn |= flags
                stats.per_group[g] += int(flags.sum())
            stats.images += 1
            stats.total += len(kpts)
            stats.dynamic += int(dyn.sum())
            stats.static += int((~dyn).sum())
    return stats


def format_stats_table(columns: Mapping[str, KeypointStats]) -> str:
    """Markdown table, one column per image set (e.g. ``{"queries": stats, "references": stats}``)."""
    cols = list(columns)
    rows = [s.rows() for s in columns.values()]
    lines = ["| Feature | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for i, (label, _) in enumerate(rows[0] if rows else []):
        lines.append(f"| {label} | " + " | ".join(r[i][1] for r in rows) + " |")
    return "\n".join(lines)


def reference_point_weights(model, features_path: str | Path, references: Iterable[str]) -> dict[int, float]:
    """Reference-side weight mode: the weight of each 3D point of ``model`` (a
    :class:`~semloc.localization.model.ReferenceModel`) is the smallest ``weights`` value of the
    reference keypoints observing it (a point seen on a dynamic object anywhere is down-weighted).
    Points of images without ``weights`` keep weight 1 (absent from the dict). The result is what
    :func:`semloc.pipeline.localize` takes as ``point_weights``."""
    out: dict[int, float] = {}
    with FeaturesFile(features_path) as fh:
        for name in references:
            weights = fh.weights(name) if name in model else None
            if weights is None:
                continue
            ids = model.point_ids(name)
            if len(ids) != len(weights):
                raise ValueError(
                    f"{name}: {len(weights)} weights in {features_path} but {len(ids)} keypoints in the model"
                )
            for pid, w in zip(ids[ids >= 0], weights[ids >= 0]):
                out[int(pid)] = min(out.get(int(pid), 1.0), float(w))
    return out
