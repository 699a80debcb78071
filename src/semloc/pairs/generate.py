"""Pair generation. Every function writes a pairs file (``name0 name1`` per line) and returns its path.

The order of the pairs is deterministic: for each image (in name order) its partners by increasing
distance (poses) or decreasing number of shared 3D points (covisibility), ties broken by name.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from semloc.datasets.base import ImageRecord
from semloc.geometry import Pose
from semloc.io.pairs import write_pairs
from semloc.pairs.config import PairsConfig

logger = logging.getLogger(__name__)


def _posed(records: Sequence[ImageRecord], side: str) -> list[ImageRecord]:
    missing = [r.name for r in records if r.pose is None]
    if missing:
        raise ValueError(
            f"pairs from poses need a pose for every {side} image; {len(missing)} have none (first: {missing[0]})"
        )
    return sorted(records, key=lambda r: r.name)


def _pose(record: ImageRecord) -> Pose:
    if record.pose is None:
        raise ValueError(f"pairs from poses need a pose for image {record.name}")
    return record.pose


def _centres_and_axes(records: Sequence[ImageRecord]) -> tuple[np.ndarray, np.ndarray]:
    """Camera centres (N×3) and unit viewing directions (N×3, the camera z axis) in world frame."""
    centres = np.stack([_pose(r).center for r in records]) if records else np.zeros((0, 3))
    axes = np.stack([_pose(r).R[2] for r in records]) if records else np.zeros((0, 3))
    return centres, axes


def nearest_by_pose(
    queries: Sequence[ImageRecord],
    references: Sequence[ImageRecord],
    num_pairs: int,
    max_angle: float = 30.0,
    max_distance: float = 0.0,
) -> list[tuple[str, str]]:
    """For each query the ``num_pairs`` closest references whose viewing direction is within
    ``max_angle`` degrees (``<= 0``: any) and centre within ``max_distance`` metres (``0``: any).
    An image is never paired with itself."""
    queries = _posed(queries, "query")
    references = _posed(references, "reference")
    cq, aq = _centres_and_axes(queries)
    cr, ar = _centres_and_axes(references)
    ref_names = np.array([r.name for r in references])
    pairs: list[tuple[str, str]] = []
    for i, q in enumerate(queries):
        dist = np.linalg.norm(cr - cq[i], axis=1)
        valid = ref_names != q.name
        if max_angle > 0:
            cos = np.clip(ar @ aq[i], -1.0, 1.0)
            valid &= np.degrees(np.arccos(cos)) <= max_angle
        if max_distance > 0:
            valid &= dist <= max_distance
        idx = np.flatnonzero(valid)
        order = idx[np.lexsort((ref_names[idx], dist[idx]))][:num_pairs]
        pairs.extend((q.name, str(ref_names[j])) for j in order)
    return pairs


def cross_route_pairs(
    references: Sequence[ImageRecord],
    taken: Sequence[tuple[str, str]],
    per_image: int,
    max_angle: float,
    min_overlap: float = 0.3,
    near: float = 1.0,
    far: float = 40.0,
) -> list[tuple[str, str]]:
    """Pairs the nearest-camera rule never makes: each reference with up to ``per_image`` references
    that face more than ``max_angle`` degrees away (a crossing street, the other direction, another
    route) yet share at least ``min_overlap`` of its view frustum (:func:`frustum_overlap`'s measure,
    between ``near`` and ``far`` metres), most overlapping first, ties by name. Only cameras within
    ``2 * far`` of each other are compared (farther frustums cannot meet), so large maps stay cheap.
    Pairs already in ``taken`` (either order) and pairs found from both sides are listed once."""
    from scipy.spatial import cKDTree

    refs = _posed(references, "reference")
    names = [r.name for r in refs]
    centres, axes = _centres_and_axes(refs)
    cos_max = np.cos(np.radians(max_angle))
    near_by = cKDTree(centres).query_ball_point(centres, 2 * far) if refs else []
    samples: dict[int, np.ndarray] = {}
    overlaps: dict[tuple[int, int], float] = {}  # symmetric: each pair computed once, from either side

    def share(i: int, j: int) -> float:
        if i not in samples:
            samples[i] = frustum_samples(refs[i], near, far)
        return _seen_share(samples[i], refs[j])

    def overlap_of(i: int, j: int) -> float:
        key = (min(i, j), max(i, j))
        if key not in overlaps:
            overlaps[key] = 0.5 * (share(i, j) + share(j, i))
        return overlaps[key]

    seen = {frozenset(p) for p in taken}
    pairs: list[tuple[str, str]] = []
    for i in range(len(refs)):
        cand = [j for j in near_by[i] if j != i and float(axes[i] @ axes[j]) < cos_max]
        overlap = {j: overlap_of(i, j) for j in cand}
        order = sorted((j for j in cand if overlap[j] >= min_overlap), key=lambda j: (-overlap[j], names[j]))
        added = 0
        for j in order:
            if added == per_image:
                break
            key = frozenset((names[i], names[j]))
            if key in seen:
                continue
            seen.add(key)
            pairs.append((names[i], names[j]))
            added += 1
    return pairs


def pairs_from_poses(
    references: Sequence[ImageRecord],
    output: str | Path,
    num_pairs: int = 20,
    max_angle: float = 30.0,
    max_distance: float = 0.0,
    cross_route: int = 0,
    overlap: tuple[float, float, float] = (0.3, 1.0, 40.0),
) -> Path:
    """Reference pairs: each reference with its ``num_pairs`` nearest references (angle-limited),
    plus ``cross_route`` partners per image facing more than ``max_angle`` away
    (:func:`cross_route_pairs` with ``overlap`` = min_overlap, near, far)."""
    pairs = nearest_by_pose(references, references, num_pairs, max_angle, max_distance)
    extra = cross_route_pairs(references, pairs, cross_route, max_angle, *overlap) if cross_route else []
    logger.info(
        "%d reference pairs from poses (%d images, k=%d, <=%.0f deg)%s",
        len(pairs),
        len(references),
        num_pairs,
        max_angle,
        f" + {len(extra)} cross-route (up to {cross_route} per image)" if cross_route else "",
    )
    return write_pairs(output, pairs + extra)


def query_pairs_from_poses(
    queries: Sequence[ImageRecord],
    references: Sequence[ImageRecord],
    output: str | Path,
    num_pairs: int = 10,
    max_angle: float = 30.0,
    max_distance: float = 0.0,
) -> Path:
    """Oracle query pairs from ground-truth query poses (for tests and for debugging retrieval)."""
    pairs = nearest_by_pose(queries, references, num_pairs, max_angle, max_distance)
    logger.info("%d oracle query pairs from GT poses (%d queries)", len(pairs), len(queries))
    return write_pairs(output, pairs)


def frustum_samples(record: ImageRecord, near: float, far: float, grid: tuple[int, int] = (8, 6), depths: int = 6):
    """World points filling the view frustum of ``record`` between ``near`` and ``far`` metres: a
    pixel grid back-projected at geometrically spaced depths (G×3)."""
    cam, pose = record.camera, _pose(record)
    K_inv = np.linalg.inv(cam.K())
    u = (np.arange(grid[0]) + 0.5) * cam.width / grid[0] - 0.5
    v = (np.arange(grid[1]) + 0.5) * cam.height / grid[1] - 0.5
    uu, vv = np.meshgrid(u, v)
    rays = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], 1) @ K_inv.T  # z = 1
    zs = np.geomspace(near, far, depths)
    Xc = (rays[None] * zs[:, None, None]).reshape(-1, 3)
    return (Xc - pose.t) @ pose.R  # camera → world: R^T (Xc - t)


def _seen_share(samples: np.ndarray, record: ImageRecord) -> float:
    """Share of the world points ``samples`` that ``record``'s camera sees (in its image, in front of it)."""
    cam, K = record.camera, record.camera.K()
    Xc = _pose(record).transform(samples)
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (Xc @ K.T)[:, :2] / z[:, None]
    inside = (z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= cam.width - 0.5)
    inside &= (uv[:, 1] >= -0.5) & (uv[:, 1] <= cam.height - 0.5)
    return float(inside.mean())


def frustum_overlap(records: Sequence[ImageRecord], near: float = 1.0, far: float = 40.0) -> np.ndarray:
    """N×N symmetric overlap of view frustums: for (i, j) the mean of the share of i's frustum
    samples that j sees (in its image, in front of it) and the share of j's that i sees."""
    n = len(records)
    samples = [frustum_samples(r, near, far) for r in records]
    seen = np.zeros((n, n))
    for j, rec in enumerate(records):
        for i in range(n):
            if i != j:
                seen[i, j] = _seen_share(samples[i], rec)
    return 0.5 * (seen + seen.T)


def pairs_from_frustums(
    references: Sequence[ImageRecord],
    output: str | Path,
    num_pairs: int = 20,
    min_overlap: float = 0.3,
    near: float = 1.0,
    far: float = 40.0,
) -> Path:
    """Reference pairs by view-frustum overlap (known poses and intrinsics): each image with up to
    ``num_pairs`` partners whose overlap is at least ``min_overlap``, most overlapping first; a
    pair found from both sides is listed once."""
    refs = _posed(references, "reference")
    overlap = frustum_overlap(refs, near, far)
    names = [r.name for r in refs]
    pairs: list[tuple[str, str]] = []
    seen: set[frozenset[str]] = set()
    for i in range(len(refs)):
        cand = [j for j in range(len(refs)) if j != i and overlap[i, j] >= min_overlap]
        cand.sort(key=lambda j: (-overlap[i, j], names[j]))
        for j in cand[:num_pairs]:
            key = frozenset((names[i], names[j]))
            if key not in seen:
                seen.add(key)
                pairs.append((names[i], names[j]))
    logger.info(
        "%d reference pairs from frustum overlap (%d images, k=%d, overlap >= %.2f, depths %.1f-%.1f m)",
        len(pairs),
        len(refs),
        num_pairs,
        min_overlap,
        near,
        far,
    )
    return write_pairs(output, pairs)


def pairs_exhaustive(names: Sequence[str], output: str | Path, names_ref: Sequence[str] | None = None) -> Path:
    """All pairs among ``names`` (each unordered pair once), or all of ``names`` × ``names_ref``."""
    names = sorted(names)
    if names_ref is None:
        pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]
    else:
        pairs = [(a, b) for a in names for b in sorted(names_ref) if a != b]
    logger.info("%d exhaustive pairs", len(pairs))
    return write_pairs(output, pairs)


def covisibility_counts(model: str | Path) -> tuple[list[str], np.ndarray]:
    """(image names, N×N counts of 3D points seen by both images) of a COLMAP model."""
    import pycolmap

    model = Path(model)
    if not model.exists():
        raise FileNotFoundError(f"COLMAP model not found: {model}")
    rec = pycolmap.Reconstruction(str(model))
    ids = sorted(rec.images, key=lambda i: rec.images[i].name)
    index = {image_id: k for k, image_id in enumerate(ids)}
    counts = np.zeros((len(ids), len(ids)), np.int64)
    for point in rec.points3D.values():
        seen = sorted({index[el.image_id] for el in point.track.elements if el.image_id in index})
        for a_pos, a in enumerate(seen):
            for b in seen[a_pos + 1 :]:
                counts[a, b] += 1
                counts[b, a] += 1
    return [rec.images[i].name for i in ids], counts


def pairs_from_covisibility(model: str | Path, output: str | Path, num_pairs: int = 20) -> Path:
    """Reference pairs from an existing model: each image with its most covisible images."""
    names, counts = covisibility_counts(model)
    name_arr = np.array(names)
    pairs: list[tuple[str, str]] = []
    for i, name in enumerate(names):
        idx = np.flatnonzero(counts[i] > 0)
        order = idx[np.lexsort((name_arr[idx], -counts[i, idx]))][:num_pairs]
        pairs.extend((name, str(name_arr[j])) for j in order)
    logger.info("%d covisibility pairs from %s (%d images)", len(pairs), model, len(names))
    return write_pairs(output, pairs)


def make_pairs(references: Sequence[ImageRecord], conf: PairsConfig, output: str | Path) -> Path:
    """Reference pairs by ``conf.method``."""
    if conf.method == "poses":
        overlap = (conf.min_overlap, conf.near, conf.far)
        return pairs_from_poses(
            references, output, conf.num_pairs, conf.max_angle, conf.max_distance, conf.cross_route, overlap
        )
    if conf.method == "frustum":
        return pairs_from_frustums(references, output, conf.num_pairs, conf.min_overlap, conf.near, conf.far)
    if conf.method == "covisibility":
        if not conf.model:
            raise ValueError("pairs.method=covisibility needs pairs.model (a COLMAP model folder)")
        return pairs_from_covisibility(conf.model, output, conf.num_pairs)
    return pairs_exhaustive([r.name for r in references], output)
