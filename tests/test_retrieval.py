"""Global retrieval: VLAD / NetVLAD on real photos, PCA whitening, the checkpoint slot, determinism, recall."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from semloc.geometry import Pose
from semloc.io.pairs import read_pairs
from semloc.retrieval import RetrievalConfig, read_global_descriptors, retrieval_recall, retrieve
from semloc.retrieval.checkpoint import CheckpointError, load_global_model, save_checkpoint
from semloc.retrieval.netvlad import NetVLAD
from semloc.retrieval.vlad import PCAWhitening, kmeans, normalize_local, normalize_vlad, vlad_residuals

PHOTOS = ["astronaut", "coffee", "chelsea", "rocket", "camera", "brick", "grass", "gravel", "coins", "page"]


@pytest.fixture(scope="session")
def photo_features(tmp_path_factory) -> dict:
    """SIFT features of 10 real photos (references) and their homography-warped copies (queries)."""
    from semloc.features.base import ExtractorConfig
    from semloc.features.extract import extract
    from semloc.testing import homography_pair, save_png

    root = tmp_path_factory.mktemp("retrieval")
    images = root / "images"
    for i, name in enumerate(PHOTOS):
        img0, img1, _ = homography_pair(name, seed=i, size=(320, 240))
        save_png(images / f"db/{name}.png", img0)
        save_png(images / f"query/{name}.png", img1)
    conf = ExtractorConfig(model="sift", max_keypoints=400, resize_max=0, grayscale=True, remove_borders=0)
    feats = extract(images, conf, root / "features.h5")
    refs = [f"db/{n}.png" for n in PHOTOS]
    queries = [f"query/{n}.png" for n in PHOTOS]
    return {"root": root, "images": images, "features": feats, "refs": refs, "queries": queries}


def _top1(pairs_path: Path) -> dict[str, str]:
    top: dict[str, str] = {}
    for q, r in read_pairs(pairs_path):
        top.setdefault(q, r)
    return top


def _poses(names: list[str]) -> dict[str, Pose]:
    """Each photo gets its own place: 20 m apart along x (query and reference of a photo share it)."""
    return {n: Pose.from_center(np.eye(3), [20.0 * PHOTOS.index(Path(n).stem), 0, 0]) for n in names}


@pytest.mark.parametrize("method", ["vlad", "netvlad"])
def test_warped_copy_retrieves_its_original(photo_features, tmp_path, method):
    d = photo_features
    conf = RetrievalConfig(method=method, num_clusters=16, num_loc=3)
    pairs = retrieve(d["features"], d["refs"], d["queries"], conf, tmp_path)
    top = _top1(pairs)
    assert {q: top[q] for q in d["queries"]} == {q: q.replace("query/", "db/") for q in d["queries"]}
    assert len(read_pairs(pairs)) == 3 * len(d["queries"])
    recall = retrieval_recall(pairs, _poses(d["queries"]), _poses(d["refs"]), d_m=5.0, theta_deg=10.0, ks=(1, 3))
    assert recall["recall@1"] == 1.0 and recall["num_queries"] == len(PHOTOS)
    with h5py.File(next(tmp_path.glob(f"global-{method}-*.h5")), "r") as fh:
        assert fh[d["refs"][0]]["global_descriptor"].shape == (16 * 128,)


def test_netvlad_with_large_alpha_is_hard_vlad(photo_features):
    with h5py.File(photo_features["features"], "r") as fh:
        desc = [normalize_local(fh[n]["descriptors"][()].T, "l2") for n in photo_features["refs"][:4]]
    centroids, _ = kmeans(np.concatenate(desc), 16, iterations=10, seed=0)
    x = desc[1]
    hard = normalize_vlad(vlad_residuals(x, centroids), intra_norm=True, power=1.0)
    sharp = NetVLAD.from_vocabulary(centroids, alpha=1e4).double()
    soft = NetVLAD.from_vocabulary(centroids, alpha=5.0).double()
    with torch.no_grad():
        v_sharp = sharp(torch.from_numpy(x).double()[None]).numpy()[0]
        v_soft = soft(torch.from_numpy(x).double()[None]).numpy()[0]
    np.testing.assert_allclose(v_sharp, hard, atol=1e-4)
    assert np.abs(v_soft - hard).max() > 1e-2  # a soft assignment really is different
    # Eq. 4.5 parameters from the vocabulary
    np.testing.assert_allclose(sharp.assign.weight.detach().numpy(), 2e4 * centroids, rtol=1e-6)
    np.testing.assert_allclose(sharp.assign.bias.detach().numpy(), -1e4 * (centroids**2).sum(1), rtol=1e-5)


def test_kmeans_finds_separated_blobs():
    rng = np.random.default_rng(1)
    centres = rng.normal(size=(5, 8)) * 10
    x = np.concatenate([c + rng.normal(size=(200, 8)) * 0.1 for c in centres]).astype(np.float32)
    found, assign = kmeans(x, 5, seed=3)
    dist = np.linalg.norm(found[:, None] - centres[None], axis=2)
    assert sorted(dist.argmin(1).tolist()) == [0, 1, 2, 3, 4] and dist.min(1).max() < 0.1
    assert len(np.unique(assign)) == 5


def test_pca_whitening_shapes_and_whiteness(photo_features, tmp_path):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(60, 32)).astype(np.float32) * np.linspace(5, 0.1, 32, dtype=np.float32)
    pca = PCAWhitening.fit(x, 8)
    y = (x - pca.mean) @ pca.components.T / np.sqrt(pca.variances)
    np.testing.assert_allclose(np.cov(y.T), np.eye(8), atol=1e-3)
    out = pca(x)
    assert out.shape == (60, 8)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, rtol=1e-5)
    assert PCAWhitening.fit(x[:5], 8).components.shape == (4, 32)  # capped at references - 1
    d = photo_features
    conf = RetrievalConfig(num_clusters=16, num_loc=2, pca_dim=6)
    pairs = retrieve(d["features"], d["refs"], d["queries"], conf, tmp_path)
    (pca_file,) = tmp_path.glob("global-vlad-*-pca6-*.h5")
    assert read_global_descriptors(pca_file, d["queries"]).shape == (len(PHOTOS), 6)
    assert sum(_top1(pairs)[q] == q.replace("query/", "db/") for q in d["queries"]) >= 8


def test_deterministic_and_resumable(photo_features, tmp_path, caplog):
    d = photo_features
    conf = RetrievalConfig(method="netvlad", num_clusters=8, num_loc=4, seed=7)
    a = retrieve(d["features"], d["refs"], d["queries"], conf, tmp_path / "a")
    b = retrieve(d["features"], d["refs"][::-1], d["queries"], conf, tmp_path / "b")
    vocab_a = np.load(next((tmp_path / "a").glob("vocabulary-*.npz")))["centroids"]
    vocab_b = np.load(next((tmp_path / "b").glob("vocabulary-*.npz")))["centroids"]
    np.testing.assert_array_equal(vocab_a, vocab_b)  # independent of the order references are given in
    assert _top1(a) == _top1(b)
    c = retrieve(d["features"], d["refs"], d["queries"], conf, tmp_path / "a")
    assert a.read_bytes() == c.read_bytes()
    other = retrieve(d["features"], d["refs"], d["queries"], RetrievalConfig(num_clusters=8, seed=8), tmp_path / "s")
    assert not np.array_equal(np.load(next((tmp_path / "s").glob("vocabulary-*.npz")))["centroids"], vocab_a)
    assert other.exists()
    with caplog.at_level(logging.INFO, logger="semloc.retrieval.retrieve"):
        retrieve(d["features"], d["refs"], d["queries"], conf, tmp_path / "a")
    assert "reusing vocabulary" in caplog.text and "20 of 20 images already done" in caplog.text


def test_checkpoint_slot(photo_features, tmp_path):
    d = photo_features
    torch.manual_seed(0)
    layer = NetVLAD(num_clusters=4, dim=128)
    for p in layer.parameters():
        torch.nn.init.normal_(p, std=0.1)
    ckpt = save_checkpoint(tmp_path / "random_netvlad.pth", layer, "netvlad", num_clusters=4, dim=128)
    model = load_global_model(ckpt)
    assert model.input == "descriptors"
    conf = RetrievalConfig(method="checkpoint", checkpoint=str(ckpt), num_loc=2)
    pairs = retrieve(d["features"], d["refs"], d["queries"], conf, tmp_path / "out")
    assert len(read_pairs(pairs)) == 2 * len(PHOTOS)
    (gfile,) = (tmp_path / "out").glob("global-checkpoint-*.h5")
    g = read_global_descriptors(gfile, d["refs"])
    assert g.shape == (len(PHOTOS), 4 * 128)
    with h5py.File(d["features"], "r") as fh:
        x = normalize_local(fh[d["refs"][0]]["descriptors"][()].T, "l2")
    with torch.no_grad():
        expected = layer(torch.from_numpy(x)[None]).numpy()[0]
    np.testing.assert_allclose(g[0], expected, atol=1e-5)


def test_checkpoint_export_archive_with_image_input(photo_features, tmp_path):
    class TinyNet(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = torch.nn.Conv2d(3, 16, 5, stride=2)

        def forward(self, x):
            return torch.nn.functional.adaptive_avg_pool2d(torch.relu(self.conv(x)), 2).flatten(1)

    torch.manual_seed(0)
    h, w = torch.export.Dim("h", min=16, max=2048), torch.export.Dim("w", min=16, max=2048)
    program = torch.export.export(TinyNet().eval(), (torch.rand(1, 3, 64, 80),), dynamic_shapes=({2: h, 3: w},))
    torch.export.save(program, str(tmp_path / "tiny.pt2"))
    d = photo_features
    conf = RetrievalConfig(
        method="checkpoint", checkpoint=str(tmp_path / "tiny.pt2"), checkpoint_input="image", image_resize=96, num_loc=1
    )
    with pytest.raises(Exception, match="images="):
        retrieve(d["features"], d["refs"], d["queries"], conf, tmp_path / "noimg")
    pairs = retrieve(d["features"], d["refs"], d["queries"], conf, tmp_path / "out", images=d["images"])
    assert len(read_pairs(pairs)) == len(PHOTOS)
    (gfile,) = (tmp_path / "out").glob("global-checkpoint-*.h5")
    assert read_global_descriptors(gfile, d["refs"]).shape == (len(PHOTOS), 64)


def test_checkpoint_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.pth"):
        load_global_model(tmp_path / "missing.pth")
    with pytest.raises(ValueError, match="checkpoint"):
        RetrievalConfig(method="checkpoint")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.pth"):
        load_global_model(tmp_path / "junk.pth")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pth")
    with pytest.raises(CheckpointError, match="not a semloc global-descriptor checkpoint"):
        load_global_model(tmp_path / "other.pth")
    ckpt = save_checkpoint(tmp_path / "small.pth", NetVLAD(4, 8), "netvlad", num_clusters=4, dim=16)
    with pytest.raises(CheckpointError, match="do not fit"):
        load_global_model(ckpt)


def test_retrieval_recall_by_hand():
    refs = {f"r{i}": Pose.from_center(np.eye(3), [10.0 * i, 0, 0]) for i in range(4)}
    yaw = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])  # 90° away
    queries = {
        "q0": Pose.from_center(np.eye(3), [1, 0, 0]),  # near r0
        "q1": Pose.from_center(np.eye(3), [21, 0, 0]),  # near r2
        "q2": Pose.from_center(yaw, [30, 0, 0]),  # at r3 but rotated: never within 10°
        "q3": Pose.from_center(np.eye(3), [0, 0, 0]),  # nothing retrieved: failure
        "qx": None,  # no GT: not counted
    }
    pairs = [("q0", "r0"), ("q0", "r1"), ("q1", "r0"), ("q1", "r1"), ("q1", "r2"), ("q2", "r3"), ("qx", "r0")]
    rec = retrieval_recall(pairs, queries, refs, d_m=2.0, theta_deg=10.0, ks=(1, 2, 3))
    assert rec == {"recall@1": 0.25, "recall@2": 0.25, "recall@3": 0.5, "num_queries": 4, "d_m": 2.0, "theta_deg": 10.0}


def test_cli_retrieve(photo_features, tmp_path, capsys):
    from semloc.cli import main

    d = photo_features
    (tmp_path / "refs.txt").write_text("\n".join(d["refs"]) + "\n")
    (tmp_path / "queries.txt").write_text("\n".join(d["queries"]) + "\n")
    rc = main(
        [
            "retrieve",
            "--features",
            str(d["features"]),
            "--output",
            str(tmp_path / "out"),
            "--refs",
            str(tmp_path / "refs.txt"),
            "--queries",
            str(tmp_path / "queries.txt"),
            "--set",
            "num_clusters=8",
            "--set",
            "num_loc=2",
        ]
    )
    assert rc == 0
    pairs = tmp_path / "out" / "pairs-query-vlad2.txt"
    assert str(pairs) in capsys.readouterr().out and len(read_pairs(pairs)) == 2 * len(PHOTOS)
    assert (
        main(
            [
                "retrieve",
                "--features",
                str(d["features"]),
                "--output",
                str(tmp_path / "o2"),
                "--refs",
                str(tmp_path / "refs.txt"),
                "--queries",
                str(tmp_path / "queries.txt"),
                "--set",
                "method=sift",
            ]
        )
        == 2
    )


def test_recall_by_condition():
    from semloc.datasets.base import ImageRecord
    from semloc.geometry import Camera
    from semloc.retrieval import recall_by_condition

    cam = Camera.pinhole(100, 100, 50, 50, 100, 100)
    refs = [ImageRecord(f"r{i}", cam, Pose.from_center(np.eye(3), [10.0 * i, 0, 0])) for i in range(2)]
    queries = [
        ImageRecord("d0", cam, Pose.from_center(np.eye(3), [0.5, 0, 0]), condition="day"),
        ImageRecord("n0", cam, Pose.from_center(np.eye(3), [10.5, 0, 0]), condition="night"),
        ImageRecord("n1", cam, Pose.from_center(np.eye(3), [0.2, 0, 0]), condition="night"),
    ]
    pairs = [("d0", "r0"), ("n0", "r0"), ("n0", "r1"), ("n1", "r1")]
    rec = recall_by_condition(pairs, queries, refs, 1.0, 5.0, ks=(1, 2))
    assert rec["day"]["recall@1"] == 1.0
    assert (rec["night"]["recall@1"], rec["night"]["recall@2"]) == (0.0, 0.5)
    assert rec["all"]["recall@2"] == pytest.approx(2 / 3) and rec["all"]["num_queries"] == 3


def test_bad_inputs_name_the_image_and_file(photo_features, tmp_path):
    from semloc.retrieval import RetrievalError

    d = photo_features
    conf = RetrievalConfig(num_clusters=8, num_loc=2)
    with pytest.raises(RetrievalError, match=r"'query/nope.png' has no descriptors in features file .*features.h5"):
        retrieve(d["features"], d["refs"], ["query/nope.png"], conf, tmp_path / "a")
    with pytest.raises(RetrievalError, match="duplicate reference"):
        retrieve(d["features"], d["refs"] + d["refs"][:1], d["queries"], conf, tmp_path / "b")
    with pytest.raises(FileNotFoundError, match="missing.h5"):
        retrieve(tmp_path / "missing.h5", d["refs"], d["queries"], conf, tmp_path / "c")
    with pytest.raises(RetrievalError, match="num_clusters"):
        retrieve(d["features"], d["refs"][:1], d["queries"], RetrievalConfig(num_clusters=5000), tmp_path / "d")


def test_train_netvlad_on_posed_images(photo_features, tmp_path):
    from semloc.retrieval.train import NetVLADTrainConfig, train_netvlad

    d = photo_features
    poses = _poses(d["refs"] + d["queries"])  # each photo and its warped copy share a place; photos 20 m apart
    conf = NetVLADTrainConfig(
        num_clusters=8, iterations=25, learning_rate=3e-3, margin=1.0, max_descriptors_per_image=256, seed=1
    )
    ckpt = train_netvlad(d["features"], poses, conf, tmp_path / "netvlad.pth")
    report = json.loads((tmp_path / "netvlad.pth.json").read_text())
    loss = report["loss"]
    assert len(loss) == 25 and report["anchors"] == 20
    assert report["loss_all_after"] < 0.8 * report["loss_all_before"]
    again = train_netvlad(d["features"], poses, conf, tmp_path / "again.pth")
    assert json.loads((tmp_path / "again.pth.json").read_text())["loss"] == loss  # seeded: reproducible
    assert again.exists()
    pairs = retrieve(
        d["features"],
        d["refs"],
        d["queries"],
        RetrievalConfig(method="checkpoint", checkpoint=str(ckpt), num_loc=1),
        tmp_path / "out",
    )
    assert sum(_top1(pairs)[q] == q.replace("query/", "db/") for q in d["queries"]) >= 9
