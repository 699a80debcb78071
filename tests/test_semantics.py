"""Semantic stage core: label table, groups, providers, masks files, masking, keypoint labelling/filtering."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from PIL import Image

from semloc.config import ConfigError, load_config
from semloc.features.base import Extractor, ExtractorConfig
from semloc.features.extract import extract, read_features
from semloc.io.h5 import read_attrs
from semloc.semantics import cityscapes as cs
from semloc.semantics.config import FilterConfig, SegmentationConfig, SemanticsConfig
from semloc.semantics.filtering import (
    dynamic_labels,
    filter_features,
    format_stats_table,
    keypoint_statistics,
    label_keypoints,
    subsample_features,
)
from semloc.semantics.image_masking import MaskImages
from semloc.semantics.masks import MaskError, MaskReader, write_masks
from semloc.semantics.providers import SegmentationError, build_segmenter, read_class_mapping

ROAD, BUILDING, SKY, PERSON, CAR, BUS, TREE = 7, 11, 23, 24, 26, 28, 21


def make_label_map(h: int = 96, w: int = 128) -> np.ndarray:
    lab = np.full((h, w), ROAD, np.uint8)
    lab[: h // 3] = SKY
    lab[h // 3 : h // 2] = BUILDING
    lab[40:70, 10:40] = CAR  # one car
    lab[50:80, 90:100] = PERSON  # one person
    lab[20:35, 60:80] = TREE
    lab[60:90, 50:70] = BUS
    return lab


def label_image(lab: np.ndarray, seed: int = 0) -> np.ndarray:
    """A textured RGB image whose colours follow the label map (so extractors find structure)."""
    rng = np.random.default_rng(seed)
    base = cs.label_ids_to_palette(lab).astype(np.float32) / 255
    return np.clip(base * 0.7 + 0.3 * rng.random(base.shape, dtype=np.float32), 0, 1)


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> dict:
    """Three images with labelIds PNGs (named like the images) in a label folder."""
    root = tmp_path_factory.mktemp("semscene")
    (root / "images" / "seq").mkdir(parents=True)
    (root / "labels" / "seq").mkdir(parents=True)
    names, labels = [], {}
    for i in range(3):
        lab = np.roll(make_label_map(), 7 * i, axis=1)
        name = f"seq/img{i}.jpg"
        Image.fromarray((label_image(lab, i) * 255).astype(np.uint8)).save(root / "images" / name, quality=95)
        Image.fromarray(lab).save(root / "labels" / "seq" / f"img{i}.png")
        names.append(name)
        labels[name] = lab
    return {"root": root, "images": root / "images", "labels": root / "labels", "names": names, "gt": labels}


# -- label table and groups ---------------------------------------------------------------------------


def test_label_table_facts():
    assert len(cs.LABELS) == 35
    assert sorted(lab.train_id for lab in cs.LABELS if 0 <= lab.train_id < 255) == list(range(19))
    assert cs.label_by_name("car").id == 26 and cs.label_by_name("car").train_id == 13
    assert cs.label_by_train_id(0).name == "road" and cs.label_by_id(23).name == "sky"
    assert cs.lookup_label("26").name == "car" and cs.lookup_label("traffic_sign").id == 20
    assert cs.group_label_ids("h") == [24, 25]
    assert cs.group_label_ids("vehicle") == [26, 27, 28, 29, 30, 31, 32, 33]  # license plate has no labelId
    assert cs.group_label_ids("n") == [21, 22] and cs.group_label_ids("s") == [23]
    with pytest.raises(cs.UnknownClassError, match="unknown Cityscapes class 'cat'"):
        cs.label_by_name("cat")


def test_groups_combinations_and_config():
    combos = cs.group_combinations()
    assert len(combos) == 15 and len(set(combos)) == 15
    assert cs.combination_name(("vehicle", "sky", "human")) == "hsv"
    assert cs.parse_groups("hv") == ["human", "vehicle"] == cs.parse_groups("human,v")
    conf = load_config(
        SemanticsConfig,
        {
            "mask_groups": "ns",
            "groups": {"poles": ["pole", "polegroup"]},
            "filter": {"groups": "poles,h", "side": "both"},
        },
    )
    assert conf.mask_groups == ["nature", "sky"] and conf.filter.groups == ["poles", "human"]
    assert conf.enabled and conf.all_groups()["poles"] == ("pole", "polegroup")
    with pytest.raises(ConfigError, match="unknown group 'x'"):
        load_config(SemanticsConfig, {"mask_groups": "hx"})
    with pytest.raises(ConfigError, match="cat"):
        load_config(SemanticsConfig, {"groups": {"pets": ["cat"]}})
    with pytest.raises(ConfigError, match="side"):
        load_config(SemanticsConfig, {"filter": {"side": "queries"}})


def test_palette_and_train_id_conversions():
    lab = make_label_map()
    lab[0, 0], lab[0, 1] = 18, 4  # polegroup -> pole colour, static -> black
    back = cs.palette_to_label_ids(cs.label_ids_to_palette(lab))
    expected = lab.copy()
    expected[0, 0], expected[0, 1] = 17, 0
    np.testing.assert_array_equal(back, expected)
    rgb = cs.label_ids_to_palette(lab)
    rgb[5, 5] = (1, 2, 3)
    with pytest.raises(ValueError, match="not in the Cityscapes palette"):
        cs.palette_to_label_ids(rgb)
    assert cs.palette_to_label_ids(rgb, strict=False)[5, 5] == 0
    train = np.array([[0, 13, 255], [11, 18, 10]], np.uint8)
    np.testing.assert_array_equal(cs.train_ids_to_label_ids(train), [[7, 26, 0], [24, 33, 23]])


# -- keypoint labelling (Done means 1) ---------------------------------------------------------------


def test_label_keypoints_borders_margin_and_clamping():
    mask = np.zeros((20, 30), bool)
    mask[5:10, 10:20] = True  # rows 5..9, cols 10..19 dynamic; pixel (r, c) covers [c-.5, c+.5)
    kpts = np.array(
        [
            [10.0, 5.0],  # top-left pixel centre of the mask -> dynamic
            [9.6, 7.0],  # rounds to col 10 -> dynamic
            [9.5, 7.0],  # exactly on the border between cols 9 and 10: half up -> col 10 -> dynamic
            [9.49, 7.0],  # col 9 -> static
            [19.49, 9.49],  # bottom-right pixel -> dynamic
            [19.5, 7.0],  # border between cols 19 and 20 -> col 20 -> static
            [15.0, 4.5],  # border between rows 4 and 5 -> row 5 -> dynamic
            [15.0, 10.5],  # row 11 -> static
            [-3.0, -2.0],  # outside the image: clamped to (0, 0) -> static
            [45.0, 7.0],  # clamped to col 29 -> static
        ]
    )
    expected = [True, True, True, False, True, False, True, False, False, False]
    assert label_keypoints(kpts, mask).tolist() == expected
    # a 2 px margin grows the mask: col 8 and row 11 become dynamic, col 7 stays static
    grown = label_keypoints(np.array([[8.0, 7.0], [7.0, 7.0], [15.0, 11.0], [21.0, 7.0]]), mask, margin=2)
    assert grown.tolist() == [True, False, True, True]
    # the out-of-image keypoint clamped to the corner reads the corner pixel
    corner = np.zeros((20, 30), bool)
    corner[0, 0] = True
    assert label_keypoints(np.array([[-3.0, -2.0], [1.0, 0.0]]), corner).tolist() == [True, False]
    # a mask at half resolution is read through pixel-centre scaling: image px 20,21 -> mask px 10
    half = np.zeros((10, 15), bool)
    half[:, 10] = True
    got = label_keypoints(np.array([[19.4, 3], [19.6, 3], [21.4, 3], [21.6, 3]]), half, image_size=(30, 20))
    assert got.tolist() == [False, True, True, False]


class _PlacedKeypoints(Extractor):
    """Returns fixed keypoints in the *resized* image: checks the base class's mapping to original pixels."""

    name = "placed"
    descriptor_dim = 4
    family = "placed"

    def __init__(self, conf: ExtractorConfig, resized_kpts: np.ndarray):
        super().__init__(conf)
        self.resized_kpts = resized_kpts

    def _extract(self, image):
        n = len(self.resized_kpts)
        return self.resized_kpts, np.linspace(1, 0.5, n), np.ones((n, 4))


def test_labels_of_keypoints_extracted_from_a_resized_image(tmp_path):
    """Extract at resize_max = half the image size; the keypoints come back in original pixels and
    their labels must follow the original-resolution mask exactly, at its borders too."""
    h, w = 100, 200
    mask = np.zeros((h, w), bool)
    mask[30:61, 41:81] = True  # cols 41..80 and rows 30..60 dynamic
    Image.fromarray((np.full((h, w, 3), 0.5) * 255).astype(np.uint8)).save(tmp_path / "a.png")
    # resized 100×50 (scale 2): original x = 2u + 0.5, so u = 20 -> x = 40.5, exactly on the border of
    # cols 40|41 (read as 41), u = 40 -> x = 80.5 (read as 81, outside); likewise in y
    resized = np.array(
        [
            [20.0, 20.0],
            [19.9, 20.0],
            [39.9, 20.0],
            [40.0, 20.0],  # left / right borders in x
            [30.0, 14.5],
            [30.0, 14.45],
            [30.0, 29.95],
            [30.0, 30.0],  # top / bottom borders in y
            [10.0, 10.0],
            [45.0, 25.0],
        ]
    )
    conf = ExtractorConfig(model="placed", max_keypoints=-1, resize_max=100, remove_borders=2, as_half=False)
    out = extract(tmp_path, conf, tmp_path / "f.h5", extractor=_PlacedKeypoints(conf, resized))
    feats = read_features(out, "a.png")
    assert feats.image_size == (200, 100)
    order = np.argsort(-feats.scores)  # the extractor sorts by score: recover the placed order
    kpts = feats.keypoints[order]
    np.testing.assert_allclose(kpts[:, 0], 2 * resized[:, 0] + 0.5, atol=1e-4)
    # independent statement of the rule: pixel c covers [c - 0.5, c + 0.5) in x (and likewise in y)
    inside = lambda v, lo, hi: (v >= lo - 0.5) & (v < hi + 0.5)  # noqa: E731
    expected = inside(kpts[:, 0], 41, 80) & inside(kpts[:, 1], 30, 60)
    assert expected.tolist() == [True, False, True, False, True, False, True, False, False, False]
    assert label_keypoints(kpts, mask, image_size=feats.image_size).tolist() == expected.tolist()


# -- providers (Done means 4) ---------------------------------------------------------------------------


def test_labels_provider_reads_png_and_palette(scene, tmp_path):
    seg = build_segmenter(SegmentationConfig(provider="labels"), label_dir=scene["labels"])
    name = scene["names"][0]
    image = np.zeros((96, 128, 3), np.float32)
    np.testing.assert_array_equal(seg(name, image), scene["gt"][name])
    # Cityscapes naming (<city>_<seq>_<frame>_gtFine_labelIds.png) and colour-palette files also work
    (tmp_path / "c").mkdir()
    Image.fromarray(scene["gt"][name]).save(tmp_path / "c" / "x_000_000001_gtFine_labelIds.png")
    Image.fromarray(cs.label_ids_to_palette(scene["gt"][name])).save(tmp_path / "c" / "y.png")
    seg2 = build_segmenter(SegmentationConfig(provider="labels", labels_dir=str(tmp_path / "c")))
    np.testing.assert_array_equal(seg2("x_000_000001_leftImg8bit.png", image), scene["gt"][name])
    np.testing.assert_array_equal(seg2("y.jpg", image), scene["gt"][name])
    with pytest.raises(SegmentationError, match="no label image for 'z.png'"):
        seg2("z.png", image)
    with pytest.raises(SegmentationError, match="label folder not found"):
        build_segmenter(SegmentationConfig(provider="labels", labels_dir=str(tmp_path / "nope")))


def test_noisy_provider_is_seeded(scene):
    name = scene["names"][1]
    gt, image = scene["gt"][name], np.zeros((96, 128, 3), np.float32)

    def noisy(**kw) -> np.ndarray:
        return build_segmenter(SegmentationConfig(provider="noisy", **kw), label_dir=scene["labels"])(name, image)

    a = noisy(noise_seed=3, noise_drop_prob=0.5, noise_confuse_prob=0.5, noise_dilate=2)
    b = noisy(noise_seed=3, noise_drop_prob=0.5, noise_confuse_prob=0.5, noise_dilate=2)
    np.testing.assert_array_equal(a, b)
    draws = {noisy(noise_seed=s, noise_drop_prob=0.5, noise_confuse_prob=0.5).tobytes() for s in range(8)}
    assert len(draws) > 1  # different seeds, different masks
    np.testing.assert_array_equal(noisy(), gt)  # no noise -> ground truth
    dropped = noisy(noise_drop_prob=1.0)
    assert not np.isin(dropped, [PERSON, CAR, BUS]).any() and (dropped[gt == SKY] == SKY).all()
    grown, shrunk = noisy(noise_dilate=3), noisy(noise_dilate=-3)
    assert (grown == CAR).sum() > (gt == CAR).sum() > (shrunk == CAR).sum() > 0
    assert ((gt == CAR) <= (grown == CAR)).all() and ((shrunk == CAR) <= (gt == CAR)).all()
    confused = noisy(noise_confuse_prob=1.0, noise_seed=1)
    assert not (confused[gt == PERSON] == PERSON).any()  # every instance got another class


def _tiny_segformer(path: Path, id2label: dict | None = None, num_labels: int = 19) -> Path:
    import torch
    from transformers import SegformerConfig, SegformerForSemanticSegmentation

    torch.manual_seed(0)
    conf = SegformerConfig(
        num_encoder_blocks=2,
        depths=[1, 1],
        sr_ratios=[2, 1],
        hidden_sizes=[8, 16],
        patch_sizes=[7, 3],
        strides=[4, 2],
        num_attention_heads=[1, 1],
        mlp_ratios=[2, 2],
        decoder_hidden_size=16,
        num_labels=num_labels,
        id2label=id2label,
        label2id={v: k for k, v in (id2label or {}).items()} or None,
    )
    SegformerForSemanticSegmentation(conf).save_pretrained(path)
    return path


def test_segformer_provider_local_checkpoint(tmp_path):
    names = {i: cs.label_by_train_id(i).name for i in range(19)}
    ckpt = _tiny_segformer(tmp_path / "segformer", names)
    seg = build_segmenter(SegmentationConfig(provider="segformer", checkpoint=str(ckpt), resize_max=64))
    image = np.random.default_rng(0).random((50, 90, 3), dtype=np.float32)
    out = seg("a.png", image)
    assert out.shape == (50, 90) and out.dtype == np.uint8
    trained = {cs.label_by_train_id(i).id for i in range(19)}
    assert set(np.unique(out).tolist()) <= trained
    with pytest.raises(SegmentationError, match="checkpoint folder not found"):
        build_segmenter(SegmentationConfig(provider="segformer", checkpoint=str(tmp_path / "missing")))
    odd = _tiny_segformer(tmp_path / "odd", num_labels=5)
    with pytest.raises(SegmentationError, match="5 classes that are not Cityscapes classes"):
        build_segmenter(SegmentationConfig(provider="segformer", checkpoint=str(odd)))
    mapping = tmp_path / "map.yaml"
    mapping.write_text("0: road\n1: car\n2: person\n3: sky\n")
    with pytest.raises(SegmentationError, match=r"unmapped indices \[4\]"):
        build_segmenter(SegmentationConfig(provider="segformer", checkpoint=str(odd), class_mapping=str(mapping)))
    mapping.write_text("0: road\n1: car\n2: person\n3: sky\n4: building\n")
    seg5 = build_segmenter(SegmentationConfig(provider="segformer", checkpoint=str(odd), class_mapping=str(mapping)))
    assert set(np.unique(seg5("a.png", image)).tolist()) <= {7, 26, 24, 23, 11}


def _tiny_onnx(path: Path, classes: int, fixed: tuple[int, int] | None = None) -> Path:
    """1×1 convolution + 2× average pooling: 1×3×H×W -> 1×C×H/2×W/2, random weights."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(0)
    weight = numpy_helper.from_array(rng.normal(size=(classes, 3, 1, 1)).astype(np.float32), "w")
    bias = numpy_helper.from_array(rng.normal(size=classes).astype(np.float32), "b")
    h, w = fixed if fixed else ("H", "W")
    graph = helper.make_graph(
        [
            helper.make_node("Conv", ["pixels", "w", "b"], ["c"]),
            helper.make_node("AveragePool", ["c"], ["logits"], kernel_shape=[2, 2], strides=[2, 2]),
        ],
        "tiny_seg",
        [helper.make_tensor_value_info("pixels", TensorProto.FLOAT, [1, 3, h, w])],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [1, classes, None, None])],
        initializer=[weight, bias],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, path)
    return path


def test_onnx_provider_with_class_mapping(tmp_path):
    model = _tiny_onnx(tmp_path / "seg.onnx", 3)
    mapping = tmp_path / "classes.json"
    mapping.write_text(json.dumps(["building", "car", {"train_id": 11}]))
    np.testing.assert_array_equal(read_class_mapping(mapping, 3), [11, 26, 24])
    image = np.random.default_rng(1).random((41, 60, 3), dtype=np.float32)
    seg = build_segmenter(SegmentationConfig(provider="onnx", checkpoint=str(model), class_mapping=str(mapping)))
    out = seg("a.png", image)
    assert out.shape == (41, 60) and set(np.unique(out).tolist()) <= {11, 26, 24}
    fixed = _tiny_onnx(tmp_path / "fixed.onnx", 3, fixed=(32, 48))  # fixed input size: image resized to it
    out = build_segmenter(SegmentationConfig(provider="onnx", checkpoint=str(fixed), class_mapping=str(mapping)))(
        "a.png", image
    )
    assert out.shape == (41, 60)
    mapping.write_text(json.dumps(["building", "cat", "car"]))
    with pytest.raises(SegmentationError, match="index 1: unknown Cityscapes class 'cat'"):
        build_segmenter(SegmentationConfig(provider="onnx", checkpoint=str(model), class_mapping=str(mapping)))
    mapping.write_text(json.dumps(["building", "car"]))
    with pytest.raises(SegmentationError, match=r"3 outputs: unmapped indices \[2\]"):
        build_segmenter(SegmentationConfig(provider="onnx", checkpoint=str(model), class_mapping=str(mapping)))
    with pytest.raises(SegmentationError, match="onnx model file not found"):
        build_segmenter(
            SegmentationConfig(provider="onnx", checkpoint=str(tmp_path / "x.onnx"), class_mapping=str(mapping))
        )
    with pytest.raises(SegmentationError, match="class mapping file not found"):
        build_segmenter(
            SegmentationConfig(provider="onnx", checkpoint=str(model), class_mapping=str(tmp_path / "none.yaml"))
        )


# -- masks file, masking, filtering ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def masks_file(scene, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("masks") / "masks.h5"
    cmd = [
        sys.executable,
        "-m",
        "semloc.cli",
        "-q",
        "segment",
        "--images",
        str(scene["images"]),
        "--output",
        str(out),
        "--provider",
        "labels",
        "--labels",
        str(scene["labels"]),
        "--group",
        "buildings=building",
    ]
    subprocess.run(cmd, check=True)
    return out


def test_segment_cli_writes_full_resolution_group_masks(scene, masks_file):
    with h5py.File(masks_file, "r") as fh:
        for name in scene["names"]:
            assert sorted(fh[name]) == ["buildings", "human", "nature", "sky", "vehicle"]
            vehicle = fh[name]["vehicle"]
            assert vehicle.shape == (96, 128) and vehicle.dtype == np.uint8 and vehicle.compression == "gzip"
            np.testing.assert_array_equal(vehicle[()], np.isin(scene["gt"][name], [CAR, BUS]))
            np.testing.assert_array_equal(fh[name]["human"][()], scene["gt"][name] == PERSON)
    info = read_attrs(masks_file)["semloc_masks"]
    assert info["provider"] == "labels" and info["groups"]["buildings"] == ["building"]
    with MaskReader(masks_file) as reader:
        with pytest.raises(MaskError, match="group 'poles' of image 'seq/img0.jpg' is not in"):
            reader.mask("seq/img0.jpg", "poles")
    # resumable: a second run with the same settings skips every image and leaves the file intact
    seg = build_segmenter(SegmentationConfig(provider="labels"), label_dir=scene["labels"])
    before = masks_file.stat().st_mtime_ns
    write_masks(scene["images"], seg, masks_file, groups=cs.resolve_groups({"buildings": ["building"]}))
    assert masks_file.stat().st_mtime_ns == before


def test_masking_transform_blacks_out_groups(scene, masks_file):
    name = scene["names"][0]
    image = np.random.default_rng(0).random((96, 128, 3), dtype=np.float32) + 0.1
    out = MaskImages(masks_file, ["human", "sky"])(name, image)
    masked = np.isin(scene["gt"][name], [PERSON, SKY])
    assert (out[masked] == 0).all() and np.array_equal(out[~masked], image[~masked])
    assert MaskImages(masks_file, ["human"], names=["other.png"])(name, image) is image
    with pytest.raises(ValueError, match="must be made from the same images"):
        MaskImages(masks_file, ["human"])(name, image[:50])


@pytest.fixture(scope="module")
def sift_features(scene, tmp_path_factory) -> Path:
    conf = ExtractorConfig(model="sift", max_keypoints=300, resize_max=1600, grayscale=True, remove_borders=0)
    return extract(scene["images"], conf, tmp_path_factory.mktemp("feats") / "sift.h5")


def test_filter_features_drop_and_weight(scene, masks_file, sift_features, tmp_path):
    query = scene["names"][:2]
    dropped = filter_features(sift_features, masks_file, FilterConfig(side="query"), query, tmp_path / "drop.h5")
    weighted = filter_features(
        sift_features, masks_file, FilterConfig(side="query", mode="weight", weight=0.25), query, tmp_path / "weight.h5"
    )
    assert read_attrs(dropped)["semloc_features"] == read_attrs(sift_features)["semloc_features"]
    total_dyn = 0
    for name in scene["names"]:
        orig = read_features(sift_features, name)
        gt_dyn = np.isin(scene["gt"][name], [PERSON, CAR, BUS])
        rows = np.floor(orig.keypoints[:, 1] + 0.5).astype(int)
        cols = np.floor(orig.keypoints[:, 0] + 0.5).astype(int)
        dyn = gt_dyn[rows, cols]
        kept = read_features(dropped, name)
        with h5py.File(weighted, "r") as fh:
            has_weights = "weights" in fh[name]
            weights = fh[name]["weights"][()] if has_weights else None
        if name in query:
            total_dyn += int(dyn.sum())
            np.testing.assert_array_equal(kept.keypoints, orig.keypoints[~dyn])
            np.testing.assert_array_equal(kept.descriptors, orig.descriptors[~dyn])
            np.testing.assert_array_equal(weights, np.where(dyn, 0.25, 1.0))
            assert len(read_features(weighted, name)) == len(orig)
        else:  # not a query: copied unchanged
            np.testing.assert_array_equal(kept.keypoints, orig.keypoints)
            assert not has_weights
    assert total_dyn > 5  # the scene really has keypoints on the car / person / bus
    with pytest.raises(KeyError, match="not in features file"):
        filter_features(sift_features, masks_file, FilterConfig(side="query"), ["nope.png"], tmp_path / "x.h5")


def test_subsample_and_statistics(scene, masks_file, sift_features, tmp_path):
    labels = dynamic_labels(sift_features, masks_file, ["human", "vehicle"])
    a = subsample_features(sift_features, labels, 0.5, 0.0, seed=7, names=None, output=tmp_path / "a.h5")
    b = subsample_features(sift_features, masks_file, 0.5, 0.0, seed=7, names=None, output=tmp_path / "b.h5")
    c = subsample_features(sift_features, labels, 0.5, 1.0, seed=8, names=None, output=tmp_path / "c.h5")
    for name in scene["names"]:
        dyn = labels[name]
        ka, kb = read_features(a, name), read_features(b, name)
        np.testing.assert_array_equal(ka.keypoints, kb.keypoints)  # same seed, same subset
        assert len(ka) == round(0.5 * (~dyn).sum())
        with h5py.File(a, "r") as fh:
            assert not fh[name]["dynamic"][()].any()
        with h5py.File(c, "r") as fh:
            assert fh[name]["dynamic"][()].sum() == dyn.sum()
    assert read_attrs(a)["semloc_filter"]["seed"] == 7
    stats = keypoint_statistics(sift_features, masks_file, ["human", "vehicle"])
    n_total = sum(len(read_features(sift_features, n)) for n in scene["names"])
    n_dyn = sum(int(v.sum()) for v in labels.values())
    assert (stats.images, stats.total, stats.dynamic, stats.static) == (3, n_total, n_dyn, n_total - n_dyn)
    assert stats.major_group == "vehicle" and stats.max_keypoints == 300
    assert abs(stats.utilisation - 100 * n_total / 900) < 1e-9
    table = format_stats_table({"all": stats})
    assert "Major dynamic group of classes | vehicle" in table and f"{n_total:,}" in table


def test_noisy_provider_drops_whole_instances(tmp_path):
    """Two touching cars are one connected component but two instances: with the instance map a
    drop removes exactly one of them for some seed."""
    (tmp_path / "labels").mkdir()
    (tmp_path / "instances").mkdir()
    lab = np.full((40, 60), ROAD, np.uint8)
    lab[10:30, 10:30] = CAR
    lab[10:30, 30:50] = CAR
    inst = np.zeros((40, 60), np.uint16)
    inst[10:30, 10:30], inst[10:30, 30:50] = 3, 7
    Image.fromarray(lab).save(tmp_path / "labels" / "a.png")
    Image.fromarray(inst).save(tmp_path / "instances" / "a.png")
    image = np.zeros((40, 60, 3), np.float32)
    seg = lambda s: build_segmenter(  # noqa: E731
        SegmentationConfig(provider="noisy", labels_dir=str(tmp_path / "labels"), noise_seed=s, noise_drop_prob=0.5)
    )
    assert seg(0).instance_dir == tmp_path / "instances"
    car_pixels = {int((seg(s)("a.png", image) == CAR).sum()) for s in range(12)}
    assert car_pixels == {0, 400, 800}  # none, one or both instances dropped, never a partial car


def test_reference_point_weights_take_the_smallest_observation(scene, masks_file, sift_features, tmp_path):
    from semloc.semantics.filtering import reference_point_weights

    refs = scene["names"][:2]
    weighted = filter_features(
        sift_features, masks_file, FilterConfig(side="reference", mode="weight", weight=0.2), refs, tmp_path / "w.h5"
    )
    n0, n1 = (len(read_features(sift_features, n)) for n in refs)

    class Model:  # the two reference images observe 3D points 0..9; point 0 is seen by both
        ids = {refs[0]: np.r_[np.arange(10), np.full(n0 - 10, -1)], refs[1]: np.r_[[0], np.full(n1 - 1, -1)]}

        def __contains__(self, name):
            return name in self.ids

        def point_ids(self, name):
            return self.ids[name]

    with h5py.File(weighted, "r") as fh:
        w0, w1 = fh[refs[0]]["weights"][()], fh[refs[1]]["weights"][()]
    got = reference_point_weights(Model(), weighted, refs)
    assert set(got) == set(range(10))
    assert got[0] == pytest.approx(min(w0[0], w1[0]))
    assert all(got[k] == pytest.approx(w0[k]) for k in range(1, 10))
