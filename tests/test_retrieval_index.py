"""The faiss retrieval index (semloc.retrieval.index): the exact index against today's numpy top-k, the
approximate indexes' recall, files, threads, the faiss k-means; and on the rendered tiny benchmark."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from semloc.errors import SemlocError
from semloc.io.pairs import read_pairs
from semloc.retrieval import RetrievalConfig, read_global_descriptors
from semloc.retrieval.index import (
    IndexParams,
    build_index,
    faiss_kmeans,
    faiss_module,
    kmeans_backend,
    load_index,
    pairs_from_index,
    reference_index,
    resolve_params,
)
from semloc.retrieval.retrieve import top_k


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def _random(n: int, d: int, seed: int) -> np.ndarray:
    return _unit(np.random.default_rng(seed).standard_normal((n, d)))


def _clustered(n: int, d: int, seed: int, places: int = 100) -> np.ndarray:
    """Descriptors of ``places`` places seen ``n / places`` times each (a Gaussian mixture on the sphere)."""
    rng = np.random.default_rng(seed)
    centres = rng.standard_normal((places, d))
    return _unit(centres[rng.integers(0, places, n)] + 0.7 * rng.standard_normal((n, d)))


def _reference_ranking(queries: np.ndarray, refs: np.ndarray, k: int, exclude: np.ndarray) -> np.ndarray:
    """The documented rule by brute force: float64 similarity, ties by reference order."""
    sim = queries.astype(np.float64) @ refs.astype(np.float64).T
    out = []
    for i, row in enumerate(sim):
        ids = np.arange(len(refs))
        keep = ids != exclude[i]
        order = np.lexsort((ids[keep], -row[keep]))[:k]
        out.append(ids[keep][order])
    return np.array(out)


def _names(pairs: list[tuple[str, str]]) -> list[int]:
    return [int(r.split("/")[1].split(".")[0]) for _, r in pairs]


@pytest.mark.parametrize(("n", "d", "nq", "k"), [(3000, 256, 300, 50), (2000, 1024, 100, 10), (150, 64, 40, 200)])
def test_exact_index_gives_numpy_top_k_pairs(n, d, nq, k):
    """The exact index ranks by the exact similarity; numpy's float32 top_k agrees except where two
    references' similarities to a query are closer than float32 rounding (then they may swap)."""
    refs, queries = _random(n, d, seed=n), _random(nq, d, seed=n + 1)
    ref_names = [f"db/{i:05d}.jpg" for i in range(n)]
    query_names = [f"q/{i:04d}.jpg" for i in range(nq)]
    index = build_index(refs, RetrievalConfig())
    assert index.params.kind == "exact" and index.ntotal == n
    ours = pairs_from_index(index, queries, k, query_names, ref_names)
    kk = min(k, n)
    assert _names(ours) == list(_reference_ranking(queries, refs, kk, np.full(nq, -1)).reshape(-1))
    numpy_pairs = top_k(queries, refs, k, query_names, ref_names)
    assert len(ours) == len(numpy_pairs) == nq * kk
    exact = queries.astype(np.float64) @ refs.astype(np.float64).T
    differ = [i for i, (a, b) in enumerate(zip(ours, numpy_pairs)) if a != b]
    assert len(differ) <= len(ours) // 1000
    for i in differ:
        q, a, b = i // kk, _names([ours[i]])[0], _names([numpy_pairs[i]])[0]
        assert abs(exact[q, a] - exact[q, b]) < 1e-7  # a float32 near-tie, not a different neighbour
    # references as their own queries (map building): an image never retrieves itself
    self_pairs = pairs_from_index(index, refs[:200], min(k, n - 1), ref_names[:200], ref_names)
    expected = _reference_ranking(refs[:200], refs, min(k, n - 1), np.arange(200))
    assert _names(self_pairs) == list(expected.reshape(-1))
    assert all(q != r for q, r in self_pairs)


def test_exact_index_ties_and_near_ties_follow_reference_order():
    rng = np.random.default_rng(3)
    base = _random(1, 128, seed=4)[0]
    # 300 references whose similarities to base differ by less than the float32 rounding bound of faiss's
    # scores (the candidate list must widen), 5 exact copies among them, then 2000 unrelated ones
    close = _unit(base + 3e-3 * rng.standard_normal((300, 128)))
    close[[12, 40, 41, 200, 299]] = close[5]
    refs = np.concatenate([_random(2000, 128, seed=5), close])
    queries = np.concatenate([base[None], close[5:6], _random(20, 128, seed=6)]).astype(np.float32)
    exclude = np.full(len(queries), -1)
    exclude[1] = 2040  # one of the copies is the query itself
    index = build_index(refs, RetrievalConfig(index="exact"))
    for k in (1, 10, 50, 310):
        scores, ids = index.search(queries, k, exclude)
        np.testing.assert_array_equal(ids, _reference_ranking(queries, refs, k, exclude))
        assert np.all(np.diff(scores, axis=1) <= 0)
    # the exact copies come in reference order right behind one another
    _, ids = index.search(queries[1:2], 6)
    assert list(ids[0][:6]) == [2005, 2012, 2040, 2041, 2200, 2299]


@pytest.mark.parametrize("kind", ["ivf", "hnsw"])
def test_approximate_index_recall_at_10(kind):
    """Recall@10 of the approximate indexes against the exact one on 6000 random descriptors of 100 places
    (queries: new views of them): at least 0.95 with the default settings."""
    refs = _clustered(6000, 64, seed=11)
    queries = _unit(refs[::30] + 0.3 * np.random.default_rng(12).standard_normal((200, 64)))
    _, exact = build_index(refs, RetrievalConfig(index="exact")).search(queries, 10)
    approx = build_index(refs, RetrievalConfig(index=kind))
    assert approx.params.kind == kind
    _, found = approx.search(queries, 10)
    recall = np.mean([len(set(a) & set(b)) / 10 for a, b in zip(exact, found)])
    assert recall >= 0.95, recall
    # unstructured data is the hard case: still most of the true neighbours
    refs = _random(6000, 64, seed=13)
    _, exact = build_index(refs, RetrievalConfig(index="exact")).search(refs[:100], 10)
    _, found = build_index(refs, RetrievalConfig(index=kind)).search(refs[:100], 10)
    assert np.mean([len(set(a) & set(b)) / 10 for a, b in zip(exact, found)]) >= 0.6


def test_auto_index_by_size():
    conf = RetrievalConfig(approximate_from=1000)
    assert resolve_params(999, conf) == IndexParams("exact")
    assert resolve_params(1000, conf).kind == "ivf"
    ivf = resolve_params(20_000, conf)
    assert ivf.ivf_lists == 512 and ivf.ivf_probe == 64  # 4*sqrt(n) = 566 lists, at most n/39
    assert resolve_params(1000, RetrievalConfig(index="ivf")).ivf_lists == 25  # at most 1000/39 lists
    big = resolve_params(1_000_000, RetrievalConfig())
    assert big.kind == "ivf" and big.ivf_lists == 4000 and big.ivf_probe == 500
    assert resolve_params(49_999, RetrievalConfig()).kind == "exact"
    assert resolve_params(10, RetrievalConfig(index="hnsw", hnsw_m=16)) == IndexParams("hnsw", 0, 0, 16, 128)
    with pytest.raises(ValueError, match="index"):
        RetrievalConfig(index="annoy")


def test_ivf_is_reproducible_and_save_load_round_trip(tmp_path):
    refs, queries = _clustered(3000, 32, seed=21), _clustered(50, 32, seed=22)
    conf = RetrievalConfig(index="ivf", seed=3)
    a, b = build_index(refs, conf), build_index(refs, conf)
    sa, ia = a.search(queries, 7)
    np.testing.assert_array_equal(ia, b.search(queries, 7)[1])
    a.save(tmp_path / "refs.faiss")
    loaded = load_index(tmp_path / "refs.faiss", expect_ntotal=3000, expect_dim=32)
    assert loaded.params == a.params
    sl, il = loaded.search(queries, 7)
    np.testing.assert_array_equal(il, ia)
    np.testing.assert_array_equal(sl, sa)
    assert json.loads((tmp_path / "refs.faiss.json").read_text())["params"]["kind"] == "ivf"
    with pytest.raises(SemlocError, match="holds 3000 references, expected 10"):
        load_index(tmp_path / "refs.faiss", expect_ntotal=10)
    (tmp_path / "bad.faiss").write_bytes(b"not an index")
    (tmp_path / "bad.faiss.json").write_text((tmp_path / "refs.faiss.json").read_text())
    with pytest.raises(SemlocError, match="bad.faiss is not a readable faiss index"):
        load_index(tmp_path / "bad.faiss")
    with pytest.raises(SemlocError, match="missing.faiss not found"):
        load_index(tmp_path / "missing.faiss")


def test_reference_index_is_cached_by_descriptors_names_and_settings(tmp_path, caplog):
    refs = _random(500, 16, seed=31)
    names = [f"{i}.jpg" for i in range(500)]
    conf = RetrievalConfig()
    _, path = reference_index(refs, tmp_path / "global.h5", names, conf, tmp_path)
    with caplog.at_level(logging.INFO, logger="semloc.retrieval.index"):
        _, again = reference_index(refs, tmp_path / "global.h5", names, conf, tmp_path)
    assert again == path and "reusing retrieval index" in caplog.text
    _, other = reference_index(refs, tmp_path / "global.h5", names[::-1], conf, tmp_path)
    assert other != path
    _, ivf = reference_index(refs, tmp_path / "global.h5", names, RetrievalConfig(index="ivf"), tmp_path)
    assert ivf.name.startswith("index-ivf-")


def test_faiss_follows_the_thread_policy(monkeypatch):
    monkeypatch.setenv("SEMLOC_THREADS", "1")
    assert faiss_module().omp_get_max_threads() == 1


def test_faiss_kmeans_is_seeded_and_finds_blobs():
    rng = np.random.default_rng(0)
    centres = np.array([[0, 0], [10, 0], [0, 10], [10, 10]], np.float32)
    x = (centres[rng.integers(0, 4, 2000)] + 0.3 * rng.standard_normal((2000, 2))).astype(np.float32)
    a = faiss_kmeans(x, 4, 20, seed=5)
    np.testing.assert_array_equal(a, faiss_kmeans(x, 4, 20, seed=5))
    found = np.round(a) + 0.0  # +0.0: no -0
    np.testing.assert_array_equal(found[np.lexsort((found[:, 1], found[:, 0]))], centres[[0, 2, 1, 3]])
    np.testing.assert_allclose(np.sort(a, axis=0), np.sort(centres, axis=0), atol=0.1)
    # auto keeps the numpy k-means (the 0.1 vocabulary) at the default sizes
    assert kmeans_backend(RetrievalConfig()) == "numpy"
    assert kmeans_backend(RetrievalConfig(num_clusters=1024, max_kmeans_descriptors=1_000_000)) == "faiss"


@pytest.mark.slow
def test_faiss_retrieval_gives_the_numpy_pairs_on_the_tiny_benchmark(tiny_pipeline_run):
    """The pipeline's retrieval on the rendered benchmark (faiss exact index) wrote exactly the pairs the
    numpy top-k gives on the same global descriptors."""
    result, dataset, conf = tiny_pipeline_run["result"], tiny_pipeline_run["dataset"], tiny_pipeline_run["conf"]
    pairs_path = result.output("query_pairs", "pairs")
    meta = json.loads(pairs_path.with_suffix(".json").read_text())
    assert meta["index"].startswith("index-exact-") and (pairs_path.parent / meta["index"]).exists()
    assert kmeans_backend(conf.retrieval) == "numpy"
    ref_names = [r.name for r in dataset.references]
    query_names = [q.name for q in dataset.queries]
    global_file = pairs_path.parent / meta["global_descriptors"]
    refs = read_global_descriptors(global_file, ref_names)
    queries = read_global_descriptors(global_file, query_names)
    expected = top_k(queries, refs, conf.retrieval.num_loc, query_names, ref_names)
    assert read_pairs(pairs_path) == expected
    assert len(expected) == len(query_names) * min(conf.retrieval.num_loc, len(ref_names))


@pytest.mark.slow
def test_semloc_train_netvlad_then_retrieve_with_the_checkpoint(tiny_pipeline_run, tmp_path, capsys, caplog):
    """``semloc train netvlad`` on a rendered city (references and queries of every condition, known
    poses) lowers the triplet loss and writes a checkpoint that ``semloc retrieve`` uses; training
    data without a usable anchor and a missing setting are one line each."""
    from semloc.cli import main

    result, root = tiny_pipeline_run["result"], tiny_pipeline_run["root"]
    features = result.output("features", "features")
    ckpt = tmp_path / "netvlad.pth"
    args = ["train", "netvlad", "--set", f"dataset={root}", "--set", f"features={features}"]
    train = ["--set", "train.num_clusters=8", "--set", "train.iterations=30", "--set", "train.learning_rate=3e-3"]
    assert main([*args, "--set", f"output={ckpt}", *train]) == 0
    report = json.loads(ckpt.with_name("netvlad.pth.json").read_text())
    dataset = tiny_pipeline_run["dataset"]
    assert report["images"] == len(dataset.references) + len(dataset.queries)
    assert report["anchors"] > 0 and len(report["loss"]) == 30
    assert report["loss_all_after"] < report["loss_all_before"]
    # the tiny city's references alone are over 5 m apart: no anchor has a positive, said in one line
    assert main([*args, "--set", f"output={tmp_path / 'refs.pth'}", "--set", "queries=false", *train]) == 2
    assert "no image has both a positive" in caplog.text and not (tmp_path / "refs.pth").exists()
    capsys.readouterr()
    out = tmp_path / "retrieval"
    code = main(
        ["retrieve", "--features", str(features), "--output", str(out), "--dataset", str(root)]
        + ["--set", "method=checkpoint", "--set", f"checkpoint={ckpt}", "--set", "num_loc=3"]
    )
    assert code == 0
    printed = capsys.readouterr().out
    assert "retrieval recall" in printed
    pairs = read_pairs(next(out.glob("pairs-query-checkpoint3.txt")))
    assert len(pairs) == 3 * len(dataset.queries)
    assert main(["train", "netvlad", "--set", f"features={features}"]) == 2
    assert "needs --set dataset=FOLDER" in caplog.text
