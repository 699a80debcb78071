"""Several feature families' 2D–3D correspondences in one PnP (feature fusion), in memory.

Two maps of the same reference images and poses, each triangulated with its own features (say
ALIKED + LightGlue and SIFT + nearest neighbours), see the same world: their 3D points share one
frame. A query's correspondences through both can then go into one PnP-RANSAC, so that a night
photo where one family finds 20 good matches and the other 25 is solved from 45::

    from semloc.localization.fusion import Family, localize_fused
    located = localize_fused(
        [Family("aliked", kp_a, matches_a, model_a), Family("sift", kp_s, matches_s, model_s)],
        camera, conf, name="q.jpg", retrieved=["ref1.jpg", "ref2.jpg"],
    )
    located.result.num_inliers, family_inliers(located, families)

The families are stacked into one query (keypoints of family 0, then family 1, ...) and one model
(:class:`StackedModel`: for each reference image its keypoints of family 0, then family 1, ...; the
3D point ids of family f offset past those of the families before it), and :func:`localize_query`
runs on the stack unchanged — progressive matching, covisibility clusters, the uncertainty rule and
the seed work as for one family. With a single family the result is exactly
:func:`localize_query`'s.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from semloc.geometry import Camera, Pose
from semloc.io.features import Features
from semloc.localization.config import LocalizationConfig
from semloc.localization.core import (
    LocalizationInputError,
    LocalizedQuery,
    MatchFn,
    PairMatches,
    as_match_fn,
    localize_query,
)
from semloc.localization.model import NO_POINT, ReferenceModel


@dataclass
class Family:
    """One feature family of a query: its keypoints, its matches to the retrieved references (or a
    match function) and the model triangulated with that family's reference features."""

    name: str
    keypoints: Features | np.ndarray
    matches: PairMatches | MatchFn
    model: ReferenceModel
    weights: np.ndarray | None = None  # per-keypoint weights for weighted RANSAC (uniform if None)
    cascade: PairMatches | MatchFn | None = None  # the cheap matcher's matches (localization.cascade)

    @property
    def points(self) -> np.ndarray:
        kp = self.keypoints.keypoints if isinstance(self.keypoints, Features) else self.keypoints
        return np.asarray(kp, np.float64).reshape(-1, 2)


class StackedModel:
    """Reference models of the same images and poses seen as one model.

    Reference image ``r`` of the stack has the keypoints of ``models[0]``'s image ``r``, then those of
    ``models[1]``'s, ...; a 3D point id of model ``f`` is offset by :attr:`point_offsets` ``[f]`` (past
    every id of the models before it). An image missing from a model contributes no keypoints of
    that family. Poses come from the first model that has the image (the maps are checked to agree
    where they are opened, :class:`semloc.map.FusedMap`).
    """

    def __init__(self, models: Sequence[ReferenceModel]):
        if not models:
            raise ValueError("StackedModel: no model")
        self.models = list(models)
        offsets = [0]
        for m in self.models[:-1]:
            offsets.append(offsets[-1] + m.max_point_id() + 1)
        self.point_offsets = offsets
        self.point_ids = lru_cache(maxsize=4096)(self._point_ids)

    def __contains__(self, name: str) -> bool:
        return any(name in m for m in self.models)

    def pose(self, name: str) -> Pose:
        for m in self.models:
            if name in m:
                return m.pose(name)
        raise KeyError(name)

    def family_sizes(self, name: str) -> list[int]:
        """The number of keypoints of reference ``name`` in each family (0 where a model lacks it)."""
        return [len(m.point_ids(name)) if name in m else 0 for m in self.models]

    def _point_ids(self, name: str) -> np.ndarray:
        parts = []
        for m, off in zip(self.models, self.point_offsets, strict=True):
            if name not in m:
                continue
            ids = m.point_ids(name)
            parts.append(np.where(ids == NO_POINT, NO_POINT, ids + off))
        return np.concatenate(parts) if parts else np.zeros(0, np.int64)

    def family_of(self, point_ids: np.ndarray) -> np.ndarray:
        """The family index of each stacked 3D point id."""
        return np.searchsorted(np.asarray(self.point_offsets), np.asarray(point_ids), side="right") - 1

    def xyz(self, point_ids: np.ndarray) -> np.ndarray:
        ids = np.asarray(point_ids, np.int64)
        out = np.zeros((len(ids), 3))
        fam = self.family_of(ids)
        for f, (m, off) in enumerate(zip(self.models, self.point_offsets, strict=True)):
            sel = fam == f
            if sel.any():
                out[sel] = m.xyz(ids[sel] - off)
        return out


def stacked_match_fn(families: Sequence[Family], model: StackedModel, cheap: bool = False) -> MatchFn:
    """A match function on the stack: each family's matches to a reference, with the query index
    offset past the earlier families' query keypoints and the reference index past their keypoints
    of that image (``cheap``: the families' cascade matches)."""
    fns = [as_match_fn(f.cascade if cheap else f.matches) for f in families]  # type: ignore[arg-type]
    q_off = np.cumsum([0] + [len(f.points) for f in families])[:-1]

    def match(query: str, reference: str) -> np.ndarray:
        sizes = model.family_sizes(reference)
        r_off = np.cumsum([0, *sizes])[:-1]
        parts = []
        for f, fn in enumerate(fns):
            if not sizes[f]:
                continue
            m = np.asarray(fn(query, reference), np.int64).reshape(-1, 2)
            if len(m) and (m[:, 0].max() >= len(families[f].points) or m[:, 1].max() >= sizes[f]):
                raise LocalizationInputError(
                    f"{families[f].name} matches of ({query}, {reference}) index keypoints "
                    f"({m[:, 0].max()}, {m[:, 1].max()}) past the family's ({len(families[f].points)}, {sizes[f]})"
                )
            parts.append(m + np.array([q_off[f], r_off[f]]))
        return np.concatenate(parts) if parts else np.zeros((0, 2), np.int64)

    return match


def localize_fused(
    families: Sequence[Family],
    camera: Camera,
    conf: LocalizationConfig,
    *,
    name: str = "query",
    retrieved: Sequence[str],
    seed: int = 0,
    camera_source: str = "given",
    point_weights: Mapping[int, float] | None = None,
    model: StackedModel | None = None,
) -> LocalizedQuery:
    """Localize one query from the correspondences of every family in one PnP-RANSAC (see the
    module docstring). ``retrieved``: the references in rank order (shared by the families).
    ``model``: the families' models stacked (built from them when not given; pass it to reuse its
    lookups across queries). The inliers index the stacked keypoints (:func:`stacked_keypoints`);
    :func:`family_inliers` counts them per family."""
    if not families:
        raise ValueError("localize_fused: no feature family")
    stack = model if model is not None else StackedModel([f.model for f in families])
    if [id(m) for m in stack.models] != [id(f.model) for f in families]:
        raise ValueError("localize_fused: the stacked model is not made of the families' models")
    weights = None
    if conf.weighted:
        weights = np.concatenate(
            [np.ones(len(f.points)) if f.weights is None else np.asarray(f.weights, np.float64) for f in families]
        )
    cheap = stacked_match_fn(families, stack, cheap=True) if all(f.cascade is not None for f in families) else None
    return localize_query(
        stacked_keypoints(families),
        camera,
        stacked_match_fn(families, stack),
        stack,
        conf,
        name=name,
        retrieved=list(retrieved),
        seed=seed,
        weights=weights,
        point_weights=point_weights,
        camera_source=camera_source,
        cascade=cheap,
    )


def stacked_keypoints(families: Sequence[Family]) -> np.ndarray:
    """The families' query keypoints, one after the other ((N, 2) float64)."""
    return np.concatenate([f.points for f in families]) if families else np.zeros((0, 2))


def family_inliers(located: LocalizedQuery, families: Sequence[Family]) -> dict[str, int]:
    """Inlier correspondences of the accepted pose per family (by name; 0 for a family without any)."""
    bounds = np.cumsum([len(f.points) for f in families])
    fam = np.searchsorted(bounds, np.asarray(located.inliers.keypoint, np.int64), side="right")
    return {f.name: int((fam == i).sum()) for i, f in enumerate(families)}
