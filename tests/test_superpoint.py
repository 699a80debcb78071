"""SuperPoint network, checkpoint loader and extractor (random weights in the public format)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from semloc.features.base import ExtractorConfig
from semloc.features.superpoint import (
    CheckpointError,
    SuperPoint,
    SuperPointNet,
    expected_keys,
    heatmap_keypoints,
    load_superpoint,
    sample_descriptors,
)
from semloc.testing import homography_pair

PUBLIC_KEYS = [
    f"{layer}.{p}"
    for layer in [
        "conv1a",
        "conv1b",
        "conv2a",
        "conv2b",
        "conv3a",
        "conv3b",
        "conv4a",
        "conv4b",
        "convPa",
        "convPb",
        "convDa",
        "convDb",
    ]
    for p in ("weight", "bias")
]


@pytest.fixture(scope="module")
def random_checkpoint(tmp_path_factory):
    """Random weights saved the way the public superpoint_v1.pth is: a bare float32 state dict."""
    torch.manual_seed(0)
    state = SuperPointNet().state_dict()
    path = tmp_path_factory.mktemp("sp") / "superpoint_random.pth"
    torch.save(state, path)
    return path, state


def _conf(path, **kw) -> ExtractorConfig:
    base = dict(
        model="superpoint",
        weights=str(path),
        grayscale=True,
        max_keypoints=300,
        resize_max=320,
        nms_radius=3,
        remove_borders=4,
    )
    base.update(kw)
    return ExtractorConfig(**base)


def test_state_dict_uses_public_key_names():
    net = SuperPointNet()
    assert list(net.state_dict()) == PUBLIC_KEYS == expected_keys()
    shapes = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    assert shapes["conv1a.weight"] == (64, 1, 3, 3)
    assert shapes["conv3a.weight"] == (128, 64, 3, 3)
    assert shapes["convPb.weight"] == (65, 256, 1, 1)
    assert shapes["convDb.weight"] == (256, 256, 1, 1)
    assert list(SuperPointNet(descriptor=False).state_dict()) == expected_keys(descriptor=False)


def test_network_output_shapes():
    net = SuperPointNet().eval()
    with torch.inference_mode():
        out = net(torch.rand(2, 1, 48, 64))
    assert out["logits"].shape == (2, 65, 6, 8)
    assert out["heatmap"].shape == (2, 48, 64)
    assert out["descriptors"].shape == (2, 256, 6, 8)
    assert torch.allclose(out["descriptors"].norm(dim=1), torch.ones(2, 6, 8), atol=1e-5)
    assert float(out["heatmap"].min()) >= 0 and float(out["heatmap"].max()) <= 1


def test_extractor_loads_public_format_and_returns_original_pixels(random_checkpoint):
    path, _ = random_checkpoint
    img, _, _ = homography_pair("astronaut", seed=0, size=(400, 300))
    ext = SuperPoint(_conf(path))
    feats = ext(img)
    assert feats.image_size == (400, 300)
    assert 0 < len(feats) <= 300
    assert feats.descriptors.shape == (len(feats), 256)
    np.testing.assert_allclose(np.linalg.norm(feats.descriptors, axis=1), 1.0, atol=1e-4)
    assert (
        np.all(feats.keypoints >= 0) and np.all(feats.keypoints[:, 0] <= 399) and np.all(feats.keypoints[:, 1] <= 299)
    )
    assert np.all(np.diff(feats.scores) <= 1e-7)  # best first
    assert ext.info()["family"] == "superpoint" and ext.info()["descriptor_dim"] == 256


def test_half_and_wrapped_checkpoints_load(random_checkpoint, tmp_path):
    _, state = random_checkpoint
    half = tmp_path / "half.pth"
    torch.save({k: v.half() for k, v in state.items()}, half)
    wrapped = tmp_path / "wrapped.pth"
    torch.save({"state_dict": {"module." + k: v for k, v in state.items()}, "epoch": 3}, wrapped)
    for path in (half, wrapped):
        net = load_superpoint(path)
        assert net.has_descriptor
        for k, v in net.state_dict().items():
            torch.testing.assert_close(v, state[k].half().float() if path == half else state[k])


def test_missing_checkpoint_names_file(tmp_path):
    missing = tmp_path / "nope.pth"
    with pytest.raises(CheckpointError, match="nope.pth"):
        SuperPoint(_conf(missing))


def test_mismatched_checkpoints_name_file_and_keys(random_checkpoint, tmp_path):
    _, state = random_checkpoint
    no_desc = tmp_path / "magicpoint.pth"
    torch.save({k: v for k, v in state.items() if not k.startswith("convD")}, no_desc)
    with pytest.raises(CheckpointError, match=r"magicpoint\.pth.*missing keys: convDa\.weight"):
        SuperPoint(_conf(no_desc))
    bad_shape = tmp_path / "bad_shape.pth"
    torch.save({**state, "convPb.weight": torch.zeros(64, 256, 1, 1)}, bad_shape)
    with pytest.raises(CheckpointError, match=r"bad_shape\.pth.*convPb\.weight \(64, 256, 1, 1\)"):
        load_superpoint(bad_shape)
    extra = tmp_path / "extra.pth"
    torch.save({**state, "bn1.running_mean": torch.zeros(64)}, extra)
    with pytest.raises(CheckpointError, match=r"extra\.pth.*unexpected keys: bn1\.running_mean"):
        load_superpoint(extra)
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="garbage.pth"):
        load_superpoint(garbage)


def test_weights_or_variant_required():
    with pytest.raises(CheckpointError, match="needs weights"):
        SuperPoint(ExtractorConfig(model="superpoint"))
    with pytest.raises(CheckpointError, match="unknown SuperPoint variant 'nosuch'"):
        SuperPoint(ExtractorConfig(model="superpoint", variant="nosuch"))


def test_descriptor_sampling_at_cell_centres_returns_cell_descriptors():
    torch.manual_seed(1)
    dense = torch.nn.functional.normalize(torch.randn(16, 3, 4), dim=0)
    ij = torch.tensor([[0, 0], [2, 1], [1, 3]])
    xy = torch.stack([8 * ij[:, 1] + 3.5, 8 * ij[:, 0] + 3.5], -1).float()
    out = sample_descriptors(dense, xy)
    torch.testing.assert_close(out, dense[:, ij[:, 0], ij[:, 1]].T)


def test_heatmap_keypoints_nms_threshold_border():
    torch.manual_seed(2)
    heat = torch.rand(40, 50)
    xy, scores = heatmap_keypoints(heat, threshold=0.5, nms_radius=3, border=4)
    assert len(xy) > 5 and bool((scores > 0.5).all())
    assert bool((xy >= 4).all()) and bool((xy[:, 0] <= 45).all()) and bool((xy[:, 1] <= 35).all())
    d = (xy[:, None] - xy[None]).abs().max(-1).values + torch.eye(len(xy)) * 100
    assert float(d.min()) > 3  # no two maxima within the NMS window
    for (x, y), s in zip(xy.long(), scores):
        window = heat[max(0, y - 3) : y + 4, max(0, x - 3) : x + 4]
        assert float(window.max()) == float(s)


@pytest.mark.parametrize("variant", ["semloc", "semloc-masked", "semloc-pseudo-filtered"])
def test_packaged_semloc_weights_match_a_homography_pair(variant):
    """The shipped, CPU-trained models load by variant name and give correct matches."""
    from semloc.matching.nn import nearest_neighbours
    from semloc.testing import match_precision

    ext = SuperPoint(
        ExtractorConfig(
            model="superpoint",
            variant=variant,
            grayscale=True,
            max_keypoints=512,
            resize_max=640,
            nms_radius=3,
            detection_threshold=0.001,
        )
    )
    img0, img1, H = homography_pair("astronaut", seed=0)
    f0, f1 = ext(img0), ext(img1)
    assert len(f0) > 100 and len(f1) > 100
    m0, _ = nearest_neighbours(f0.descriptors, f1.descriptors, mutual=True, distance_threshold=0.7)
    idx = np.flatnonzero(m0 >= 0)
    assert len(idx) > 50
    assert match_precision(f0.keypoints, f1.keypoints, np.stack([idx, m0[idx]], -1), H) > 0.6  # measured 0.70-0.88
