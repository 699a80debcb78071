"""Homographic adaptation (thesis §4.7.3): pseudo-ground-truth interest points for real images.

For each image, ``num_homographies`` random homographies (the first is the identity) warp the
image; the detector's heatmap of every warped image is warped back, and the heatmaps are averaged
over the views that see each pixel. Thresholding and NMS of the aggregate give the points, which
are written with :class:`~semloc.io.h5.H5Store` (resumable: images already exported are skipped).

Semantic variant (b) of thesis Ch. 9: with ``drop_dynamic`` the points that fall on dynamic
classes (human, vehicle) of the image's label map are removed.
"""

from __future__ import annotations

import logging
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from semloc.config import field, to_dict
from semloc.features.superpoint import SuperPointNet, heatmap_keypoints, load_superpoint
from semloc.io.h5 import H5Store, read_entry
from semloc.training.common import set_threads
from semloc.training.data import ImageSourceConfig, dynamic_mask, training_images
from semloc.training.homographies import HomographyConfig, sample_homography, warp_image
from semloc.training.magicpoint import heatmaps

logger = logging.getLogger(__name__)


@dataclass
class AdaptationConfig:
    num_homographies: int = field(100, help="random homographies per image (the first is the identity)")
    homography: HomographyConfig = field(HomographyConfig(), help="homography ranges")
    threshold: float = field(0.015, help="minimum aggregated heatmap value of a pseudo-label point")
    nms_radius: int = field(4, help="NMS radius of the pseudo-label points")
    max_keypoints: int = field(600, help="keep at most this many points per image")
    border: int = field(4, help="drop points this close to the border")
    drop_dynamic: bool = field(False, help="semantic variant (b): remove points on human/vehicle labels")
    seed: int = field(0, help="seed of the homographies")
    batch: int = field(16, help="warped images per forward pass")
    precision: str = field("bf16", help="bf16 (faster on CPUs with AMX) or fp32 inference")


def adaptation_homographies(
    n: int, width: int, height: int, conf: HomographyConfig, rng: np.random.Generator
) -> list[np.ndarray]:
    """The identity followed by ``n - 1`` random homographies."""
    return [np.eye(3)] + [sample_homography(rng, width, height, conf) for _ in range(max(0, n - 1))]


def _is_identity(H: np.ndarray) -> bool:
    return bool(np.allclose(H, np.eye(3), atol=1e-12))


def homographic_adaptation(
    net: SuperPointNet, image: np.ndarray, homographies: list[np.ndarray], batch: int = 16, precision: str = "fp32"
) -> np.ndarray:
    """Aggregated H×W heatmap of a grayscale image over the given homographies."""
    h, w = image.shape
    total = np.zeros((h, w), np.float64)
    count = np.zeros((h, w), np.float64)
    ones = np.ones((h, w), np.float32)
    for i in range(0, len(homographies), batch):
        chunk = homographies[i : i + batch]
        warped = np.stack([image if _is_identity(H) else warp_image(image, H, (w, h)) for H in chunk])
        heat = heatmaps(net, torch.from_numpy(warped)[:, None], precision=precision).numpy()
        for H, hm in zip(chunk, heat):
            if _is_identity(H):
                total += hm
                count += 1
                continue
            Hinv = np.linalg.inv(H)
            valid = warp_image(ones, Hinv, (w, h), nearest=True)
            total += warp_image(hm, Hinv, (w, h)) * valid
            count += valid
    return (total / np.maximum(count, 1)).astype(np.float32)


def heatmap_points_of(heat: np.ndarray, conf: AdaptationConfig) -> tuple[np.ndarray, np.ndarray]:
    """Threshold + NMS of an aggregated heatmap → (points N×2, scores N)."""
    xy, scores = heatmap_keypoints(
        torch.from_numpy(heat), conf.threshold, conf.nms_radius, conf.max_keypoints, conf.border
    )
    return xy.numpy(), scores.numpy()


def static_points(xy: np.ndarray, labels: np.ndarray | None) -> np.ndarray:
    """Mask of the points not on a dynamic class (all True without labels)."""
    mask = dynamic_mask(labels)
    if mask is None or len(xy) == 0:
        return np.ones(len(xy), bool)
    ij = np.clip(np.round(xy).astype(int), 0, [mask.shape[1] - 1, mask.shape[0] - 1])
    return ~mask[ij[:, 1], ij[:, 0]]


def filter_pseudo_labels(source: str | Path, output: str | Path, sources: ImageSourceConfig) -> Path:
    """Semantic variant (b) without re-running the adaptation: copy a pseudo-label file, dropping
    the points on dynamic classes of each crop's label map."""
    from semloc.io.h5 import read_attrs

    attrs = read_attrs(source)
    attrs["drop_dynamic"] = True
    removed = 0
    with H5Store(output, attrs=attrs) as store:
        for t in tqdm(training_images(sources), desc="drop dynamic points", unit="img"):
            if t.key in store:
                continue
            entry = read_entry(source, t.key)
            keep = static_points(entry["points"], t.labels)
            removed += int((~keep).sum())
            store.put(
                t.key,
                {"points": entry["points"][keep], "scores": entry["scores"][keep], "image_size": entry["image_size"]},
            )
    logger.info("removed %d pseudo-label points on dynamic classes", removed)
    return Path(output)


def export_pseudo_labels(
    weights: str | Path,
    output: str | Path,
    sources: ImageSourceConfig,
    conf: AdaptationConfig,
    overwrite: bool = False,
    num_threads: int = 1,
) -> Path:
    """Run homographic adaptation with the detector ``weights`` on every training crop; write
    ``points`` (N×2), ``scores`` and ``image_size`` per crop key into ``output`` (HDF5)."""
    set_threads(num_threads)
    net = load_superpoint(weights)
    images = training_images(sources)
    attrs = {"adaptation": to_dict(conf), "sources": to_dict(sources), "weights": str(weights)}
    dropped = 0
    with H5Store(output, overwrite=overwrite, attrs=attrs) as store:
        todo = [t for t in images if t.key not in store]
        logger.info("homographic adaptation: %d of %d crops to do", len(todo), len(images))
        for t in tqdm(todo, desc="homographic adaptation", unit="img"):
            rng = np.random.default_rng([conf.seed, zlib.crc32(t.key.encode())])
            Hs = adaptation_homographies(conf.num_homographies, sources.width, sources.height, conf.homography, rng)
            heat = homographic_adaptation(net, t.image, Hs, conf.batch, conf.precision)
            xy, scores = heatmap_points_of(heat, conf)
            if conf.drop_dynamic:
                keep = static_points(xy, t.labels)
                dropped += int((~keep).sum())
                xy, scores = xy[keep], scores[keep]
            store.put(
                t.key,
                {
                    "points": xy.astype(np.float32),
                    "scores": scores.astype(np.float32),
                    "image_size": np.array([sources.width, sources.height], np.int32),
                },
            )
    if conf.drop_dynamic:
        logger.info("removed %d pseudo-label points on dynamic classes", dropped)
    return Path(output)


@dataclass
class ExportConfig:
    """Config of ``semloc train export-pseudo``."""

    weights: str = field("", help="MagicPoint weights (public state-dict format)")
    output: str = field("outputs/pseudo_labels.h5", help="HDF5 pseudo-label file")
    sources: ImageSourceConfig = field(ImageSourceConfig(), help="training images")
    adaptation: AdaptationConfig = field(AdaptationConfig(), help="homographic adaptation")
    overwrite: bool = field(False, help="redo crops already in the output")
    num_threads: int = field(1, help="torch threads (0 = torch default)")


def run_export(conf: ExportConfig) -> Path:
    if not conf.weights:
        raise FileNotFoundError("export-pseudo needs --set weights=MAGICPOINT.pth")
    return export_pseudo_labels(
        conf.weights, conf.output, conf.sources, conf.adaptation, overwrite=conf.overwrite, num_threads=conf.num_threads
    )
