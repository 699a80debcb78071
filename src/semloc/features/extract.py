"""Pipeline step: extract local features for a list of images into an HDF5 features file."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from semloc.errors import SemlocError
from semloc.features.base import Extractor, ExtractorConfig, build_extractor
from semloc.io.features import features_info, features_producer, features_to_arrays, read_features
from semloc.io.h5 import H5Store
from semloc.io.images import DEFAULT_MAX_PIXELS, ImageReadError, decode_image, list_images, read_image
from semloc.io.names import check_names, join_inside
from semloc.runtime.executor import Executor, ExecutorConfig, Task, WorkUnit, as_executor, chunk_size, make_units

logger = logging.getLogger(__name__)

__all__ = ["ExtractionFailed", "extract", "features_info", "features_producer", "features_to_arrays", "read_features"]


class ExtractionFailed(SemlocError, RuntimeError):
    """Some images could not be processed; ``failures`` maps image name to the reason."""

    def __init__(self, failures: dict[str, str], total: int | None = None):
        self.failures = failures
        listed = "; ".join(f"{k} ({v})" for k, v in sorted(failures.items()))
        of = f" of {total}" if total is not None else ""
        super().__init__(f"{len(failures)}{of} image(s) failed, the others were extracted: {listed}")


#: images per work unit when the executor config does not say
EXTRACT_CHUNK = 8


def extract_arrays(extractor: Extractor, image: np.ndarray) -> dict[str, np.ndarray]:
    """The stored arrays of one image: a pure function of the extractor's config and the image."""
    return features_to_arrays(extractor(image), extractor.conf.as_half)


class ExtractWorker:
    """Runs on a worker: a chunk of ``(name, image file bytes | decoded image | read error)`` in,
    ``(name, arrays | None, error reason, seconds, note)`` per image out (an unreadable image is a
    per-image failure, not a failure of the chunk; ``note`` says why an image too small for the
    model got no keypoints)."""

    def __init__(self, extractor: Extractor):
        self.extractor = extractor

    def __call__(self, payload: list[tuple[str, bytes | np.ndarray | str]]) -> list[tuple[Any, ...]]:
        out: list[tuple[Any, ...]] = []
        conf = getattr(self.extractor, "conf", None)  # wrappers of an extractor may have none
        max_pixels = int(conf.max_pixels) if conf is not None else DEFAULT_MAX_PIXELS
        for name, data in payload:
            if isinstance(data, str):  # the driver could not read the file
                out.append((name, None, data, 0.0, ""))
                continue
            if isinstance(data, bytes):
                try:
                    data = decode_image(data, name, grayscale=False, max_pixels=max_pixels)
                except ImageReadError as err:
                    out.append((name, None, err.reason, 0.0, ""))
                    continue
            # wrappers that only forward __call__ / info() have no size rule of their own
            too_small = getattr(self.extractor, "too_small", None)
            note = (too_small(data.shape[1], data.shape[0]) if too_small is not None else None) or ""
            t0 = time.perf_counter()
            arrays = extract_arrays(self.extractor, data)
            out.append((name, arrays, "", time.perf_counter() - t0, note))
        return out


def make_extract_worker(conf: ExtractorConfig) -> ExtractWorker:
    """Worker setup: the extractor is built (its model loaded) once per worker, from the config."""
    return ExtractWorker(build_extractor(conf))


def _image_loader(images: Path, image_transform: Callable | None, max_pixels: int) -> Callable[[WorkUnit], list]:
    """Driver side of extraction: the file bytes of each image of a unit (decoded and transformed
    here when there is an ``image_transform``, e.g. masking, which reads driver-side files)."""

    def load(unit: WorkUnit) -> list[tuple[str, bytes | np.ndarray | str]]:
        out: list[tuple[str, bytes | np.ndarray | str]] = []
        for name in unit.names:
            try:
                path = join_inside(images, name)
                if image_transform is None:
                    if not path.exists():
                        raise ImageReadError(path, "file does not exist")
                    out.append((name, path.read_bytes()))
                else:
                    out.append((name, image_transform(name, read_image(path, grayscale=False, max_pixels=max_pixels))))
            except ImageReadError as err:
                out.append((name, err.reason))
            except OSError as err:
                out.append((name, f"{type(err).__name__}: {err}"))
        return out

    return load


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
    executor: Executor | ExecutorConfig | None = None,
) -> Path:
    """Extract features of ``names`` (default: all images under ``images``) into ``output``.

    Images already in ``output`` are skipped unless ``overwrite``. Unreadable images are logged and
    skipped; at the end :class:`ExtractionFailed` lists them (with ``strict`` the first one raises).
    ``image_transform(name, image) -> image`` (e.g. semantic masking) is applied after loading.
    Finished images are staged one file each and merged into ``output`` every ``commit_every``
    images and at the end (see :class:`~semloc.io.h5.H5Store`). ``executor`` (default: this
    process) runs chunks of images; the driver alone writes ``output``. Returns ``output``.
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
        executor_, owned = as_executor(executor, output.parent / "ray")
        task = Task(
            "extract",
            setup=make_extract_worker,
            setup_args=(conf,),
            load=_image_loader(images, image_transform, conf.max_pixels),
            local_worker=ExtractWorker(extractor),
        )
        units = make_units(todo, chunk_size(executor_.conf, EXTRACT_CHUNK))
        try:
            for _, results in executor_.map_units(task, units, desc=f"extract {conf.model}", unit="img"):
                for name, arrays, reason, seconds, note in results:
                    if note:
                        logger.warning("%s: %s: stored with no keypoints", name, note)
                    if arrays is None:
                        if strict:
                            raise ImageReadError(images / name, reason)
                        logger.error("%s", ImageReadError(images / name, reason))
                        failures[name] = reason
                        continue
                    timings.append(seconds)
                    store.put(name, arrays)
        finally:
            if owned:
                executor_.close()
    if timings:
        logger.info("extracted %d images, %.3f s/image", len(timings), float(np.mean(timings)))
    if failures:
        logger.warning(
            "%s: %d of %d images failed (listed above); the others are done", output.name, len(failures), len(todo)
        )
        raise ExtractionFailed(failures, len(todo))
    return output
