"""Structure-from-motion from scratch (pycolmap incremental mapping) for photos without poses.

Same output layout as :mod:`semloc.reconstruction.triangulation` (``database.db``, ``model/``,
``stats.json``); the model is in an arbitrary similarity frame (no known poses). The largest of
the models pycolmap returns is kept.
"""

from __future__ import annotations

import logging
import shutil
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from semloc.datasets.base import ImageRecord
from semloc.geometry import Camera
from semloc.io.colmap_logging import capture_colmap_log
from semloc.io.images import image_size
from semloc.io.pairs import read_pairs, write_pairs
from semloc.reconstruction.config import MappingConfig
from semloc.reconstruction.database import write_database
from semloc.reconstruction.stats import model_stats, read_stats, write_stats
from semloc.reconstruction.triangulation import (
    COLMAP_LOG,
    MODEL_DIR,
    STATS_FILE,
    _pipeline_options,
    claim_model_folder,
    fresh_dir,
    publish_model,
)

logger = logging.getLogger(__name__)


def guess_camera(path: str | Path, focal_factor: float = 1.2) -> Camera:
    """A SIMPLE_RADIAL camera for an image of unknown intrinsics: focal = factor × longest side
    (COLMAP's prior), principal point at the centre, no distortion."""
    w, h = image_size(path)
    return Camera("SIMPLE_RADIAL", w, h, np.array([focal_factor * max(w, h), w / 2.0, h / 2.0, 0.0]))


def reconstruct(
    records: Sequence[ImageRecord],
    image_dir: str | Path,
    features: str | Path,
    matches: str | Path,
    pairs: str | Path,
    conf: MappingConfig,
    output: str | Path,
    seed: int = 0,
    overwrite: bool = False,
) -> Path:
    """Incremental SfM over ``records`` (their poses are ignored); returns ``<output>/model``."""
    import pycolmap

    output = Path(output)
    model_dir = output / MODEL_DIR
    inputs = {"features": features, "matches": matches, "pairs": pairs}
    if claim_model_folder(output, "sfm", records, image_dir, inputs, conf, seed, overwrite):
        logger.info("model %s exists (%s), skipping", model_dir, read_stats(output / STATS_FILE))
        return model_dir
    t0 = time.perf_counter()
    output.mkdir(parents=True, exist_ok=True)
    names = {r.name for r in records}
    pair_list = [p for p in read_pairs(pairs) if p[0] in names and p[1] in names]
    db_path = output / "database.db"
    write_database(db_path, records, features, matches, pair_list)
    pairs_db = write_pairs(output / "pairs-db.txt", pair_list)
    verify = pycolmap.TwoViewGeometryOptions()
    verify.ransac.max_error = conf.geometric_max_error
    verify.min_num_inliers = conf.min_matches
    with capture_colmap_log(output / COLMAP_LOG):
        pycolmap.verify_matches(str(db_path), str(pairs_db), verify)
    pycolmap.set_random_seed(int(seed))
    opts = _pipeline_options(conf, seed)
    opts.ba_refine_focal_length = True
    opts.ba_refine_extra_params = True
    work = fresh_dir(output / ".sfm.tmp")
    with capture_colmap_log(output / COLMAP_LOG):
        models = pycolmap.incremental_mapping(str(db_path), str(image_dir), str(work), opts)
    if not models:
        raise RuntimeError(
            f"incremental mapping of {len(records)} images found no model: too few verified matches "
            f"(see {db_path}); try more pairs or keypoints"
        )
    best_id = max(models, key=lambda k: models[k].num_reg_images())
    rec = models[best_id]
    publish_model(rec, output)
    shutil.rmtree(work)
    stats = {
        **model_stats(rec),
        "method": "sfm",
        "num_models": len(models),
        "seed": int(seed),
        "time_s": round(time.perf_counter() - t0, 3),
    }
    write_stats(output / STATS_FILE, stats)
    logger.info(
        "SfM registered %d/%d images, %d points", stats["num_registered_images"], len(records), stats["num_points3D"]
    )
    return model_dir


def build_model(
    references: Sequence[ImageRecord],
    image_dir: str | Path,
    features: str | Path,
    matches: str | Path,
    pairs: str | Path,
    conf: MappingConfig,
    output: str | Path,
    seed: int = 0,
) -> Path:
    """The mapping stage: :func:`triangulate` or :func:`reconstruct` by ``conf.method``."""
    from semloc.reconstruction.triangulation import triangulate

    fn = triangulate if conf.method == "triangulation" else reconstruct
    return fn(references, image_dir, features, matches, pairs, conf, output, seed=seed)
