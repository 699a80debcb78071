"""Epipolar-guided matching for image pairs whose relative pose is known (reference pairs).

With both poses and intrinsics known, a keypoint of image 0 can only match keypoints of image 1
near its epipolar line. The ``guided`` matcher restricts the candidates to that band and then
either

* ``guided: nn`` (default) — takes mutual nearest neighbours by descriptor among the candidates
  (optionally with the ratio test / distance threshold of the config), or
* ``guided: inner`` — runs the inner (learned) matcher on the keypoints that have at least one
  candidate and keeps its matches that lie in the band.

Pairs without known geometry (query pairs) go to the inner matcher unchanged, so one matcher
config serves both sides of the pipeline. Options (``matching.options``)::

    inner: lightglue     # registered matcher for unguided pairs (and for guided: inner)
    guided: nn           # nn | inner
    band: 4.0            # epipolar band half-width in pixels (symmetric point-to-line distance)

The fundamental matrix comes from :func:`fundamental_matrix`; :func:`pose_geometry` builds the
per-pair lookup ``match()`` takes from image records with poses.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from semloc.config import ConfigError
from semloc.features.base import Features
from semloc.geometry import Camera, Pose
from semloc.matching.base import MATCHERS, Matcher, MatcherConfig, build_matcher

#: ``geometry(name0, name1)`` → F with ``x1ᵀ F x0 = 0`` (semloc pixel convention) or None if unknown
Geometry = Callable[[str, str], np.ndarray | None]

GUIDED_MODES = ("nn", "inner")


def fundamental_matrix(cam0: Camera, pose0: Pose, cam1: Camera, pose1: Pose) -> np.ndarray:
    """F with ``x1ᵀ F x0 = 0`` for pixels of both images (semloc convention) from world→camera poses."""
    rel = pose1 * pose0.inverse()
    t = rel.t
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    E = tx @ rel.R
    return np.linalg.inv(cam1.K()).T @ E @ np.linalg.inv(cam0.K())


def pose_geometry(records: Sequence[Any]) -> Geometry:
    """A :data:`Geometry` for image records (``name``, ``camera``, ``pose``); None for unknown names."""
    known = {r.name: (r.camera, r.pose) for r in records if getattr(r, "pose", None) is not None}

    def lookup(name0: str, name1: str) -> np.ndarray | None:
        if name0 not in known or name1 not in known:
            return None
        (c0, p0), (c1, p1) = known[name0], known[name1]
        return fundamental_matrix(c0, p0, c1, p1)

    return lookup


def epipolar_distances(kp0: np.ndarray, kp1: np.ndarray, F: np.ndarray) -> np.ndarray:
    """N×M symmetric point-to-epipolar-line distance (px; the larger of the two directions)."""
    x0 = np.c_[kp0, np.ones(len(kp0))]
    x1 = np.c_[kp1, np.ones(len(kp1))]
    l1 = x0 @ F.T  # lines in image 1 of image-0 points (N×3)
    l0 = x1 @ F  # lines in image 0 of image-1 points (M×3)
    alg = x0 @ F.T @ x1.T  # x1ᵀ F x0 for every pair (N×M)
    n1 = np.maximum(np.linalg.norm(l1[:, :2], axis=1), 1e-12)[:, None]
    n0 = np.maximum(np.linalg.norm(l0[:, :2], axis=1), 1e-12)[None, :]
    return np.abs(alg) / np.minimum(n1, n0)


@MATCHERS.register("guided")
class EpipolarGuided(Matcher):
    """Epipolar-band candidates, then mutual NN or the inner matcher (see the module docstring)."""

    name = "guided"
    uses_geometry = True

    def __init__(self, conf: MatcherConfig):
        super().__init__(conf)
        opts = dict(conf.options)
        self.inner_name = str(opts.pop("inner", "lightglue"))
        self.mode = str(opts.pop("guided", "nn"))
        self.band = float(opts.pop("band", 4.0))
        if self.mode not in GUIDED_MODES:
            raise ConfigError(f"matching.options.guided must be one of {'|'.join(GUIDED_MODES)}, got {self.mode!r}")
        if self.band <= 0:
            raise ConfigError(f"matching.options.band must be > 0 pixels, got {self.band}")
        if self.inner_name == "guided":
            raise ConfigError("matching.options.inner cannot be 'guided'")
        self.inner = build_matcher(dataclasses.replace(conf, model=self.inner_name, options=opts))
        self.precision = self.inner.precision

    def info(self) -> dict[str, Any]:
        return {**super().info(), "inner": self.inner_name, "guided": self.mode, "band": self.band}

    def check(self, info: dict[str, Any]) -> None:
        self.inner.check(info)

    def _match(self, f0: Features, f1: Features) -> tuple[np.ndarray, np.ndarray]:
        return self.inner._match(f0, f1)  # no geometry: the inner matcher as configured

    def match_guided(self, f0: Features, f1: Features, F: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """``(matches0, scores0)`` with the epipolar constraint of ``F`` (None: unguided)."""
        n0 = len(f0)
        if F is None or n0 == 0 or len(f1) == 0:
            return self(f0, f1)
        band = epipolar_distances(f0.keypoints.astype(np.float64), f1.keypoints.astype(np.float64), F) <= self.band
        if self.mode == "nn":
            m0, s0 = self._mutual_nn_in_band(f0, f1, band)
        else:
            m0, s0 = self._inner_in_band(f0, f1, band)
        s0 = np.where(m0 >= 0, s0, 0.0).astype(np.float32)
        return m0.astype(np.int32), s0

    def _mutual_nn_in_band(self, f0: Features, f1: Features, band: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        conf = self.conf
        with torch.inference_mode():
            d0 = torch.nn.functional.normalize(torch.from_numpy(f0.descriptors), dim=1)
            d1 = torch.nn.functional.normalize(torch.from_numpy(f1.descriptors), dim=1)
            sim = d0 @ d1.T
            mask = torch.from_numpy(band)
            sim = torch.where(mask, sim, torch.full_like(sim, -2.0))  # below any cosine
            k = 2 if (conf.ratio_threshold > 0 and sim.shape[1] > 1) else 1
            top, idx = sim.topk(k, dim=1)
            m0 = idx[:, 0].clone()
            valid = top[:, 0] > -2.0
            dist = torch.sqrt(torch.clamp(2 - 2 * top, min=0))
            if k == 2:  # ratio against the second candidate in the band (none: passes)
                second = torch.where(top[:, 1] > -2.0, dist[:, 1], torch.full_like(dist[:, 1], float("inf")))
                valid &= dist[:, 0] <= conf.ratio_threshold * second
            if conf.distance_threshold > 0:
                valid &= dist[:, 0] <= conf.distance_threshold
            if conf.mutual:
                back = sim.argmax(dim=0)
                valid &= back[m0] == torch.arange(len(m0))
            m0[~valid] = -1
            return m0.numpy(), top[:, 0].numpy()

    def _inner_in_band(self, f0: Features, f1: Features, band: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        keep0 = np.flatnonzero(band.any(1))
        keep1 = np.flatnonzero(band.any(0))
        m0 = np.full(len(f0), -1, np.int64)
        s0 = np.zeros(len(f0), np.float32)
        if len(keep0) == 0 or len(keep1) == 0:
            return m0, s0
        sub0, sub1 = self.inner(f0.subset(keep0), f1.subset(keep1))
        ok = np.flatnonzero(sub0 >= 0)
        i0, i1 = keep0[ok], keep1[sub0[ok]]
        inside = band[i0, i1]
        m0[i0[inside]] = i1[inside]
        s0[i0[inside]] = sub1[ok][inside]
        return m0, s0
