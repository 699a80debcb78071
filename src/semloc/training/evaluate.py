"""Detector evaluation (thesis Tables 9.1 and 9.2) and the semantic-variant comparison.

* :func:`shapes_map` — mAP of detections on held-out Synthetic Shapes (clean and noisy).
* :func:`hpatches_repeatability` — repeatability on illumination (``i_*``) and viewpoint (``v_*``)
  sequences at a given NMS radius.
* :func:`dynamic_share` — share of a detector's keypoints that fall on human/vehicle labels.

A *detector* is a function from a grayscale float32 image to a same-size score heatmap;
:func:`classical_detectors` gives FAST, Harris, Shi-Tomasi and a random baseline (OpenCV), and
:func:`network_detector` wraps a MagicPoint/SuperPoint network.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from semloc.config import field, to_dict
from semloc.features.superpoint import SuperPointNet, heatmap_keypoints, load_superpoint
from semloc.training.data import dynamic_mask
from semloc.training.hpatches import Sequence
from semloc.training.magicpoint import heatmaps
from semloc.training.metrics import APAccumulator, repeatability
from semloc.training.shapes import ShapesConfig, sample_at

logger = logging.getLogger(__name__)

Detector = Callable[[np.ndarray], np.ndarray]
#: keypoint list detector: grayscale image → (N×2 xy, N scores)
PointDetector = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]

#: seed offset of the Synthetic Shapes test set (distinct from training and validation)
TEST_SEED_OFFSET = 20_000


@dataclass
class DetectorEvaluationConfig:
    shapes_images: int = field(1000, help="held-out Synthetic Shapes images (thesis: 1000)")
    noise_sigma: float = field(0.08, help="Gaussian noise std of the 'noise' Synthetic Shapes set")
    correct_distance: float = field(2.0, help="mAP: a detection within this many px of a GT point is correct")
    map_nms: int = field(4, help="NMS radius for mAP")
    map_max_keypoints: int = field(300, help="mAP: at most this many detections per image")
    rep_keypoints: int = field(300, help="repeatability: keypoints per image")
    rep_distance: float = field(3.0, help="repeatability: correct distance in px")
    rep_nms: list[int] = field([4, 8], help="NMS radii of the repeatability table")
    seed: int = field(0, help="seed of the test shapes and random baseline")
    models: dict[str, str] = field({}, help="name → MagicPoint/SuperPoint weights file to evaluate")
    hpatches: str = field("", help="HPatches-layout folder ('' = generate the HPatches-like set under output)")
    extractors: list[str] = field(["sift", "aliked-n16"], help="semloc extractor presets in the repeatability table")
    dynamic_images: str = field("", help="folder of benchmark images for the dynamic-share comparison")
    dynamic_labels: str = field("", help="matching folder of Cityscapes labelIds PNGs")
    dynamic_keypoints: int = field(1024, help="keypoints per image for the dynamic share")
    tables: list[str] = field(
        ["shapes", "repeatability", "dynamic"], help="which tables: shapes (9.1), repeatability (9.2), dynamic"
    )
    output: str = field("outputs/detector_eval", help="folder for the tables (tables.md, results.json)")
    num_threads: int = field(1, help="torch threads (0 = torch default)")


# -- detectors ---------------------------------------------------------------------------------


def _normalise(heat: np.ndarray) -> np.ndarray:
    """Scale a response map to max 1 so scores are comparable across images (pooled mAP)."""
    top = float(heat.max())
    return (heat / top).astype(np.float32) if top > 0 else heat.astype(np.float32)


def harris(img: np.ndarray) -> np.ndarray:
    """Harris response (block 3, Sobel 3, k 0.04), negative values clipped, max-normalised."""
    return _normalise(np.maximum(cv2.cornerHarris(img.astype(np.float32), 3, 3, 0.04), 0))


def shi_tomasi(img: np.ndarray) -> np.ndarray:
    """Shi-Tomasi minimum eigenvalue (block 3, Sobel 3), max-normalised."""
    return _normalise(cv2.cornerMinEigenVal(img.astype(np.float32), 3, 3))


def fast(img: np.ndarray, threshold: int = 10) -> np.ndarray:
    """FAST-9 scores (OpenCV computes scores only with its own NMS) as a max-normalised heatmap."""
    gray8 = np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)
    det = cv2.FastFeatureDetector_create(threshold=threshold, nonmaxSuppression=True)
    heat = np.zeros(img.shape, np.float32)
    for kp in det.detect(gray8, None):
        x, y = int(round(kp.pt[0])), int(round(kp.pt[1]))
        heat[y, x] = max(heat[y, x], kp.response)
    return _normalise(heat)


def random_detector(seed: int = 0) -> Detector:
    rng = np.random.default_rng(seed)
    return lambda img: rng.random(img.shape).astype(np.float32)


def classical_detectors(seed: int = 0) -> dict[str, Detector]:
    return {"FAST": fast, "Harris": harris, "Shi": shi_tomasi, "Random": random_detector(seed)}


def network_detector(net: SuperPointNet | str | Path) -> Detector:
    """Heatmap detector of a MagicPoint/SuperPoint network or weights file."""
    model = load_superpoint(net) if isinstance(net, (str, Path)) else net

    def detect(img: np.ndarray) -> np.ndarray:
        return heatmaps(model, torch.from_numpy(np.ascontiguousarray(img, np.float32))[None, None])[0].numpy()

    return detect


def heatmap_points(heat: np.ndarray, nms: int, k: int, border: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Top-``k`` NMS'd maxima (score > 0) of a heatmap."""
    xy, scores = heatmap_keypoints(torch.from_numpy(np.ascontiguousarray(heat, np.float32)), 0.0, nms, k, border)
    return xy.numpy(), scores.numpy()


def extractor_points(preset: str, k: int, **overrides) -> PointDetector:
    """A semloc extractor preset (e.g. ``sift``, ``aliked-n16``) as a keypoint detector."""
    from semloc.features.base import build_extractor
    from semloc.features.presets import extractor_preset

    ext = build_extractor(extractor_preset(preset, {"max_keypoints": k, "resize_max": 0, **overrides}))

    def detect(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        feats = ext(np.repeat(img[..., None], 3, axis=2) if not ext.conf.grayscale else img)
        return feats.keypoints, feats.scores

    return detect


# -- Table 9.1 ---------------------------------------------------------------------------------


def shapes_test_set(n: int, noise_sigma: float, seed: int = 0, shapes: ShapesConfig | None = None):
    """Held-out Synthetic Shapes (clean: ``noise_sigma`` 0) — images and GT points."""
    conf = shapes or ShapesConfig()
    # clean: no photometric changes; noisy: photometric changes + Gaussian noise
    conf = ShapesConfig(**{**conf.__dict__, "noise_sigma": noise_sigma, "photometric": noise_sigma > 0})
    samples = [sample_at(conf, seed + TEST_SEED_OFFSET, i) for i in range(n)]
    return [s.image for s in samples], [s.points for s in samples]


def shapes_map(
    detector: Detector, images: list[np.ndarray], gts: list[np.ndarray], conf: DetectorEvaluationConfig
) -> float:
    acc = APAccumulator(dist=conf.correct_distance)
    for img, gt in zip(images, gts):
        xy, scores = heatmap_points(detector(img), conf.map_nms, conf.map_max_keypoints, border=0)
        acc.add(xy, scores, gt)
    return acc.value()


# -- Table 9.2 ---------------------------------------------------------------------------------


def hpatches_repeatability(
    points: PointDetector, sequences: list[Sequence], conf: DetectorEvaluationConfig, desc: str = "repeatability"
) -> dict[str, float]:
    """Mean repeatability over the pairs (1, k) of illumination (``i``) and viewpoint (``v``) sequences."""
    scores: dict[str, list[float]] = {"i": [], "v": []}
    for seq in tqdm(sequences, desc=desc, unit="seq", leave=False):
        kp0, _ = points(seq.images[0])
        size0 = seq.images[0].shape[::-1]
        for img, H in zip(seq.images[1:], seq.homographies):
            kp1, _ = points(img)
            scores[seq.kind].append(repeatability(kp0, kp1, H, size0, img.shape[::-1], conf.rep_distance))
    return {k: float(np.mean(v)) if v else float("nan") for k, v in scores.items()}


def heatmap_point_detector(detector: Detector, nms: int, k: int) -> PointDetector:
    return lambda img: heatmap_points(detector(img), nms, k)


# -- semantic variants -------------------------------------------------------------------------


def dynamic_share(points: PointDetector, images: list[np.ndarray], labels: list[np.ndarray]) -> float:
    """Share of detected keypoints lying on dynamic (human/vehicle) labels, pooled over images."""
    on, total = 0, 0
    for img, lab in zip(images, labels):
        xy, _ = points(img)
        if len(xy) == 0:
            continue
        ij = np.clip(np.round(xy).astype(int), 0, [img.shape[1] - 1, img.shape[0] - 1])
        mask = dynamic_mask(lab)
        on += int(mask[ij[:, 1], ij[:, 0]].sum())
        total += len(xy)
    return on / total if total else float("nan")


def format_table(rows: dict[str, dict[str, float]], columns: list[str], title: str) -> str:
    """Markdown table: one row per method, one column per metric."""
    lines = [f"**{title}**", "", "| method | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]
    for name, vals in rows.items():
        cells = [
            f"{vals[c]:.3f}" if isinstance(vals.get(c), float) and np.isfinite(vals[c]) else "n/a" for c in columns
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# -- the whole evaluation ----------------------------------------------------------------------


def table_9_1(conf: DetectorEvaluationConfig) -> dict[str, dict[str, float]]:
    """mAP on clean and noisy held-out shapes for every model and the classical detectors."""
    sets = {
        "no noise": shapes_test_set(conf.shapes_images, 0.0, conf.seed),
        "noise": shapes_test_set(conf.shapes_images, conf.noise_sigma, conf.seed),
    }
    detectors = {name: network_detector(path) for name, path in conf.models.items()}
    detectors.update(classical_detectors(conf.seed))
    rows: dict[str, dict[str, float]] = {}
    for name, det in tqdm(detectors.items(), desc="Table 9.1", unit="detector"):
        rows[name] = {col: shapes_map(det, imgs, gts, conf) for col, (imgs, gts) in sets.items()}
        logger.info("mAP %s: %s", name, rows[name])
    return rows


def _cached(detector: Detector) -> Detector:
    """Memoise a detector per image object (the sequences stay in memory during the table)."""
    cache: dict[int, np.ndarray] = {}

    def detect(img: np.ndarray) -> np.ndarray:
        if id(img) not in cache:
            cache[id(img)] = detector(img)
        return cache[id(img)]

    return detect


def table_9_2(conf: DetectorEvaluationConfig, sequences: list[Sequence]) -> dict[str, dict[str, float]]:
    """Repeatability on illumination (IS) and viewpoint (VS) sequences at each NMS radius."""
    heat = {name: network_detector(path) for name, path in conf.models.items()}
    heat.update(classical_detectors(conf.seed))
    heat = {name: _cached(det) for name, det in heat.items()}  # one heatmap per image for all NMS radii
    rows: dict[str, dict[str, float]] = {name: {} for name in list(heat) + list(conf.extractors)}
    for nms in conf.rep_nms:
        for name, det in heat.items():
            rep = hpatches_repeatability(heatmap_point_detector(det, nms, conf.rep_keypoints), sequences, conf, name)
            rows[name].update({f"IS, NMS={nms}": rep["i"], f"VS, NMS={nms}": rep["v"]})
        for preset in conf.extractors:
            try:
                pts = extractor_points(preset, conf.rep_keypoints, nms_radius=nms)
            except Exception as err:  # an extractor whose package is missing: reported, not fatal
                logger.warning("extractor %s unavailable: %s", preset, err)
                continue
            rep = hpatches_repeatability(pts, sequences, conf, preset)
            rows[preset].update({f"IS, NMS={nms}": rep["i"], f"VS, NMS={nms}": rep["v"]})
    return rows


def dynamic_table(conf: DetectorEvaluationConfig) -> dict[str, dict[str, float]]:
    """Share of keypoints on dynamic classes per model, on the given benchmark images."""
    from semloc.io.images import list_images, read_image
    from semloc.training.data import _read_labels

    names = list_images(conf.dynamic_images)
    images = [read_image(Path(conf.dynamic_images) / n, grayscale=True) for n in names]
    labels = [_read_labels(Path(conf.dynamic_labels) / Path(n).with_suffix(".png")) for n in names]
    rows = {}
    for name, path in conf.models.items():
        pts = heatmap_point_detector(network_detector(path), 4, conf.dynamic_keypoints)
        rows[name] = {"dynamic share": dynamic_share(pts, images, labels)}
    rows["labelled dynamic area"] = {"dynamic share": float(np.mean([dynamic_mask(l).mean() for l in labels]))}
    return rows


def run_evaluation(conf: DetectorEvaluationConfig) -> Path:
    """Tables 9.1 and 9.2 (and the dynamic share when benchmark images are given) → tables.md."""
    import json

    from semloc.io.atomic import atomic_write_text
    from semloc.training.common import set_threads
    from semloc.training.hpatches import generate_hpatches_like, read_hpatches

    set_threads(conf.num_threads)
    out = Path(conf.output)
    out.mkdir(parents=True, exist_ok=True)
    unknown = set(conf.tables) - {"shapes", "repeatability", "dynamic"}
    if unknown:
        raise ValueError(f"tables: unknown {sorted(unknown)}; choose from shapes, repeatability, dynamic")
    results: dict[str, dict] = {}
    parts = []
    if "shapes" in conf.tables:
        results["table_9_1"] = table_9_1(conf)
        parts.append(
            format_table(
                results["table_9_1"],
                ["no noise", "noise"],
                f"mAP on {conf.shapes_images} held-out Synthetic Shapes (noise sigma {conf.noise_sigma})",
            )
        )
    if "repeatability" in conf.tables:
        hp_root = (
            Path(conf.hpatches) if conf.hpatches else generate_hpatches_like(out / "hpatches_like", seed=conf.seed)
        )
        sequences = read_hpatches(hp_root)
        results["table_9_2"] = table_9_2(conf, sequences)
        parts.append(
            format_table(
                results["table_9_2"],
                [f"{k}, NMS={n}" for n in conf.rep_nms for k in ("IS", "VS")],
                f"Repeatability ({conf.rep_keypoints} keypoints, {conf.rep_distance:g} px) on {hp_root.name}: "
                f"{sum(s.kind == 'i' for s in sequences)} illumination, {sum(s.kind == 'v' for s in sequences)} viewpoint sequences",
            )
        )
    if "dynamic" in conf.tables and conf.dynamic_images:
        results["dynamic"] = dynamic_table(conf)
        parts.append(format_table(results["dynamic"], ["dynamic share"], "Share of keypoints on dynamic classes"))
    text = "\n\n".join(parts) + "\n"
    atomic_write_text(out / "tables.md", text)
    atomic_write_text(out / "results.json", json.dumps({"config": to_dict(conf), **results}, indent=2))
    return out / "tables.md"
