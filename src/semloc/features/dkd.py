"""ALIKED's keypoint detection on a score map, written for the CPU: separable max filters and
patches gathered at the detections only.

ALIKED (Zhao et al., 2023) detects keypoints on its dense score map by non-maximum suppression in a
``(2r+1)²`` window (with two rounds that let suppressed neighbourhoods produce new maxima), keeps
the best ``top_k`` (or those above a threshold), and moves each one by a soft-argmax over its
window (temperature 0.1). The package's detector computes every window of the image (an unfold of
``(2r+1)² × H × W`` values) and runs five 2-D max-pools over a one-channel map, which on two CPU
cores cost about a third of ALIKED's time at 640×480 (docs/benchmarks.md). Here:

* the sliding maximum is separable (a max over ``2r+1`` shifted rows, then columns): the same
  values as a 2-D max-pool with ``-inf`` padding, in ``2·(2r+1)`` element-wise maxima;
* the soft-argmax windows are gathered only at the ``M`` detections (``M × (2r+1)²`` values), from
  the score map padded with zeros as the unfold pads;
* the arithmetic of the refinement (window maximum, exponent, weighted mean, the normalised
  coordinates, the bilinear score) is the same sequence of torch operations on the same values, so
  the keypoints and scores are bit-identical to the package's (``tests/test_features.py`` compares
  them on the Lund door photos).

The third output of the package's detector (score dispersity) is not used by semloc and not computed.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

#: ALIKED's soft-argmax temperature
TEMPERATURE = 0.1


def max_filter(x: torch.Tensor, radius: int) -> torch.Tensor:
    """The maximum over each ``(2r+1)²`` window of the last two axes (outside the map: ``-inf``),
    as ``max_pool2d(x, 2r+1, stride=1, padding=r)`` computes it."""
    k = 2 * radius + 1
    h, w = x.shape[-2:]
    rows = F.pad(x, (radius, radius), value=float("-inf"))
    out = rows[..., 0:w].clone()
    for d in range(1, k):
        torch.maximum(out, rows[..., d : d + w], out=out)
    cols = F.pad(out, (0, 0, radius, radius), value=float("-inf"))
    out = cols[..., 0:h, :].clone()
    for d in range(1, k):
        torch.maximum(out, cols[..., d : d + h, :], out=out)
    return out


def suppress_non_maxima(scores: torch.Tensor, radius: int) -> torch.Tensor:
    """Scores that are the maximum of their window, zero elsewhere; two more rounds let a pixel
    outside every kept window become a maximum of the scores left there."""
    keep = scores == max_filter(scores, radius)
    for _ in range(2):
        covered = max_filter(keep.float(), radius) > 0
        left = scores.masked_fill(covered, 0.0)
        keep |= (left == max_filter(left, radius)) & ~covered
    return scores.masked_fill(~keep, 0.0)


def _select(nms: torch.Tensor, scores: torch.Tensor, top_k: int, threshold: float, limit: int) -> torch.Tensor:
    """Flat indices of the detections: the ``top_k`` best, or (``top_k`` <= 0) those above
    ``threshold`` (the mean score when it is 0 or nothing passes it), the best ``limit`` of them."""
    if top_k > 0:
        return torch.topk(nms.reshape(1, -1), top_k).indices[0]
    flat = scores.reshape(1, -1)
    above = nms > threshold if threshold > 0 else None
    if above is None or above.sum() == 0:
        above = nms > flat.mean(dim=1).reshape(1, 1, 1, 1)
    indices = above.reshape(1, -1)[0].nonzero()[:, 0]
    if len(indices) > limit:
        order = flat[0][indices].sort(descending=True)[1]
        indices = indices[order[:limit]]
    return indices


def _window_offsets(radius: int, like: torch.Tensor) -> torch.Tensor:
    """``(2r+1)² × 2`` (x, y) offsets of a window's pixels in row-major order."""
    steps = torch.linspace(-radius, radius, 2 * radius + 1)
    gy, gx = torch.meshgrid(steps, steps, indexing="ij")
    return torch.stack((gx.reshape(-1), gy.reshape(-1)), dim=1).to(like)


def detect_keypoints(
    score_map: torch.Tensor, radius: int, top_k: int, threshold: float = 0.0, limit: int = 20000
) -> tuple[torch.Tensor, torch.Tensor]:
    """Keypoints of a ``1×1×H×W`` score map: ``M×2`` positions normalised to [-1, 1] (x, y; pixel
    centres at the ends) and their ``M`` bilinear scores, best first in top-k mode."""
    if score_map.ndim != 4 or score_map.shape[:2] != (1, 1):
        raise ValueError(f"expected a 1×1×H×W score map, got {tuple(score_map.shape)}")
    h, w = score_map.shape[-2:]
    k = 2 * radius + 1
    nms = suppress_non_maxima(score_map, radius)
    nms[..., :radius, :] = 0
    nms[..., :, :radius] = 0
    nms[..., -radius:, :] = 0
    nms[..., :, -radius:] = 0
    indices = _select(nms, score_map, top_k, threshold, limit)
    ys, xs = torch.div(indices, w, rounding_mode="trunc"), indices % w
    padded = F.pad(score_map[0, 0], (radius, radius, radius, radius))
    steps = torch.arange(k, device=score_map.device)
    windows = padded[(ys[:, None] + steps)[:, :, None], (xs[:, None] + steps)[:, None, :]].reshape(-1, k * k)
    peak = windows.max(dim=1).values[:, None]
    weights = ((windows - peak) / TEMPERATURE).exp()
    shift = weights @ _window_offsets(radius, windows) / weights.sum(dim=1)[:, None]
    size = torch.tensor([w - 1, h - 1], device=score_map.device)
    keypoints = (torch.stack([xs, ys], dim=1) + shift) / size * 2 - 1
    sampled = F.grid_sample(score_map, keypoints.view(1, 1, -1, 2), mode="bilinear", align_corners=True)
    return keypoints, sampled[0, 0, 0, :]
