"""SuperPoint training stack: Synthetic Shapes, MagicPoint loss, homographic adaptation, metrics,
HPatches-layout reader/generator, pseudo-label export, SuperPoint training and the CLI."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from semloc.features.base import ExtractorConfig
from semloc.features.superpoint import SuperPoint, SuperPointNet, fold_batchnorm, save_state_dict
from semloc.io.h5 import read_entry
from semloc.testing import skimage_photo
from semloc.training.adaptation import (
    AdaptationConfig,
    export_pseudo_labels,
    filter_pseudo_labels,
    homographic_adaptation,
)
from semloc.training.data import ImageSourceConfig
from semloc.training.evaluate import harris, heatmap_points, random_detector
from semloc.training.hpatches import generate_hpatches_like, read_hpatches
from semloc.training.magicpoint import MagicPointConfig, detector_loss, heatmaps, shapes_batch, train_magicpoint
from semloc.training.metrics import APAccumulator, repeatability
from semloc.training.shapes import ShapesConfig, points_to_cells, sample_at
from semloc.training.superpoint_train import SuperPointTrainConfig, descriptor_loss, train_superpoint

CLEAN = dict(background_noise=False, blur=False, photometric=False)


def _angle_deg(prev: np.ndarray, vertex: np.ndarray, nxt: np.ndarray) -> float:
    a, b = prev - vertex, nxt - vertex
    return float(np.degrees(np.arccos(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1, 1))))


def _shape_fraction(img: np.ndarray, bg: float, point: np.ndarray, radius: float = 6.0) -> float:
    """Share of the disk around ``point`` covered by the (non-background) shape, counting
    anti-aliased pixels by their partial coverage."""
    h, w = img.shape
    yy, xx = np.mgrid[0:h, 0:w]
    disk = (xx - point[0]) ** 2 + (yy - point[1]) ** 2 <= radius**2
    vals = img[disk]
    fg = vals[np.argmax(np.abs(vals - bg))]
    return float(np.mean(np.clip(np.abs(vals - bg) / max(abs(fg - bg), 1e-6), 0, 1)))


@pytest.mark.parametrize("homographic", [False, True])
def test_polygon_junctions_are_the_drawn_vertices(homographic):
    """Each GT point of a triangle/quadrilateral sits on a drawn corner: the shape covers the
    share angle/360° of a small disk around it (a straight edge would give ½, nothing 0)."""
    conf = ShapesConfig(primitives=["polygon"], homographic=homographic, **CLEAN)
    unwarped = ShapesConfig(primitives=["polygon"], homographic=False, **CLEAN)
    checked = 0
    for i in range(20):
        s = sample_at(conf, 3, i)
        pts = s.points
        # the warp is drawn after the shape, so the unwarped sample has the same polygon
        if len(pts) != len(sample_at(unwarped, 3, i).points) or not np.all(
            (pts > 8) & (pts < np.array([conf.width, conf.height]) - 9)
        ):
            continue  # a vertex left the frame after the warp
        bg = float(np.median(np.concatenate([s.image[0], s.image[-1], s.image[:, 0], s.image[:, -1]])))
        # order the vertices around their centroid to get the polygon's interior angles
        order = np.argsort(np.arctan2(*(pts - pts.mean(0)).T[::-1]))
        ring = pts[order]
        for k in range(len(ring)):
            angle = _angle_deg(ring[k - 1], ring[k], ring[(k + 1) % len(ring)])
            frac = _shape_fraction(s.image, bg, ring[k])
            assert abs(frac - angle / 360.0) < 0.08, (i, k, frac, angle)
        checked += 1
    assert checked >= 6


def test_other_primitives_have_consistent_points():
    conf = ShapesConfig(**CLEAN, homographic=False)
    for prim, expect_points in [
        ("ellipses", False),
        ("noise", False),
        ("checkerboard", True),
        ("star", True),
        ("lines", True),
        ("cube", True),
        ("multiple_polygons", True),
    ]:
        c = ShapesConfig(**{**conf.__dict__, "primitives": [prim]})
        counts = []
        for i in range(6):
            s = sample_at(c, 1, i)
            counts.append(len(s.points))
            assert s.image.shape == (conf.height, conf.width) and s.image.dtype == np.float32
            for p in s.points:  # every junction touches at least two clearly different grey levels
                x, y = np.round(p).astype(int)
                win = s.image[max(0, y - 5) : y + 6, max(0, x - 5) : x + 6]
                assert win.max() - win.min() > 0.15, (prim, i, p)
        assert (sum(counts) > 0) == expect_points, prim
        if prim == "checkerboard":
            assert all(n == 0 or n >= 9 for n in counts)  # (rows+1)(cols+1) grid corners
        if prim == "cube":
            assert all(n in (0, 4, 6, 7) for n in counts)  # visible vertices of 1, 2 or 3 faces
    a, b = sample_at(ShapesConfig(), 5, 7), sample_at(ShapesConfig(), 5, 7)
    np.testing.assert_array_equal(a.image, b.image)  # seeded: (seed, index) fixes the image


def test_cell_labels_roundtrip():
    pts = np.array([[3.2, 4.9], [17.0, 9.0], [159.0, 119.0]])
    cells = points_to_cells(pts, 120, 160)
    assert cells.shape == (15, 20) and (cells == 64).sum() == 300 - 3
    assert cells[0, 0] == 5 * 8 + 3 and cells[1, 2] == 1 * 8 + 1 and cells[14, 19] == 7 * 8 + 7
    onehot = torch.nn.functional.one_hot(torch.from_numpy(cells), 65).permute(2, 0, 1)[None, :64].float()
    ys, xs = torch.nonzero(torch.nn.functional.pixel_shuffle(onehot, 8)[0, 0], as_tuple=True)
    assert sorted(zip(xs.tolist(), ys.tolist())) == [(3, 5), (17, 9), (159, 119)]


def test_detector_loss_decreases_on_tiny_run():
    torch.manual_seed(0)
    conf = ShapesConfig(height=64, width=64)
    images, labels = shapes_batch(conf, 0, range(4))
    net = SuperPointNet(descriptor=False, batchnorm=True)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    losses = []
    for _ in range(15):
        loss = detector_loss(net.detector_logits(net.encode(images)), labels)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.5 * losses[0]


def test_magicpoint_training_resumes_and_exports(tmp_path):
    conf = MagicPointConfig(
        output=str(tmp_path / "mp"),
        shapes=ShapesConfig(height=48, width=64),
        steps=2,
        batch_size=2,
        val_size=3,
        val_every=2,
        checkpoint_every=1,
    )
    weights = train_magicpoint(conf)
    conf.steps = 3
    train_magicpoint(conf)
    state = torch.load(tmp_path / "mp" / "checkpoint.pt", weights_only=True)
    assert state["step"] == 3
    assert list(torch.load(weights, weights_only=True)) == list(SuperPointNet(descriptor=False).state_dict())
    conf.lr = 0.5
    with pytest.raises(RuntimeError, match="different config"):
        train_magicpoint(conf)


def test_homographic_adaptation_with_identity_equals_detector():
    torch.manual_seed(0)
    net = SuperPointNet(descriptor=False).eval()
    img = cv2.resize(skimage_photo("camera")[..., 0], (96, 72), interpolation=cv2.INTER_AREA)
    plain = heatmaps(net, torch.from_numpy(img)[None, None])[0].numpy()
    agg = homographic_adaptation(net, img, [np.eye(3)] * 3)
    np.testing.assert_allclose(agg, plain, rtol=1e-5, atol=1e-7)


def test_repeatability_and_map_metrics():
    img = cv2.resize(skimage_photo("astronaut")[..., 1], (160, 120), interpolation=cv2.INTER_AREA)
    kp, _ = heatmap_points(harris(img), 4, 200)
    assert repeatability(kp, kp, np.eye(3), (160, 120), (160, 120)) == 1.0
    shifted = np.roll(img, (3, 5), axis=(0, 1))  # translation by (5, 3) px
    kp1, _ = heatmap_points(harris(shifted), 4, 200)
    H = np.array([[1, 0, 5], [0, 1, 3], [0, 0, 1]], float)
    assert repeatability(kp, kp1, H, (160, 120), (160, 120)) > 0.9
    rnd = random_detector(0)
    r0, _ = heatmap_points(rnd(img), 4, 50)
    r1, _ = heatmap_points(rnd(img), 4, 50)
    assert repeatability(r0, r1, np.eye(3), (160, 120), (160, 120)) < 0.5
    acc = APAccumulator(dist=2)
    gt = np.array([[10.0, 10], [30, 40], [50, 20]])
    acc.add(gt + 0.5, np.array([0.9, 0.8, 0.7]), gt)
    assert acc.value() == pytest.approx(1.0)
    acc.add(np.array([[100.0, 100]]), np.array([0.95]), np.zeros((0, 2)))  # a confident false positive
    assert acc.value() == pytest.approx(0.75 * 1 / 1, abs=0.26) and acc.value() < 1.0


def test_hpatches_generator_and_reader(tmp_path):
    root = generate_hpatches_like(tmp_path / "hp", photos=["coffee"], size=(160, 120))
    seqs = read_hpatches(root, size=(160, 120))
    assert [s.name for s in seqs] == ["i_coffee", "v_coffee"]
    for seq in seqs:
        assert len(seq.images) == 6 and len(seq.homographies) == 5
    i_seq, v_seq = seqs
    assert all(np.allclose(H, np.eye(3)) for H in i_seq.homographies)
    for img, H in zip(v_seq.images[1:], v_seq.homographies):  # image k = image 1 warped by H_1_k
        warped = cv2.warpPerspective(v_seq.images[0], H, (160, 120))
        valid = cv2.warpPerspective(np.ones((120, 160), np.float32), H, (160, 120)) > 0.99
        valid = cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        assert np.abs(warped - img)[valid].mean() < 0.12
    # reading at another size adapts the homographies
    half = read_hpatches(root, size=(80, 60))[1]
    S = np.diag([0.5, 0.5, 1.0])
    S[:2, 2] = -0.25
    np.testing.assert_allclose(half.homographies[0], S @ v_seq.homographies[0] @ np.linalg.inv(S), atol=1e-6)
    (root / "v_coffee" / "H_1_3").unlink()
    with pytest.raises(FileNotFoundError, match="H_1_3"):
        read_hpatches(root)


@pytest.fixture(scope="module")
def labelled_folder(tmp_path_factory):
    """Two photos with Cityscapes label PNGs: a 'car' (26) region in the left half."""
    root = tmp_path_factory.mktemp("labelled")
    (root / "images").mkdir()
    (root / "labels").mkdir()
    for name in ("coffee", "chelsea"):
        img = cv2.resize(skimage_photo(name), (160, 120))
        cv2.imwrite(str(root / "images" / f"{name}.png"), (img[..., ::-1] * 255).astype(np.uint8))
        lab = np.full((120, 160), 7, np.uint8)  # road
        lab[:, :80] = 26
        cv2.imwrite(str(root / "labels" / f"{name}.png"), lab)
    return root


def test_pseudo_label_export_drops_dynamic_points_and_resumes(tmp_path, labelled_folder):
    torch.manual_seed(0)
    weights = save_state_dict(SuperPointNet(descriptor=False), tmp_path / "mp.pth")
    sources = ImageSourceConfig(
        height=64,
        width=80,
        crops_per_image=1,
        skimage_photos=[],
        folders=[str(labelled_folder / "images")],
        label_folders=[str(labelled_folder / "labels")],
    )
    ada = AdaptationConfig(num_homographies=2, threshold=0.0, max_keypoints=200)
    plain = export_pseudo_labels(weights, tmp_path / "plain.h5", sources, ada)
    dropped = export_pseudo_labels(
        weights, tmp_path / "dropped.h5", sources, AdaptationConfig(**{**ada.__dict__, "drop_dynamic": True})
    )
    key = "images/coffee.png#0"
    full = read_entry(plain, key)["points"]
    kept = read_entry(dropped, key)["points"]
    assert len(full) > len(kept) > 0
    # the crop's label map: recompute which points are on the car
    from semloc.training.data import dynamic_mask, training_images

    crop = next(t for t in training_images(sources) if t.key == key)
    mask = dynamic_mask(crop.labels)
    ij = np.round(kept).astype(int)
    assert not mask[ij[:, 1], ij[:, 0]].any()
    ij = np.round(full).astype(int)
    assert mask[ij[:, 1], ij[:, 0]].any()
    filtered = filter_pseudo_labels(plain, tmp_path / "filtered.h5", sources)  # same result without re-adapting
    np.testing.assert_array_equal(read_entry(filtered, key)["points"], kept)
    before = (tmp_path / "plain.h5").stat().st_mtime_ns
    export_pseudo_labels(weights, plain, sources, ada)  # resume: nothing to do, file untouched
    assert (tmp_path / "plain.h5").stat().st_mtime_ns == before


def test_descriptor_loss_prefers_matching_descriptors():
    conf = SuperPointTrainConfig()
    torch.manual_seed(0)
    d = torch.nn.functional.normalize(torch.randn(1, 16, 4, 5), dim=1)
    H = torch.eye(3, dtype=torch.float64)[None]
    valid = torch.ones(1, 4, 5, dtype=torch.bool)
    same = descriptor_loss(d, d, H, valid, conf)
    other = descriptor_loss(d, torch.roll(d, 1, dims=3), H, valid, conf)
    assert float(same) < float(other)


def test_superpoint_training_runs_and_loads_as_extractor(tmp_path, labelled_folder):
    torch.manual_seed(0)
    mp = MagicPointConfig(
        output=str(tmp_path / "mp"),
        shapes=ShapesConfig(height=48, width=64),
        steps=1,
        batch_size=2,
        val_size=2,
        val_every=1,
    )
    mp_weights = train_magicpoint(mp)
    sources = ImageSourceConfig(
        height=64,
        width=80,
        crops_per_image=1,
        skimage_photos=["camera"],
        folders=[str(labelled_folder / "images")],
        label_folders=[str(labelled_folder / "labels")],
    )
    pseudo = export_pseudo_labels(
        mp_weights, tmp_path / "pl.h5", sources, AdaptationConfig(num_homographies=2, threshold=0.0)
    )
    conf = SuperPointTrainConfig(
        output=str(tmp_path / "sp"),
        pseudo_labels=str(pseudo),
        init=str(tmp_path / "mp" / "checkpoint.pt"),
        sources=sources,
        crop_height=48,
        crop_width=64,
        steps=2,
        batch_size=2,
        mask_dynamic=True,
    )
    weights = train_superpoint(conf)
    ext = SuperPoint(
        ExtractorConfig(model="superpoint", weights=str(weights), grayscale=True, max_keypoints=50, resize_max=0)
    )
    feats = ext(cv2.resize(skimage_photo("coffee"), (96, 72)))
    assert feats.descriptors.shape == (len(feats), 256) and len(feats) > 0


def test_fold_batchnorm_matches_training_network():
    torch.manual_seed(0)
    net = SuperPointNet(batchnorm=True)
    net.train()
    net(torch.rand(4, 1, 32, 32))  # populate running statistics
    net.eval()
    x = torch.rand(1, 1, 32, 40)
    with torch.inference_mode():
        a, b = net(x), fold_batchnorm(net)(x)
    torch.testing.assert_close(a["logits"], b["logits"], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(a["descriptors"], b["descriptors"], rtol=1e-4, atol=1e-4)


def test_train_cli_preview(tmp_path):
    from semloc.cli import main

    out = tmp_path / "preview.png"
    assert (
        main(["-q", "train", "shapes-preview", "--set", f"output={out}", "--set", "count=4", "--set", "columns=2"]) == 0
    )
    img = cv2.imread(str(out))
    assert img.shape == (240, 320, 3)


@pytest.mark.slow  # trains and evaluates a detector (~10 s)
def test_run_evaluation_writes_tables(tmp_path, labelled_folder):
    from semloc.training.evaluate import DetectorEvaluationConfig, run_evaluation

    torch.manual_seed(0)
    weights = save_state_dict(SuperPointNet(descriptor=False), tmp_path / "mp.pth")
    hp = generate_hpatches_like(tmp_path / "hp", photos=["coffee"], size=(160, 120))
    conf = DetectorEvaluationConfig(
        shapes_images=4,
        models={"random-net": str(weights)},
        hpatches=str(hp),
        extractors=["sift"],
        rep_keypoints=50,
        dynamic_images=str(labelled_folder / "images"),
        dynamic_labels=str(labelled_folder / "labels"),
        dynamic_keypoints=50,
        output=str(tmp_path / "ev"),
    )
    text = run_evaluation(conf).read_text()
    for needle in (
        "| random-net |",
        "| Harris |",
        "| sift |",
        "IS, NMS=4",
        "VS, NMS=8",
        "dynamic share",
        "| labelled dynamic area | 0.500 |",
    ):
        assert needle in text, needle
