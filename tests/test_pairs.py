"""Pair generation from poses (k nearest within a viewing-angle limit), covisibility, exhaustive."""

from __future__ import annotations

import numpy as np
import pytest

from semloc.datasets.base import ImageRecord
from semloc.geometry import Camera, Pose
from semloc.io.pairs import read_pairs
from semloc.pairs import PairsConfig, make_pairs, pairs_exhaustive, pairs_from_covisibility, query_pairs_from_poses
from semloc.pairs.generate import nearest_by_pose

CAM = Camera.pinhole(100, 100, 50, 50, 100, 100)


def _yaw_pose(center, yaw_deg: float) -> Pose:
    """Camera looking along world +y rotated by ``yaw`` about the world z axis (z up)."""
    a = np.radians(yaw_deg)
    forward = np.array([-np.sin(a), np.cos(a), 0.0])
    x = np.cross(forward, [0.0, 0.0, 1.0])
    y = np.cross(forward, x)
    return Pose.from_center(np.stack([x, y, forward]), np.asarray(center, float))


def test_nearest_respects_distance_order_and_angle_limit():
    refs = [
        ImageRecord("a.png", CAM, _yaw_pose([0, 0, 0], 0)),
        ImageRecord("b.png", CAM, _yaw_pose([1, 0, 0], 10)),
        ImageRecord("c.png", CAM, _yaw_pose([0.5, 0, 0], 90)),  # closest to a but looks sideways
        ImageRecord("d.png", CAM, _yaw_pose([3, 0, 0], -20)),
    ]
    pairs = nearest_by_pose(refs[:1], refs, num_pairs=2, max_angle=30)
    assert pairs == [("a.png", "b.png"), ("a.png", "d.png")]
    assert nearest_by_pose(refs[:1], refs, num_pairs=1, max_angle=0) == [("a.png", "c.png")]
    assert nearest_by_pose(refs[:1], refs, num_pairs=5, max_angle=30, max_distance=2) == [("a.png", "b.png")]


def test_reference_and_query_pairs_files(tmp_path):
    refs = [ImageRecord(f"db/{i}.png", CAM, _yaw_pose([i, 0, 0], 0)) for i in range(6)]
    path = make_pairs(refs, PairsConfig(num_pairs=2), tmp_path / "ref.txt")
    pairs = read_pairs(path)
    assert len(pairs) == 12 and all(a != b for a, b in pairs)
    assert ("db/0.png", "db/1.png") in pairs and ("db/0.png", "db/2.png") in pairs
    q = [ImageRecord("q/0.png", CAM, _yaw_pose([2.2, 0, 0], 5))]
    assert read_pairs(query_pairs_from_poses(q, refs, tmp_path / "q.txt", num_pairs=1)) == [("q/0.png", "db/2.png")]
    exhaustive = read_pairs(pairs_exhaustive([r.name for r in refs], tmp_path / "ex.txt"))
    assert len(exhaustive) == 15
    assert len(read_pairs(pairs_exhaustive(["q/0.png"], tmp_path / "qx.txt", [r.name for r in refs]))) == 6


def test_pairs_from_poses_need_poses(tmp_path):
    with pytest.raises(ValueError, match="pose"):
        make_pairs([ImageRecord("x.png", CAM, None)], PairsConfig(), tmp_path / "p.txt")
    with pytest.raises(ValueError, match="model"):
        make_pairs([], PairsConfig(method="covisibility"), tmp_path / "p.txt")


def test_covisibility_pairs_from_a_model(tmp_path):
    from semloc.reconstruction import MappingConfig, triangulate
    from test_reconstruction import synthetic_scene

    scene = synthetic_scene(tmp_path, num_images=5, num_points=300, seed=3)
    model = triangulate(
        scene["records"], tmp_path, scene["features"], scene["matches"], scene["pairs"], MappingConfig(), tmp_path / "m"
    )
    pairs = read_pairs(pairs_from_covisibility(model, tmp_path / "covis.txt", num_pairs=2))
    names = sorted(r.name for r in scene["records"])
    assert len(pairs) == 2 * len(names)
    assert {a for a, _ in pairs} == set(names)


def _crossing() -> list[ImageRecord]:
    """Two routes through one place: a/ drives along x facing +y, b/ along y facing +x, 90° apart."""
    a = [ImageRecord(f"a/{i}.png", CAM, _yaw_pose([2.0 * i, 0, 0], 0)) for i in range(4)]
    b = [ImageRecord(f"b/{i}.png", CAM, _yaw_pose([-6, 10 + 2.0 * i, 0], -90)) for i in range(4)]
    return a + b


def test_cross_route_pairs_join_the_routes_the_nearest_cameras_never_pair(tmp_path):
    from semloc.pairs.generate import frustum_overlap

    refs = _crossing()
    plain = read_pairs(make_pairs(refs, PairsConfig(num_pairs=2), tmp_path / "plain.txt"))
    assert all(a[0] == b[0] for a, b in plain)  # the 30° limit keeps each route to itself
    conf = PairsConfig(num_pairs=2, cross_route=2, min_overlap=0.3)
    pairs = read_pairs(make_pairs(refs, conf, tmp_path / "cross.txt"))
    assert pairs[: len(plain)] == plain  # the nearest-camera pairs first, unchanged
    extra = pairs[len(plain) :]
    overlap = frustum_overlap(refs)
    index = {r.name: i for i, r in enumerate(refs)}
    assert extra and all(a[0] != b[0] for a, b in extra)  # only across the routes (90° apart)
    assert all(overlap[index[a], index[b]] >= 0.3 for a, b in extra)
    assert len({frozenset(p) for p in pairs}) == len({frozenset(p) for p in plain}) + len(extra)  # none twice
    firsts = [a for a, _ in extra]
    assert max(firsts.count(n) for n in set(firsts)) <= 2
    # a/0 overlaps b/1 (0.38) and b/2 (0.36) most: its two, most overlapping first
    assert [b for a, b in extra if a == "a/0.png"] == ["b/1.png", "b/2.png"]
    none = PairsConfig(num_pairs=2, cross_route=2, min_overlap=0.9)
    assert read_pairs(make_pairs(refs, none, tmp_path / "none.txt")) == plain


@pytest.mark.parametrize(
    "keys, message",
    [
        ({"cross_route": -1}, "cross_route must be >= 0"),
        ({"cross_route": 2, "method": "frustum"}, "adds to the poses method"),
        ({"cross_route": 2, "max_angle": 0}, "needs max_angle > 0"),
    ],
)
def test_cross_route_settings_are_checked(keys, message):
    with pytest.raises(ValueError, match=message):
        PairsConfig(**keys)


def test_cross_route_off_keeps_the_reference_pairs_key():
    """Off (0), the stage key and the run's identity are the ones from before the option existed, so
    finished maps and runs stay valid; on, it is part of both."""
    from semloc.config import load_config
    from semloc.pipeline.config import PipelineConfig
    from semloc.pipeline.stages import STAGES

    spec = next(s for s in STAGES if s.name == "reference_pairs")
    off = spec.config(load_config(PipelineConfig, {}))
    on = spec.config(load_config(PipelineConfig, {}, ["reference_pairs.cross_route=3"]))
    assert "cross_route" not in off and on["cross_route"] == 3
    assert {k: v for k, v in on.items() if k != "cross_route"} == off
    # the run folder's name too (runs/<hash of this and the stage keys>)
    from semloc.pipeline.run import run_identity

    assert "cross_route" not in run_identity(load_config(PipelineConfig, {}))["reference_pairs"]
    assert (
        run_identity(load_config(PipelineConfig, {}, ["reference_pairs.cross_route=3"]))["reference_pairs"][
            "cross_route"
        ]
        == 3
    )
