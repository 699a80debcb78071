"""The Cityscapes label table, the thesis's groups of classes, and label-map conversions.

Label maps in semloc are Cityscapes **labelIds** images (uint8, H×W): the ``id`` column below. A
segmentation model trained on Cityscapes predicts **trainIds** (19 evaluated classes, 255 = ignore)
and its prediction images are often saved in the Cityscapes **colour palette**; both are converted
to labelIds here (:func:`train_ids_to_label_ids`, :func:`palette_to_label_ids`).

Groups of classes (thesis §8.4) aggregate classes; a group is a set of class names and its mask is
the union of its classes' pixels (:func:`group_mask`)::

    human   (h) = person, rider
    vehicle (v) = car, truck, bus, caravan, trailer, train, motorcycle, bicycle, license plate
    sky     (s) = sky
    nature  (n) = vegetation, terrain

Users can add or override groups (``SemanticsConfig.groups``); :func:`resolve_groups` merges them.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from semloc.errors import SemlocError


@dataclass(frozen=True)
class Label:
    """One row of the Cityscapes label table (cityscapesScripts ``labels.py``)."""

    name: str
    id: int  # value in *_labelIds.png
    train_id: int  # value predicted by models trained on the 19 evaluated classes; 255/-1 = not trained
    category: str
    category_id: int
    has_instances: bool
    ignore_in_eval: bool
    color: tuple[int, int, int]  # RGB in the official palette


# fmt: off
LABELS: tuple[Label, ...] = (
    Label("unlabeled",             0, 255, "void",         0, False, True,  (0, 0, 0)),
    Label("ego vehicle",           1, 255, "void",         0, False, True,  (0, 0, 0)),
    Label("rectification border",  2, 255, "void",         0, False, True,  (0, 0, 0)),
    Label("out of roi",            3, 255, "void",         0, False, True,  (0, 0, 0)),
    Label("static",                4, 255, "void",         0, False, True,  (0, 0, 0)),
    Label("dynamic",               5, 255, "void",         0, False, True,  (111, 74, 0)),
    Label("ground",                6, 255, "void",         0, False, True,  (81, 0, 81)),
    Label("road",                  7,   0, "flat",         1, False, False, (128, 64, 128)),
    Label("sidewalk",              8,   1, "flat",         1, False, False, (244, 35, 232)),
    Label("parking",               9, 255, "flat",         1, False, True,  (250, 170, 160)),
    Label("rail track",           10, 255, "flat",         1, False, True,  (230, 150, 140)),
    Label("building",             11,   2, "construction", 2, False, False, (70, 70, 70)),
    Label("wall",                 12,   3, "construction", 2, False, False, (102, 102, 156)),
    Label("fence",                13,   4, "construction", 2, False, False, (190, 153, 153)),
    Label("guard rail",           14, 255, "construction", 2, False, True,  (180, 165, 180)),
    Label("bridge",               15, 255, "construction", 2, False, True,  (150, 100, 100)),
    Label("tunnel",               16, 255, "construction", 2, False, True,  (150, 120, 90)),
    Label("pole",                 17,   5, "object",       3, False, False, (153, 153, 153)),
    Label("polegroup",            18, 255, "object",       3, False, True,  (153, 153, 153)),
    Label("traffic light",        19,   6, "object",       3, False, False, (250, 170, 30)),
    Label("traffic sign",         20,   7, "object",       3, False, False, (220, 220, 0)),
    Label("vegetation",           21,   8, "nature",       4, False, False, (107, 142, 35)),
    Label("terrain",              22,   9, "nature",       4, False, False, (152, 251, 152)),
    Label("sky",                  23,  10, "sky",          5, False, False, (70, 130, 180)),
    Label("person",               24,  11, "human",        6, True,  False, (220, 20, 60)),
    Label("rider",                25,  12, "human",        6, True,  False, (255, 0, 0)),
    Label("car",                  26,  13, "vehicle",      7, True,  False, (0, 0, 142)),
    Label("truck",                27,  14, "vehicle",      7, True,  False, (0, 0, 70)),
    Label("bus",                  28,  15, "vehicle",      7, True,  False, (0, 60, 100)),
    Label("caravan",              29, 255, "vehicle",      7, True,  True,  (0, 0, 90)),
    Label("trailer",              30, 255, "vehicle",      7, True,  True,  (0, 0, 110)),
    Label("train",                31,  16, "vehicle",      7, True,  False, (0, 80, 100)),
    Label("motorcycle",           32,  17, "vehicle",      7, True,  False, (0, 0, 230)),
    Label("bicycle",              33,  18, "vehicle",      7, True,  False, (119, 11, 32)),
    Label("license plate",        -1,  -1, "vehicle",      7, False, True,  (0, 0, 142)),
)
# fmt: on

#: number of classes a Cityscapes-trained model predicts (trainIds 0..18)
NUM_TRAIN_IDS = 19

_BY_NAME = {label.name: label for label in LABELS}
_BY_ID = {label.id: label for label in LABELS if label.id >= 0}
_BY_TRAIN_ID = {label.train_id: label for label in LABELS if 0 <= label.train_id < 255}

#: the thesis's four groups of classes (§8.4)
THESIS_GROUPS: dict[str, tuple[str, ...]] = {
    "human": ("person", "rider"),
    "vehicle": ("car", "truck", "bus", "caravan", "trailer", "train", "motorcycle", "bicycle", "license plate"),
    "sky": ("sky",),
    "nature": ("vegetation", "terrain"),
}
#: one-letter aliases used in the thesis's tables (h, v, s, n)
GROUP_ALIASES: dict[str, str] = {"h": "human", "v": "vehicle", "s": "sky", "n": "nature"}
#: alias order of combination names, as in the thesis's Table 8.1 ("hnsv")
ALIAS_ORDER = "hnsv"


class UnknownClassError(SemlocError, KeyError):
    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def label_by_name(name: str) -> Label:
    key = name.strip().lower().replace("_", " ")
    if key not in _BY_NAME:
        raise UnknownClassError(f"unknown Cityscapes class {name!r}; known: {', '.join(_BY_NAME)}")
    return _BY_NAME[key]


def label_by_id(label_id: int) -> Label:
    if label_id not in _BY_ID:
        raise UnknownClassError(f"unknown Cityscapes labelId {label_id}; valid: 0..33")
    return _BY_ID[label_id]


def label_by_train_id(train_id: int) -> Label:
    if train_id not in _BY_TRAIN_ID:
        raise UnknownClassError(f"unknown Cityscapes trainId {train_id}; valid: 0..{NUM_TRAIN_IDS - 1}")
    return _BY_TRAIN_ID[train_id]


def lookup_label(key: str | int) -> Label:
    """A label from a class name or a labelId (ints and digit strings are labelIds)."""
    if isinstance(key, (int, np.integer)) and not isinstance(key, bool):
        return label_by_id(int(key))
    if isinstance(key, str) and key.strip().lstrip("-").isdigit():
        return label_by_id(int(key))
    return label_by_name(str(key))


# -- groups -------------------------------------------------------------------------------------


def resolve_groups(extra: Mapping[str, Iterable[str]] | None = None) -> dict[str, tuple[str, ...]]:
    """The thesis groups merged with user groups (``name -> class names``; a user group overrides).

    Every class name is checked against the table, so a typo fails here with a clear message.
    """
    groups = dict(THESIS_GROUPS)
    for name, classes in (extra or {}).items():
        if name in GROUP_ALIASES:
            raise ValueError(f"group name {name!r} is reserved as an alias of {GROUP_ALIASES[name]!r}")
        classes = tuple(classes)
        if not classes:
            raise ValueError(f"group {name!r} has no classes")
        for cls in classes:
            try:
                label_by_name(cls)
            except UnknownClassError as err:
                raise ValueError(f"group {name!r}: {err}") from err
        groups[name] = tuple(label_by_name(c).name for c in classes)
    return groups


def canonical_group(name: str, groups: Mapping[str, Iterable[str]] | None = None) -> str:
    """Full group name from a name or a one-letter alias; unknown names raise ``ValueError``."""
    known = groups if groups is not None else THESIS_GROUPS
    full = GROUP_ALIASES.get(name, name)
    if full not in known:
        raise ValueError(f"unknown group {name!r}; known: {', '.join(sorted(known))} (aliases h, v, s, n)")
    return full


def parse_groups(spec: str | Iterable[str], groups: Mapping[str, Iterable[str]] | None = None) -> list[str]:
    """Group names from ``"hv"``, ``"h,v"``, ``"human,vehicle"`` or a list; order kept, duplicates dropped.

    A string without commas that is not itself a group name is read letter by letter as aliases.
    """
    known = groups if groups is not None else THESIS_GROUPS
    if isinstance(spec, str):
        text = spec.strip()
        if not text or text.lower() in ("none", "-"):
            items: list[str] = []
        elif "," in text:
            items = [s.strip() for s in text.split(",") if s.strip()]
        elif text in known or text in GROUP_ALIASES:
            items = [text]
        else:
            items = list(text)
    else:
        items = [g for part in spec for g in (parse_groups(part, known) if isinstance(part, str) else [part])]
    out: list[str] = []
    for item in items:
        full = canonical_group(item, known)
        if full not in out:
            out.append(full)
    return out


def group_label_ids(group: str, groups: Mapping[str, Iterable[str]] | None = None) -> list[int]:
    """labelIds of a group's classes (classes without a labelId, e.g. license plate, are skipped)."""
    known = groups if groups is not None else THESIS_GROUPS
    full = canonical_group(group, known)
    return sorted({label_by_name(c).id for c in known[full] if label_by_name(c).id >= 0})


def group_mask(label_map: np.ndarray, group: str, groups: Mapping[str, Iterable[str]] | None = None) -> np.ndarray:
    """Boolean mask of the pixels of ``label_map`` (labelIds) that belong to ``group``."""
    return np.isin(label_map, group_label_ids(group, groups))


def combination_name(groups: Iterable[str]) -> str:
    """Thesis-style short name of a combination of thesis groups, e.g. ``["human", "sky"] -> "hs"``.

    Groups without an alias keep their name, joined with ``+``.
    """
    inverse = {v: k for k, v in GROUP_ALIASES.items()}
    groups = list(groups)
    letters = sorted((inverse[g] for g in groups if g in inverse), key=ALIAS_ORDER.index)
    others = sorted(g for g in groups if g not in inverse)
    return "+".join(["".join(letters)] * bool(letters) + others) or "none"


def group_combinations(groups: Iterable[str] = ("human", "vehicle", "sky", "nature")) -> list[tuple[str, ...]]:
    """All non-empty combinations of ``groups`` (15 for the thesis's four), smallest first."""
    groups = list(groups)
    return [combo for r in range(1, len(groups) + 1) for combo in itertools.combinations(groups, r)]


# -- conversions ----------------------------------------------------------------------------------


def train_id_lut() -> np.ndarray:
    """256-entry lookup table trainId -> labelId (ignore / unknown -> 0 = unlabeled)."""
    lut = np.zeros(256, np.uint8)
    for tid, label in _BY_TRAIN_ID.items():
        lut[tid] = label.id
    return lut


def train_ids_to_label_ids(train_ids: np.ndarray) -> np.ndarray:
    """Convert a trainId map (0..18, 255 = ignore) to labelIds (uint8)."""
    arr = np.asarray(train_ids)
    if arr.size and (arr.min() < 0 or arr.max() > 255):
        raise ValueError(f"trainId map has values outside 0..255 ({arr.min()}..{arr.max()})")
    return train_id_lut()[arr.astype(np.uint8)]


def _palette() -> dict[tuple[int, int, int], int]:
    """Colour -> labelId. Colours shared by several classes map to the one a model predicts:
    black -> unlabeled, grey (153,153,153) -> pole, (0,0,142) -> car."""
    colors: dict[tuple[int, int, int], int] = {}
    for label in LABELS:
        if label.id < 0:
            continue
        current = colors.get(label.color)
        if current is None or (not (0 <= _BY_ID[current].train_id < 255) and 0 <= label.train_id < 255):
            colors[label.color] = label.id
    return colors


def palette_to_label_ids(rgb: np.ndarray, strict: bool = True) -> np.ndarray:
    """Convert a Cityscapes-palette colour image (H×W×3 uint8 RGB) to a labelIds map.

    With ``strict`` a colour that is not in the palette (e.g. a JPEG-compressed or blended
    visualisation) raises ``ValueError`` naming it; otherwise such pixels get the nearest colour.
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] < 3:
        raise ValueError(f"palette image must be H×W×3, got shape {rgb.shape}")
    if rgb.dtype != np.uint8:
        if rgb.max(initial=0) <= 1.0:
            rgb = np.round(rgb * 255)
        rgb = rgb.astype(np.uint8)
    rgb = rgb[..., :3]
    colors = _palette()
    keys = np.array([(r << 16) | (g << 8) | b for r, g, b in colors], np.int64)
    ids = np.array(list(colors.values()), np.uint8)
    codes = (rgb[..., 0].astype(np.int64) << 16) | (rgb[..., 1].astype(np.int64) << 8) | rgb[..., 2]
    order = np.argsort(keys)
    keys, ids = keys[order], ids[order]
    pos = np.clip(np.searchsorted(keys, codes), 0, len(keys) - 1)
    found = keys[pos] == codes
    out = ids[pos]
    if not found.all():
        bad = np.unique(codes[~found])
        if strict:
            shown = ", ".join(str(((c >> 16) & 255, (c >> 8) & 255, c & 255)) for c in bad[:5])
            raise ValueError(f"{len(bad)} colour(s) not in the Cityscapes palette, e.g. {shown}")
        table = np.array(list(colors), np.float32)[order]
        flat = rgb[~found].astype(np.float32)
        nearest = np.argmin(((flat[:, None, :] - table[None]) ** 2).sum(-1), axis=1)
        out = out.copy()
        out[~found] = ids[nearest]
    return out


def label_ids_to_palette(label_map: np.ndarray) -> np.ndarray:
    """Colour visualisation (H×W×3 uint8) of a labelIds map."""
    lut = np.zeros((256, 3), np.uint8)
    for label in LABELS:
        if label.id >= 0:
            lut[label.id] = label.color
    return lut[np.asarray(label_map, np.uint8)]


def validate_label_map(label_map: np.ndarray, source: str) -> np.ndarray:
    """Check that ``label_map`` is a 2-D labelIds map (values 0..33); returns it as uint8."""
    arr = np.asarray(label_map)
    if arr.ndim != 2:
        raise ValueError(f"{source}: a label map must be 2-D (labelIds), got shape {arr.shape}")
    if arr.size and (arr.min() < 0 or arr.max() > max(_BY_ID)):
        raise ValueError(
            f"{source}: values {int(arr.min())}..{int(arr.max())} are not Cityscapes labelIds (0..{max(_BY_ID)})"
        )
    return arr.astype(np.uint8)
