"""Pipeline step: query → reference pairs from global descriptors (VLAD, NetVLAD or a learned checkpoint).

``retrieve(features, ref_names, query_names, conf, output_dir)`` caches everything in ``output_dir``
so a rerun skips finished work:

* ``vocabulary-<key>.npz``: the k-means vocabulary (+ the NetVLAD alpha, the seed, the sample size);
* ``global-<method>-<key>.h5``: one ``global_descriptor`` per image (hloc layout, :class:`H5Store`, resumable);
* ``pca-<key>.npz`` and ``global-<method>-<key>-pca<d>-<key>.h5`` when PCA whitening is on;
* ``pairs-query-<method><num_loc>.txt`` (+ ``.json`` with the config, seed and cache files).

Keys hash the config fields, the features file's extractor description and the reference names, so a
changed setting never reuses a stale cache. Results are deterministic for a given seed.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from semloc.config import config_hash, to_dict
from semloc.errors import SemlocError
from semloc.io.atomic import atomic_path, atomic_write_text
from semloc.io.h5 import EntryReader, H5Store, read_attrs
from semloc.io.pairs import write_pairs
from semloc.retrieval.config import RetrievalConfig
from semloc.retrieval.index import INDEX_FIELDS, kmeans_backend, pairs_from_index, reference_index, vocabulary_centroids
from semloc.retrieval.vlad import (
    PCAWhitening,
    normalize_local,
    normalize_vlad,
    soft_assignment_alpha,
    vlad_residuals,
)
from semloc.runtime.executor import Executor, ExecutorConfig, Task, WorkUnit, as_executor, chunk_size, make_units

logger = logging.getLogger(__name__)

GLOBAL_KEY = "global_descriptor"

Describer = Callable[[str], np.ndarray]


class RetrievalError(SemlocError, RuntimeError):
    """Retrieval cannot run on the given inputs; the message says which file or name."""


# -- reading local descriptors -------------------------------------------------------------------


class LocalDescriptors:
    """Read one image's local descriptors (N×D float32, normalised) from an hloc-layout features file."""

    def __init__(self, path: Path, conf: RetrievalConfig):
        self.path, self.conf = path, conf
        self._entries = EntryReader(path, "features file")

    def __enter__(self) -> LocalDescriptors:
        self._entries.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self._entries.close()

    def __call__(self, name: str) -> np.ndarray:
        if not self._entries.has(name, "descriptors"):
            raise RetrievalError(f"image {name!r} has no descriptors in features file {self.path}")
        desc = self._entries.array(name, "descriptors").astype(np.float32).T  # stored D×N (hloc layout)
        cap = self.conf.max_descriptors_per_image
        scores = None
        if cap > 0 and desc.shape[0] > cap and self._entries.has(name, "scores"):
            scores = self._entries.array(name, "scores")
        return select_local(desc, scores, self.conf)


def select_local(desc: np.ndarray, scores: np.ndarray | None, conf: RetrievalConfig) -> np.ndarray:
    """The local descriptors (N×D float32) that enter an image's global descriptor: at most
    ``max_descriptors_per_image`` of them (best scores; none given = the first ones), normalised."""
    cap = conf.max_descriptors_per_image
    if cap > 0 and desc.shape[0] > cap:
        if scores is None:
            scores = np.zeros(desc.shape[0], np.float32)
        keep = np.sort(np.argsort(-scores, kind="stable")[:cap])
        desc = desc[keep]
    return normalize_local(desc, conf.local_norm)


def _features_fingerprint(path: Path) -> dict:
    """The features a vocabulary or descriptors are made from: the file's name and the extractor's key
    (the store producer: the one identity rule, :func:`semloc.features.base.extractor_key`)."""
    from semloc.io.features import features_info, features_producer

    info = features_info(path)
    return {"file": path.name, "extractor": features_producer(info) if info else None}


def _names_digest(names: Iterable[str]) -> str:
    return hashlib.sha1("\n".join(sorted(names)).encode()).hexdigest()[:12]


def _key(*parts) -> str:
    return hashlib.sha1(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:12]


# -- vocabulary ------------------------------------------------------------------------------------


def sample_descriptors(read: LocalDescriptors, names: list[str], total: int, seed: int) -> np.ndarray:
    """Up to ``total`` local descriptors drawn evenly (seeded) from the images ``names`` (order-independent)."""
    names = sorted(names)
    quota = max(1, -(-total // max(len(names), 1)))
    rng = np.random.default_rng(seed)
    chunks = []
    for name in tqdm(names, desc="vocabulary sample", unit="img", disable=None):
        desc = read(name)
        if len(desc) > quota:
            desc = desc[np.sort(rng.choice(len(desc), quota, replace=False))]
        chunks.append(desc)
    sample = np.concatenate(chunks) if chunks else np.zeros((0, 0), np.float32)
    if len(sample) > total:
        sample = sample[np.sort(rng.choice(len(sample), total, replace=False))]
    return sample


def build_vocabulary(
    features: Path, ref_names: list[str], conf: RetrievalConfig, output_dir: Path
) -> tuple[np.ndarray, float, Path]:
    """(centroids K×D, NetVLAD alpha, cache path): k-means on reference descriptors, cached in ``output_dir``."""
    key = _key(
        "vocabulary",
        _features_fingerprint(features),
        _names_digest(ref_names),
        conf.num_clusters,
        conf.kmeans_iterations,
        conf.max_kmeans_descriptors,
        conf.max_descriptors_per_image,
        conf.local_norm,
        conf.seed,
        *(["faiss"] if kmeans_backend(conf) == "faiss" else []),
    )
    path = output_dir / f"vocabulary-k{conf.num_clusters}-{key}.npz"
    if path.exists():
        with np.load(path) as data:
            logger.info("reusing vocabulary %s", path.name)
            return data["centroids"], float(data["alpha"]), path
    with LocalDescriptors(features, conf) as read:
        sample = sample_descriptors(read, ref_names, conf.max_kmeans_descriptors, conf.seed)
    if len(sample) < conf.num_clusters:
        raise RetrievalError(
            f"only {len(sample)} reference descriptors in {features} for num_clusters={conf.num_clusters}; "
            "lower retrieval.num_clusters"
        )
    logger.info("k-means: %d clusters on %d descriptors (seed %d)", conf.num_clusters, len(sample), conf.seed)
    centroids = vocabulary_centroids(sample, conf)
    alpha = soft_assignment_alpha(sample, centroids)
    with atomic_path(path, suffix=".npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez(
                fh,
                centroids=centroids,
                alpha=np.float64(alpha),
                seed=np.int64(conf.seed),
                num_descriptors=np.int64(len(sample)),
                num_images=np.int64(len(ref_names)),
            )
    return centroids, alpha, path


# -- describers ------------------------------------------------------------------------------------


def _vlad_describer(read: LocalDescriptors, centroids: np.ndarray, conf: RetrievalConfig) -> Describer:
    def describe(name: str) -> np.ndarray:
        return normalize_vlad(vlad_residuals(read(name), centroids), conf.intra_norm, conf.power_norm)

    return describe


def _netvlad_describer(read: LocalDescriptors, centroids: np.ndarray, alpha: float, conf: RetrievalConfig) -> Describer:
    import torch

    from semloc.retrieval.netvlad import NetVLAD

    layer = NetVLAD.from_vocabulary(centroids, alpha).to(conf.device).eval()

    @torch.no_grad()
    def describe(name: str) -> np.ndarray:
        x = torch.from_numpy(read(name)).to(conf.device)
        v = layer.aggregate(x[None]).cpu().numpy()[0]
        return normalize_vlad(v, conf.intra_norm, conf.power_norm)

    return describe


@contextlib.contextmanager
def single_torch_thread(enabled: bool):
    """Run small per-image torch ops on one thread: on a busy CPU, thread hand-offs cost more than the op
    (NetVLAD on 2048 descriptors: 5 ms on one thread vs 56 ms on two, measured on a loaded 2-core VM)."""
    if not enabled:
        yield
        return
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _checkpoint_describer(read: LocalDescriptors, conf: RetrievalConfig, images: Path | None) -> Describer:
    from semloc.retrieval.checkpoint import load_global_model

    model = load_global_model(conf.checkpoint, conf.checkpoint_input, conf.device)
    if model.input == "descriptors":
        return lambda name: model(read(name))
    if images is None:
        raise RetrievalError(f"checkpoint {conf.checkpoint} takes images: pass images=<image folder> to retrieve()")

    def describe(name: str) -> np.ndarray:
        import cv2

        from semloc.io.images import read_image

        img = read_image(images / name, grayscale=False)
        h, w = img.shape[:2]
        scale = conf.image_resize / max(h, w) if conf.image_resize > 0 else 1.0
        if scale != 1.0:
            img = cv2.resize(img, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
        return model(img)

    return describe


def _checkpoint_fingerprint(path: str) -> dict:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"global descriptor checkpoint not found: {p}")
    return {"path": str(p.resolve()), "size": p.stat().st_size, "mtime": int(p.stat().st_mtime)}


# -- work units (executor) -------------------------------------------------------------------------

#: images per work unit of global description when the executor config does not say
DESCRIBE_CHUNK = 16


class AggregateWorker:
    """Runs on a worker: local descriptors of a chunk of images in, their global descriptors out."""

    def __init__(self, describe: Callable[[np.ndarray], np.ndarray]):
        self.describe = describe

    def __call__(self, payload: list[np.ndarray]) -> list[np.ndarray]:
        return [self.describe(desc).astype(np.float32) for desc in payload]


def make_aggregate_worker(method: str, centroids: np.ndarray, alpha: float, conf: RetrievalConfig) -> AggregateWorker:
    """Worker setup: the VLAD / NetVLAD aggregation built once per worker from the vocabulary."""
    identity: Callable = lambda desc: desc  # the driver ships the local descriptors themselves
    if method == "vlad":
        return AggregateWorker(_vlad_describer(identity, centroids, conf))  # type: ignore[arg-type]
    return AggregateWorker(_netvlad_describer(identity, centroids, alpha, conf))  # type: ignore[arg-type]


def aggregate_with_executor(
    names: list[str],
    read: LocalDescriptors,
    task_args: tuple,
    output: Path,
    attrs: dict,
    executor: Executor,
    desc: str,
) -> Path:
    """:func:`compute_global_descriptors` for VLAD / NetVLAD in work units of images: the driver
    reads each image's local descriptors and ships them; workers aggregate; the driver stores."""

    def load(unit: WorkUnit) -> list[np.ndarray]:
        return [read(name) for name in unit.names]

    with H5Store(output, attrs=attrs) as store:
        todo = [n for n in names if n not in store]
        if len(todo) < len(names):
            logger.info("%s: %d of %d images already done", output.name, len(names) - len(todo), len(names))
        task = Task("global descriptors", setup=make_aggregate_worker, setup_args=task_args, load=load)
        units = make_units(todo, chunk_size(executor.conf, DESCRIBE_CHUNK))
        for unit, results in executor.map_units(task, units, desc=desc, unit="img"):
            for name, vec in zip(unit.names, results):
                store.put(name, {GLOBAL_KEY: vec})
    return output


# -- storage -------------------------------------------------------------------------------------


def compute_global_descriptors(
    names: list[str], describe: Describer, output: Path, attrs: dict, desc: str = "global descriptors"
) -> Path:
    """Store ``describe(name)`` for every name not yet in ``output`` (resumable H5Store)."""
    with H5Store(output, attrs=attrs) as store:
        todo = [n for n in names if n not in store]
        if len(todo) < len(names):
            logger.info("%s: %d of %d images already done", output.name, len(names) - len(todo), len(names))
        for name in tqdm(todo, desc=desc, unit="img", disable=None):
            store.put(name, {GLOBAL_KEY: describe(name).astype(np.float32)})
    return output


def read_global_descriptors(path: Path, names: list[str]) -> np.ndarray:
    """len(names)×G float32 matrix of stored global descriptors."""
    with EntryReader(path, "global descriptors file") as entries:
        rows = []
        for name in names:
            if not entries.has(name, GLOBAL_KEY):
                raise RetrievalError(f"image {name!r} has no {GLOBAL_KEY} in {path}")
            rows.append(entries.array(name, GLOBAL_KEY).astype(np.float32).reshape(-1))
    return np.stack(rows) if rows else np.zeros((0, 0), np.float32)


def top_k(
    queries: np.ndarray, refs: np.ndarray, k: int, query_names: list[str], ref_names: list[str], chunk: int = 1024
) -> list[tuple[str, str]]:
    """Pairs (query, reference) of the ``k`` most similar references (cosine), best first, ties by reference order.

    A query never retrieves an image of the same name.
    """
    ref_index = {n: i for i, n in enumerate(ref_names)}
    pairs: list[tuple[str, str]] = []
    for start in range(0, len(queries), chunk):
        sim = queries[start : start + chunk] @ refs.T
        for row, qname in enumerate(query_names[start : start + chunk]):
            if qname in ref_index:
                sim[row, ref_index[qname]] = -np.inf
        order = np.argsort(-sim, axis=1, kind="stable")[:, :k]
        for row, qname in enumerate(query_names[start : start + chunk]):
            pairs.extend((qname, ref_names[j]) for j in order[row] if np.isfinite(sim[row, j]))
    return pairs


def _check_names(ref_names: list[str], query_names: list[str]) -> None:
    if not ref_names:
        raise RetrievalError("retrieval needs at least one reference image")
    for what, names in (("reference", ref_names), ("query", query_names)):
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})[:5]
            raise RetrievalError(f"duplicate {what} image names: {dup}")


# -- the step --------------------------------------------------------------------------------------


def _descriptor_identity(
    features: Path, ref_names: list[str], conf: RetrievalConfig, output_dir: Path
) -> tuple[np.ndarray | None, float, dict, str]:
    """``(centroids, alpha, record, key)`` of the global descriptors ``conf`` makes from ``features``:
    for VLAD / NetVLAD the (cached) vocabulary and its key, for a checkpoint its stamp (no vocabulary)."""
    if conf.method in ("vlad", "netvlad"):
        centroids, alpha, vocab_path = build_vocabulary(features, ref_names, conf, output_dir)
        if conf.netvlad_alpha > 0:
            alpha = conf.netvlad_alpha
        extra: dict[str, Any] = {"vocabulary": vocab_path.name, "alpha": alpha if conf.method == "netvlad" else None}
        return (
            centroids,
            alpha,
            extra,
            _key(vocab_path.name, conf.method, conf.intra_norm, conf.power_norm, extra["alpha"]),
        )
    extra = {"checkpoint": _checkpoint_fingerprint(conf.checkpoint)}
    key = _key(
        _features_fingerprint(features),
        extra,
        conf.checkpoint_input,
        conf.image_resize,
        conf.local_norm,
        conf.max_descriptors_per_image,
    )
    return None, 0.0, extra, key


def retrieve(
    features: Path,
    ref_names: list[str],
    query_names: list[str],
    conf: RetrievalConfig,
    output_dir: Path,
    images: Path | None = None,
    executor: Executor | ExecutorConfig | None = None,
) -> Path:
    """Retrieve the ``conf.num_loc`` most similar references of every query; returns the pairs file.

    ``features`` is an hloc-layout local features file holding every reference and query image.
    ``images`` (the image folder) is only needed by image-input checkpoints. ``executor`` (default:
    this process) computes VLAD / NetVLAD descriptors in chunks of images (queries and references);
    the vocabulary, checkpoint descriptors, PCA and the top-k search run here.
    """
    features, output_dir = Path(features), Path(output_dir)
    ref_names, query_names = list(ref_names), list(query_names)
    if not features.exists():
        raise FileNotFoundError(f"features file not found: {features}")
    _check_names(ref_names, query_names)
    output_dir.mkdir(parents=True, exist_ok=True)
    centroids, alpha, extra, desc_key = _descriptor_identity(features, ref_names, conf, output_dir)
    # what the descriptors depend on (not num_loc / device, so changing those reuses the file untouched)
    desc_conf = {k: v for k, v in to_dict(conf).items() if k not in ("num_loc", "device", *INDEX_FIELDS)}
    attrs = {"semloc_retrieval": {"conf": desc_conf, "seed": conf.seed, **extra}}
    global_path = output_dir / f"global-{conf.method}-{desc_key}.h5"
    all_names = list(dict.fromkeys(ref_names + query_names))
    with LocalDescriptors(features, conf) as read:
        if conf.method in ("vlad", "netvlad"):
            executor_, owned = as_executor(executor, output_dir / "ray")
            try:
                with single_torch_thread(conf.method == "netvlad" and conf.device == "cpu"):
                    aggregate_with_executor(
                        all_names,
                        read,
                        (conf.method, centroids, alpha, conf),
                        global_path,
                        attrs,
                        executor_,
                        desc=f"global {conf.method}",
                    )
            finally:
                if owned:
                    executor_.close()
        else:
            describe = _checkpoint_describer(read, conf, images)
            compute_global_descriptors(all_names, describe, global_path, attrs, desc=f"global {conf.method}")
    if conf.pca_dim > 0:
        global_path = _apply_pca(global_path, ref_names, all_names, conf, output_dir, attrs)
    refs = read_global_descriptors(global_path, ref_names)
    queries = read_global_descriptors(global_path, query_names) if query_names else np.zeros((0, refs.shape[1]))
    index, index_path = reference_index(refs, global_path, ref_names, conf, output_dir)
    pairs = pairs_from_index(index, queries.astype(np.float32), conf.num_loc, query_names, ref_names)
    out = output_dir / f"pairs-query-{conf.method}{conf.num_loc}.txt"
    write_pairs(out, pairs)
    meta = {
        "pairs": out.name,
        "global_descriptors": global_path.name,
        "index": index_path.name,
        "num_references": len(ref_names),
        "num_queries": len(query_names),
        "descriptor_dim": int(refs.shape[1]),
        "config_hash": config_hash(conf),
        **attrs["semloc_retrieval"],
        "conf": to_dict(conf),
    }
    atomic_write_text(out.with_suffix(".json"), json.dumps(meta, indent=2, default=str) + "\n")
    logger.info(
        "retrieval: %d queries × top-%d of %d references → %s", len(query_names), conf.num_loc, len(ref_names), out
    )
    return out


def _apply_pca(
    raw_path: Path, ref_names: list[str], all_names: list[str], conf: RetrievalConfig, output_dir: Path, attrs: dict
) -> Path:
    """Fit (or reuse) PCA whitening on the references and store the projected descriptors."""
    key = _key(raw_path.name, _names_digest(ref_names), conf.pca_dim, conf.whiten)
    pca_path = output_dir / f"pca-{key}.npz"
    if pca_path.exists():
        with np.load(pca_path) as data:
            pca = PCAWhitening.from_arrays(data)
    else:
        pca = PCAWhitening.fit(read_global_descriptors(raw_path, ref_names), conf.pca_dim, conf.whiten)
        with atomic_path(pca_path, suffix=".npz") as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, **pca.to_arrays())
    out = raw_path.with_name(f"{raw_path.stem}-pca{len(pca.components)}-{key}.h5")
    with EntryReader(raw_path, "global descriptors file") as entries:

        def project(name: str) -> np.ndarray:
            return pca(entries.array(name, GLOBAL_KEY).astype(np.float32))

        compute_global_descriptors(all_names, project, out, {**attrs, "pca": pca_path.name}, desc="PCA whitening")
    return out


# -- one new image against stored descriptors (persistent maps) ----------------------------------


class QueryDescriber:
    """Global descriptors of new images made exactly like the references' of an earlier
    :func:`retrieve` run (``meta``: its ``pairs-query-*.json``, in ``retrieval_dir`` with the
    vocabulary / PCA files), from features in memory. The vocabulary and PCA are read once; nothing
    is written. Safe to call from several threads."""

    def __init__(self, conf: RetrievalConfig, meta: dict, retrieval_dir: Path):
        self.conf = conf
        retrieval_dir = Path(retrieval_dir)
        identity: Callable = lambda desc: desc  # the describers take the local descriptors themselves
        if conf.method in ("vlad", "netvlad"):
            vocab = retrieval_dir / str(meta["vocabulary"])
            if not vocab.exists():
                raise RetrievalError(f"vocabulary {vocab} not found")
            with np.load(vocab) as data:
                centroids, alpha = data["centroids"], float(data["alpha"])
            if conf.method == "vlad":
                self._describe = _vlad_describer(identity, centroids, conf)  # type: ignore[arg-type]
            else:
                alpha = float(meta.get("alpha") or alpha)
                self._describe = _netvlad_describer(identity, centroids, alpha, conf)  # type: ignore[arg-type]
        else:
            if conf.checkpoint_input != "descriptors":
                raise RetrievalError("image-input retrieval checkpoints are not supported for single new images")
            self._describe = _checkpoint_describer(identity, conf, None)  # type: ignore[arg-type]
        self.pca: PCAWhitening | None = None
        pca_name = read_attrs(retrieval_dir / str(meta["global_descriptors"])).get("pca")
        if pca_name:
            with np.load(retrieval_dir / str(pca_name)) as data:
                self.pca = PCAWhitening.from_arrays(data)

    def __call__(self, descriptors: np.ndarray, scores: np.ndarray | None = None) -> np.ndarray:
        """The global descriptor of one image from its (N, D) local descriptors (as stored)."""
        local = select_local(np.asarray(descriptors, np.float32), scores, self.conf)
        desc = np.asarray(self._describe(local), np.float32)  # type: ignore[arg-type]
        return desc if self.pca is None else self.pca(desc).astype(np.float32)
