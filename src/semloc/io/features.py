"""Features files (hloc layout, docs/formats.md): the one place that knows how features are stored.

One group per image name (slashes nest groups) with ``keypoints`` (N×2 float32, original-image
pixels, pixel centres at integer coordinates), ``descriptors`` (D×N, descriptor-major as in hloc;
float16 or float32), ``scores`` (N) and ``image_size`` (w, h); optional ``weights`` (N) from semantic
weight mode. The root attribute ``semloc_features`` describes the extractor and its config.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from semloc.errors import MissingEntryError
from semloc.io.h5 import EntryReader, read_attrs

#: the optional per-keypoint dataset of a features group (semantic weight mode, 0..1)
WEIGHTS = "weights"


@dataclass
class Features:
    keypoints: np.ndarray  # (N, 2) float32, original-image pixels
    scores: np.ndarray  # (N,) float32
    descriptors: np.ndarray  # (N, D) float32
    image_size: tuple[int, int]  # (width, height) of the original image

    def __post_init__(self) -> None:
        self.keypoints = np.asarray(self.keypoints, np.float32).reshape(-1, 2)
        self.scores = np.asarray(self.scores, np.float32).reshape(-1)
        self.descriptors = np.asarray(self.descriptors, np.float32)
        if self.descriptors.ndim == 1:
            self.descriptors = self.descriptors.reshape(len(self.keypoints), -1)
        n = len(self.keypoints)
        if len(self.scores) != n or len(self.descriptors) != n:
            raise ValueError(
                f"inconsistent features: {n} keypoints, {len(self.scores)} scores, {len(self.descriptors)} descriptors"
            )
        self.image_size = (int(self.image_size[0]), int(self.image_size[1]))

    def __len__(self) -> int:
        return len(self.keypoints)

    def subset(self, index: np.ndarray) -> Features:
        return Features(self.keypoints[index], self.scores[index], self.descriptors[index], self.image_size)


def features_to_arrays(feats: Features, as_half: bool) -> dict[str, np.ndarray]:
    desc = feats.descriptors.T  # hloc layout: D×N
    return {
        "keypoints": feats.keypoints.astype(np.float32),
        "descriptors": desc.astype(np.float16 if as_half else np.float32),
        "scores": feats.scores.astype(np.float32),
        "image_size": np.array(feats.image_size, np.int32),
    }


def as_stored(feats: Features, as_half: bool) -> Features:
    """``feats`` as a features file would give them back (descriptors through float16 when
    ``as_half``): an image localized in memory sees exactly what the pipeline reads from its files."""
    arrays = features_to_arrays(feats, as_half)
    return Features(arrays["keypoints"], arrays["scores"], arrays["descriptors"].astype(np.float32).T, feats.image_size)


def read_features(path: str | Path, name: str) -> Features:
    """Load one image's features from a features file (descriptors returned N×D float32)."""
    with h5py.File(path, "r") as fh:
        return _read_group(fh, name, Path(path))


def _read_group(fh: h5py.File, name: str, path: Path) -> Features:
    if name not in fh:
        raise MissingEntryError(f"image {name!r} not found in features file {path}")
    grp = fh[name]
    kpts = grp["keypoints"][()]
    desc = grp["descriptors"][()].astype(np.float32).T
    scores = grp["scores"][()] if "scores" in grp else np.ones(len(kpts), np.float32)
    w, h = (int(v) for v in grp["image_size"][()])
    return Features(kpts, scores, desc, (w, h))


#: how the key of an extractor description without one (a file of semloc 0.1.x) is recomputed from the
#: config it recorded; set by :mod:`semloc.features.base`, which knows the models (this layer does not)
_LEGACY_KEY_RULE: list[Callable[[dict], dict | None]] = []


def set_legacy_key_rule(rule: Callable[[dict], dict | None]) -> None:
    """Install the features layer's conversion of a 0.1.x extractor description into its key."""
    _LEGACY_KEY_RULE[:] = [rule]


def features_producer(info: dict) -> dict:
    """The identity a features file is made with: ``{"stage": "features", **key}``, where ``key`` is the
    extractor's one key (:func:`semloc.features.base.extractor_key`: the used config, weights stamp and
    precision) recorded in ``info``. A description written by semloc 0.1.x records no key: it is
    recomputed from the config it recorded, so a finished file of that version is accepted as it is."""
    key = info.get("key")
    if not isinstance(key, dict) and _LEGACY_KEY_RULE:
        key = _LEGACY_KEY_RULE[0](info)
    if isinstance(key, dict):
        return {"stage": "features", **key}
    # no key and no known model: the whole description, less what changes where or how much it runs
    skip = ("device", "max_pixels", "precision")
    conf = {k: v for k, v in dict(info.get("conf") or {}).items() if k not in skip}
    top = {k: v for k, v in info.items() if k != "conf"}
    for part in (conf, top):  # torch, the reference runtime, leaves files made before runtimes existed as they were
        if part.get("runtime", "torch") == "torch":
            part.pop("runtime", None)
    return {"stage": "features", **top, "conf": conf}


def features_info(path: str | Path) -> dict:
    """The extractor description stored in a features file's root attributes."""
    attrs = read_attrs(path)
    return attrs.get("semloc_features", {}) if isinstance(attrs.get("semloc_features"), dict) else {}


class FeaturesFile(EntryReader):
    """A features file opened once for many reads (``with FeaturesFile(path) as f: f.read(name)``)."""

    def __init__(self, path: str | Path):
        super().__init__(path, "features file")

    def read(self, name: str) -> Features:
        return _read_group(self._file(), name, self.path)

    def num_keypoints(self, name: str) -> int:
        """How many keypoints ``name`` has (reads only the dataset's shape)."""
        if name not in self:
            raise MissingEntryError(f"{self.path}: no features for {name}")
        return self.shape(name, "keypoints")[0]

    def weights(self, name: str) -> np.ndarray | None:
        """The per-keypoint ``weights`` of ``name`` (semantic weight mode), or None when it has none."""
        if not self.has(name, WEIGHTS):
            return None
        return np.asarray(self.array(name, WEIGHTS), np.float32)
