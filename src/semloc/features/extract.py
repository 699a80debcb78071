"""Pipeline step: extract local features for a list of images into an HDF5 features file."""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import h5py
import numpy as np

from semloc.config import to_dict
from semloc.errors import SemlocError
from semloc.executor import Executor, ExecutorConfig, Task, WorkUnit, as_executor, chunk_size, make_units
from semloc.features.base import Extractor, ExtractorConfig, Features, build_extractor
from semloc.io.h5 import H5Store, StoreError, read_attrs, read_staged_attrs
from semloc.io.images import ImageReadError, decode_image, list_images, read_image

logger = logging.getLogger(__name__)


class ExtractionFailed(SemlocError, RuntimeError):
    """Some images could not be processed; ``failures`` maps image name to the reason."""

    def __init__(self, failures: dict[str, str]):
        self.failures = failures
        lines = "\n".join(f"  {k}: {v}" for k, v in sorted(failures.items()))
        super().__init__(f"{len(failures)} image(s) failed:\n{lines}")


def features_to_arrays(feats: Features, as_half: bool) -> dict[str, np.ndarray]:
    desc = feats.descriptors.T  # hloc layout: D×N
    return {
        "keypoints": feats.keypoints.astype(np.float32),
        "descriptors": desc.astype(np.float16 if as_half else np.float32),
        "scores": feats.scores.astype(np.float32),
        "image_size": np.array(feats.image_size, np.int32),
    }


#: images per work unit when the executor config does not say
EXTRACT_CHUNK = 8


def extract_arrays(extractor: Extractor, image: np.ndarray) -> dict[str, np.ndarray]:
    """The stored arrays of one image: a pure function of the extractor's config and the image."""
    return features_to_arrays(extractor(image), extractor.conf.as_half)


class ExtractWorker:
    """Runs on a worker: a chunk of ``(name, image file bytes | decoded image | read error)`` in,
    ``(name, arrays | None, error reason, seconds)`` per image out (an unreadable image is a
    per-image failure, not a failure of the chunk)."""

    def __init__(self, extractor: Extractor):
        self.extractor = extractor

    def __call__(self, payload: list[tuple[str, bytes | np.ndarray | str]]) -> list[tuple]:
        out = []
        for name, data in payload:
            if isinstance(data, str):  # the driver could not read the file
                out.append((name, None, data, 0.0))
                continue
            if isinstance(data, bytes):
                try:
                    data = decode_image(data, name, grayscale=False)
                except ImageReadError as err:
                    out.append((name, None, err.reason, 0.0))
                    continue
            t0 = time.perf_counter()
            arrays = extract_arrays(self.extractor, data)
            out.append((name, arrays, "", time.perf_counter() - t0))
        return out


def make_extract_worker(conf: ExtractorConfig) -> ExtractWorker:
    """Worker setup: the extractor is built (its model loaded) once per worker, from the config."""
    return ExtractWorker(build_extractor(conf))


def _image_loader(images: Path, image_transform: Callable | None) -> Callable[[WorkUnit], list]:
    """Driver side of extraction: the file bytes of each image of a unit (decoded and transformed
    here when there is an ``image_transform``, e.g. masking, which reads driver-side files)."""

    def load(unit: WorkUnit) -> list[tuple[str, bytes | np.ndarray | str]]:
        out: list[tuple[str, bytes | np.ndarray | str]] = []
        for name in unit.names:
            try:
                if image_transform is None:
                    path = images / name
                    if not path.exists():
                        raise ImageReadError(path, "file does not exist")
                    out.append((name, path.read_bytes()))
                else:
                    out.append((name, image_transform(name, read_image(images / name, grayscale=False))))
            except ImageReadError as err:
                out.append((name, err.reason))
            except OSError as err:
                out.append((name, f"{type(err).__name__}: {err}"))
        return out

    return load


def read_features(path: str | Path, name: str) -> Features:
    """Load one image's features from a features file (descriptors returned N×D float32)."""
    with h5py.File(path, "r") as fh:
        if name not in fh:
            raise KeyError(f"image {name!r} not found in features file {path}")
        grp = fh[name]
        kpts = grp["keypoints"][()]
        desc = grp["descriptors"][()].astype(np.float32).T
        scores = grp["scores"][()] if "scores" in grp else np.ones(len(kpts), np.float32)
        size = tuple(int(v) for v in grp["image_size"][()])
    return Features(kpts, scores, desc, size)  # type: ignore[arg-type]


def _made_with_other_conf(stored: object, info: dict) -> bool:
    """Whether a stored extractor description (``semloc_features`` attribute) has another conf."""
    if not isinstance(stored, dict):
        return False
    # the device only changes where the model runs, not what it computes
    ignored = ("device",)
    a = {k: v for k, v in (stored.get("conf") or {}).items() if k not in ignored}
    b = {k: v for k, v in json.loads(json.dumps(to_dict(info["conf"]), default=str)).items() if k not in ignored}
    return a != b


def features_info(path: str | Path) -> dict:
    """The extractor description stored in a features file's root attributes."""
    attrs = read_attrs(path)
    return attrs.get("semloc_features", {}) if isinstance(attrs.get("semloc_features"), dict) else {}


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
    names = sorted(names) if names is not None else list_images(images)
    extractor = extractor or build_extractor(conf)
    info = extractor.info()
    staged_differ = _made_with_other_conf((read_staged_attrs(output) or {}).get("semloc_features"), info)
    if not overwrite:
        stored = read_attrs(output).get("semloc_features") if output.exists() else None
        if _made_with_other_conf(stored, info):
            raise StoreError(
                f"{output} holds features made with another config ({stored.get('extractor')} "
                f"{stored.get('variant')}); use another output or --overwrite"
            )
        if staged_differ:
            raise StoreError(
                f"{output}: an interrupted run with another config left staged features; "
                "rerun it with the same config, or use --overwrite"
            )
    failures: dict[str, str] = {}
    timings: list[float] = []
    with H5Store(output, overwrite=overwrite, attrs={"semloc_features": info}, commit_every=commit_every) as store:
        if staged_differ:
            logger.warning("%s: discarding features staged by an interrupted run with another config", output.name)
            store.discard_staged()
        todo = [n for n in names if n not in store]
        if len(todo) < len(names):
            logger.info("%s: %d of %d images already done", output.name, len(names) - len(todo), len(names))
        executor_, owned = as_executor(executor, output.parent / "ray")
        task = Task(
            "extract",
            setup=make_extract_worker,
            setup_args=(conf,),
            load=_image_loader(images, image_transform),
            local_worker=ExtractWorker(extractor),
        )
        units = make_units(todo, chunk_size(executor_.conf, EXTRACT_CHUNK))
        try:
            for _, results in executor_.map_units(task, units, desc=f"extract {conf.model}", unit="img"):
                for name, arrays, reason, seconds in results:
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
        raise ExtractionFailed(failures)
    return output
