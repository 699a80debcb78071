"""Pipeline step: extract local features for a list of images into an HDF5 features file."""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np
from tqdm import tqdm

from semloc.errors import SemlocError
from semloc.features.base import Extractor, ExtractorConfig, build_extractor
from semloc.io.features import features_info, features_producer, features_to_arrays, read_features
from semloc.io.h5 import H5Store
from semloc.io.images import ImageReadError, list_images, read_image
from semloc.io.names import check_names, join_inside

logger = logging.getLogger(__name__)

__all__ = ["ExtractionFailed", "extract", "features_info", "features_producer", "features_to_arrays", "read_features"]


class ExtractionFailed(SemlocError, RuntimeError):
    """Some images could not be processed; ``failures`` maps image name to the reason."""

    def __init__(self, failures: dict[str, str], total: int | None = None):
        self.failures = failures
        listed = "; ".join(f"{k} ({v})" for k, v in sorted(failures.items()))
        of = f" of {total}" if total is not None else ""
        super().__init__(f"{len(failures)}{of} image(s) failed, the others were extracted: {listed}")


def extract(
    images: str | Path,
    conf: ExtractorConfig,
    output: str | Path,
    names: Iterable[str] | None = None,
    overwrite: bool = False,
    strict: bool = False,
    extractor: Extractor | None = None,
    image_transform=None,
    commit_every: int = 500,
) -> Path:
    """Extract features of ``names`` (default: all images under ``images``) into ``output``.

    Images already in ``output`` are skipped unless ``overwrite``. Unreadable images are logged and
    skipped; at the end :class:`ExtractionFailed` lists them (with ``strict`` the first one raises).
    ``image_transform(name, image) -> image`` (e.g. semantic masking) is applied after loading.
    Finished images are staged one file each and merged into ``output`` every ``commit_every``
    images and at the end (see :class:`~semloc.io.h5.H5Store`). Returns ``output``.
    """
    images, output = Path(images), Path(output)
    names = sorted(check_names(names, f"image names for {images}")) if names is not None else list_images(images)
    extractor = extractor or build_extractor(conf)
    info = extractor.info()
    failures: dict[str, str] = {}
    timings: list[float] = []
    store = H5Store(
        output,
        overwrite=overwrite,
        attrs={"semloc_features": info},
        commit_every=commit_every,
        producer=features_producer(info),
    )
    with store:
        todo = [n for n in names if n not in store]
        if len(todo) < len(names):
            logger.info("%s: %d of %d images already done", output.name, len(names) - len(todo), len(names))
        for name in tqdm(todo, desc=f"extract {conf.model}", unit="img", disable=None):
            try:
                image = read_image(join_inside(images, name), grayscale=False, max_pixels=conf.max_pixels)
            except ImageReadError as err:
                if strict:
                    raise
                logger.error("%s", err)
                failures[name] = err.reason
                continue
            if image_transform is not None:
                image = image_transform(name, image)
            small = extractor.too_small(image.shape[1], image.shape[0])
            if small:
                logger.warning("%s: %s: stored with no keypoints", name, small)
            t0 = time.perf_counter()
            feats = extractor(image)
            timings.append(time.perf_counter() - t0)
            store.put(name, features_to_arrays(feats, conf.as_half))
    if timings:
        logger.info("extracted %d images, %.3f s/image", len(timings), float(np.mean(timings)))
    if failures:
        logger.warning(
            "%s: %d of %d images failed (listed above); the others are done", output.name, len(failures), len(todo)
        )
        raise ExtractionFailed(failures, len(todo))
    return output
