"""Contact sheet of a generated dataset: for each condition a few images next to their colour-coded labels."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from semloc.io.atomic import atomic_write_bytes
from semloc.semantics.cityscapes import LABELS

logger = logging.getLogger(__name__)


def label_palette() -> np.ndarray:
    """256×3 uint8 RGB lookup table: Cityscapes labelId → official colour (sky blue for unknown ids)."""
    lut = np.zeros((256, 3), np.uint8)
    for lab in LABELS:
        if 0 <= lab.id < 256:
            lut[lab.id] = lab.color
    return lut


def colorize(labels: np.ndarray) -> np.ndarray:
    return label_palette()[labels]


def _tile(img: np.ndarray, labels: np.ndarray, width: int) -> np.ndarray:
    h = int(round(img.shape[0] * width / img.shape[1]))
    a = cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA)
    b = cv2.resize(colorize(labels), (width, h), interpolation=cv2.INTER_NEAREST)
    return np.concatenate([a, b], axis=1)


def contact_sheet(root: str | Path, output: str | Path | None = None, per_condition: int = 3, width: int = 320) -> Path:
    """Write ``preview.png`` (or ``output``): one row per condition (reference day first), ``per_condition``
    evenly spaced images of that condition, each with its label image."""
    from semloc.datasets.synth import load_synth_dataset, read_labels

    root = Path(root)
    ds = load_synth_dataset(root)
    by_cond: dict[str, list] = {
        "reference (" + (ds.references[0].condition if ds.references else "") + ")": ds.references
    }
    for q in ds.queries:
        by_cond.setdefault(q.condition, []).append(q)
    rows = []
    for cond, recs in by_cond.items():
        if not recs:
            continue
        pick = [recs[int(i)] for i in np.linspace(0, len(recs) - 1, min(per_condition, len(recs)))]
        tiles = []
        for rec in pick:
            bgr = cv2.imread(str(ds.image_dir / rec.name), cv2.IMREAD_COLOR)
            if bgr is None:
                raise FileNotFoundError(f"cannot read {ds.image_dir / rec.name}")
            tiles.append(_tile(bgr[..., ::-1], read_labels(ds, rec.name), width))
        while len(tiles) < per_condition:
            tiles.append(np.zeros_like(tiles[0]))
        row = np.concatenate(tiles, axis=1)
        band = np.full((28, row.shape[1], 3), 30, np.uint8)
        cv2.putText(band, cond, (8, 20), cv2.FONT_HERSHEY_DUPLEX, 0.65, (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(np.concatenate([band, row], axis=0))
    sheet = np.concatenate(rows, axis=0)
    out = Path(output) if output else root / "preview.png"
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(sheet[..., ::-1]))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    atomic_write_bytes(out, buf.tobytes())
    logger.info("contact sheet written to %s (%d conditions)", out, len(rows))
    return out
