"""Feature fusion (semloc.localization.fusion): two families' correspondences in one PnP, on a generated scene.

The scene of test_localization (six references triangulated from known poses, 500 points): a query
sees the points through two "families" of keypoints, each too few to localize alone. The real
maps (SIFT + XFeat on the Lund photos) are in test_ownplace.
"""

from __future__ import annotations

import numpy as np
import pytest

from semloc.geometry import Camera, pose_error, project
from semloc.localization import LocalizationConfig, localize_query
from semloc.localization.core import LocalizationInputError
from semloc.localization.fusion import Family, StackedModel, family_inliers, localize_fused, stacked_keypoints
from semloc.localization.model import NO_POINT, ReferenceModel
from test_localization import _query_pose
from test_localization import model as model  # noqa: F401  (the module-scoped scene fixture)

CAMERA = Camera.pinhole(500.0, 500.0, 320.0, 240.0, 640, 480)


def _family(scene, ref_model, ids, refs, seed: int):
    """Keypoints of the true points ``ids`` seen from the query pose and their matches to ``refs``."""
    rng = np.random.default_rng(seed)
    uv, _ = project(CAMERA, _query_pose(), scene["points"])
    kp = uv[ids] + rng.normal(0, 0.5, (len(ids), 2))
    ref_kp = {n: {int(pid): k for k, pid in enumerate(obs)} for n, (obs, _) in scene["observations"].items()}
    matches = {
        r: np.array([(i, ref_kp[r][int(p)]) for i, p in enumerate(ids) if int(p) in ref_kp[r]], np.int64).reshape(-1, 2)
        for r in refs
    }
    return kp, matches


def _usable(scene, ref_model, refs) -> list[int]:
    """True point ids visible from the query that a reference keypoint with a 3D point observes."""
    uv, depth = project(CAMERA, _query_pose(), scene["points"])
    vis = np.flatnonzero((depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < 639) & (uv[:, 1] >= 0) & (uv[:, 1] < 479))
    out = []
    for pid in vis:
        for r in refs:
            obs = scene["observations"][r][0]
            hit = np.flatnonzero(obs == pid)
            if len(hit) and ref_model.point_ids(r)[hit[0]] != NO_POINT:
                out.append(int(pid))
                break
    return out


def test_two_families_localize_where_neither_alone_has_enough(model):  # noqa: F811
    conf = LocalizationConfig()
    ref_model = ReferenceModel(model["model"])
    refs = sorted(model["observations"])[:4]
    usable = _usable(model, ref_model, refs)
    n = conf.min_inliers - 3  # each family alone is below min_inliers, together above it
    assert len(usable) >= 2 * n
    kp_a, m_a = _family(model, ref_model, usable[:n], refs, seed=0)
    kp_b, m_b = _family(model, ref_model, usable[n : 2 * n], refs, seed=1)
    for kp, m in ((kp_a, m_a), (kp_b, m_b)):
        alone = localize_query(kp, CAMERA, m, ref_model, conf, name="q.png")
        assert alone.result.fallback and "< min_inliers" in alone.result.reason, alone.result.reason
    families = [Family("a", kp_a, m_a, ref_model), Family("b", kp_b, m_b, ref_model)]
    fused = localize_fused(families, CAMERA, conf, name="q.png", retrieved=refs)
    res = fused.result
    assert not res.fallback, res.reason
    counts = family_inliers(fused, families)
    assert counts["a"] >= n - 1 and counts["b"] >= n - 1 and sum(counts.values()) == res.num_inliers
    dt, dr = pose_error(res.pose, _query_pose())
    assert dt < 0.1 and dr < 0.5, (dt, dr)
    # the stacked inliers point at the right keypoints: family b's come after family a's
    assert stacked_keypoints(families).shape == (2 * n, 2)
    assert (np.asarray(fused.inliers.keypoint) >= n).sum() == counts["b"]


def test_one_family_is_exactly_localize_query(model):  # noqa: F811
    conf = LocalizationConfig()
    ref_model = ReferenceModel(model["model"])
    refs = sorted(model["observations"])[:4]
    kp, m = _family(model, ref_model, _usable(model, ref_model, refs)[:60], refs, seed=3)
    plain = localize_query(kp, CAMERA, m, ref_model, conf, name="q.png", seed=5)
    fused = localize_fused([Family("a", kp, m, ref_model)], CAMERA, conf, name="q.png", retrieved=refs, seed=5)
    assert fused.result.qvec == plain.result.qvec and fused.result.tvec == plain.result.tvec
    assert fused.result.num_inliers == plain.result.num_inliers > 40
    assert np.array_equal(fused.inliers.keypoint, plain.inliers.keypoint)


def test_stacked_model_offsets_keypoints_and_points(model):  # noqa: F811
    ref_model = ReferenceModel(model["model"])
    other = ReferenceModel(model["model"])
    stack = StackedModel([ref_model, other])
    ref = sorted(model["observations"])[0]
    ids = ref_model.point_ids(ref)
    both = stack.point_ids(ref)
    off = stack.point_offsets[1]
    assert off == ref_model.max_point_id() + 1
    assert len(both) == 2 * len(ids) and np.array_equal(both[: len(ids)], ids)
    second = both[len(ids) :]
    assert np.array_equal(second == NO_POINT, ids == NO_POINT) and np.array_equal(
        second[ids != NO_POINT] - off, ids[ids != NO_POINT]
    )
    seen = both[both != NO_POINT]
    assert np.allclose(stack.xyz(seen), np.concatenate([ref_model.xyz(ids[ids != NO_POINT])] * 2))
    assert set(stack.family_of(seen)) == {0, 1} and stack.pose(ref).t.tolist() == ref_model.pose(ref).t.tolist()


def test_a_match_past_a_familys_keypoints_names_the_family(model):  # noqa: F811
    ref_model = ReferenceModel(model["model"])
    refs = sorted(model["observations"])[:2]
    kp, m = _family(model, ref_model, _usable(model, ref_model, refs)[:30], refs, seed=0)
    bad = {r: v.copy() for r, v in m.items()}
    bad[refs[0]][0, 0] = len(kp) + 7
    families = [Family("aliked", kp, m, ref_model), Family("sift", kp, bad, ref_model)]
    with pytest.raises(LocalizationInputError, match=r"^sift matches of \(q\.png, .*\) index keypoints"):
        localize_fused(families, CAMERA, LocalizationConfig(), name="q.png", retrieved=refs)
