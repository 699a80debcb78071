"""Weight-free optimal-transport matching: log-domain Sinkhorn over descriptor similarity.

The same optimal-transport layer serves SuperGlue (:mod:`semloc.matching.superglue`), where the
scores come from a network and the dustbin score is learned. Here the scores are plain cosine
similarities of L2-normalised descriptors divided by a temperature, and the dustbin score is a
similarity value below which a keypoint prefers to stay unmatched. This gives every feature type,
including SIFT, the thesis's "Sinkhorn iterations" parameter.

Marginals (as in SuperGlue): each of the ``M`` keypoints of image 0 and ``N`` of image 1 carries
unit mass; the dustbin of image 0 absorbs up to ``N`` and that of image 1 up to ``M``. Everything
is normalised by ``M + N`` and computed in the log domain, so many iterations are stable.
"""

from __future__ import annotations

import numpy as np
import torch

from semloc.config import ConfigError
from semloc.matching.base import MATCHERS, Matcher

#: largest score range (max - min of the couplings) for the mat-vec evaluation; float64 exp
#: underflows below e^-708 and the potentials add about the same range again
_MATVEC_MAX_RANGE = 300.0


def _log_matvec(shift: torch.Tensor, kernel: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``logsumexp_j(C_ij + x_j)`` for a kernel ``kernel = exp(C - shift[:, None])``, as a mat-vec."""
    x_max = x.max(dim=-1, keepdim=True).values
    prod = torch.matmul(kernel, (x - x_max).exp()[..., None])[..., 0]
    return shift + x_max + prod.clamp_min(torch.finfo(prod.dtype).tiny).log()


def log_optimal_transport(scores: torch.Tensor, bin_score: torch.Tensor, iterations: int) -> torch.Tensor:
    """Log assignment matrix ``(B, M+1, N+1)`` for score matrix ``(B, M, N)`` with dustbins.

    ``bin_score`` (a scalar tensor, possibly a learned parameter) fills the extra row and column.
    The result is ``log P`` with rows summing to 1 for keypoints of image 0 (after ``iterations``
    Sinkhorn iterations; one iteration normalises columns exactly and rows only approximately).

    The dual potentials ``u``, ``v`` live in the log domain; each log-sum-exp is evaluated as a
    mat-vec with a max-shifted kernel in float64 (exact up to rounding: every row and column keeps
    its maximum at ``exp(0) = 1``), several times faster than materialising ``C + v`` per
    iteration; scores spanning more than ``_MATVEC_MAX_RANGE`` take the materialising path.
    Gradients flow (SuperGlue training); results have the input dtype.
    """
    b, m, n = scores.shape
    dtype = scores.dtype
    bin_score = bin_score.to(scores)
    couplings = torch.cat(
        [
            torch.cat([scores, bin_score.expand(b, m, 1)], dim=2),
            torch.cat([bin_score.expand(b, 1, n), bin_score.expand(b, 1, 1)], dim=2),
        ],
        dim=1,
    ).double()
    log_total = float(np.log(m + n))
    log_mu = torch.full((b, m + 1), -log_total, dtype=torch.float64, device=scores.device)
    log_nu = torch.full((b, n + 1), -log_total, dtype=torch.float64, device=scores.device)
    log_mu[:, -1] = float(np.log(n)) - log_total
    log_nu[:, -1] = float(np.log(m)) - log_total
    u = torch.zeros_like(log_mu)
    v = torch.zeros_like(log_nu)
    iterations = max(0, int(iterations))
    if iterations and float(couplings.max() - couplings.min()) <= _MATVEC_MAX_RANGE:
        row_max = couplings.max(dim=2).values
        col_max = couplings.max(dim=1).values
        row_kernel = (couplings - row_max[:, :, None]).exp()
        col_kernel = (couplings - col_max[:, None, :]).exp().transpose(1, 2)
        for _ in range(iterations):
            u = log_mu - _log_matvec(row_max, row_kernel, v)
            v = log_nu - _log_matvec(col_max, col_kernel, u)
    else:  # very peaked scores: materialise C + v (slower, no range limit)
        for _ in range(iterations):
            u = log_mu - torch.logsumexp(couplings + v[:, None, :], dim=2)
            v = log_nu - torch.logsumexp(couplings + u[:, :, None], dim=1)
    # scale back so that a matched keypoint's row sums to (about) 1
    return (couplings + u[:, :, None] + v[:, None, :] + log_total).to(dtype)


def assignment_to_matches(log_assignment: torch.Tensor, threshold: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Mutual best entries of a ``(M+1, N+1)`` log assignment whose probability exceeds ``threshold``.

    Returns ``(matches0, scores0)`` tensors of length ``M`` (index into image 1 or -1, probability).
    """
    inner = log_assignment[:-1, :-1]
    best0, idx0 = inner.max(dim=1)
    idx1 = inner.max(dim=0).indices
    mutual = idx1[idx0] == torch.arange(inner.shape[0], device=inner.device)
    prob = best0.exp()
    valid = mutual & (prob > threshold)
    matches0 = torch.where(valid, idx0, torch.full_like(idx0, -1))
    return matches0, torch.where(valid, prob, torch.zeros_like(prob))


def _normalised(desc: np.ndarray, device: str) -> torch.Tensor:
    t = torch.from_numpy(np.ascontiguousarray(desc, np.float32)).to(device)
    return torch.nn.functional.normalize(t, dim=1)


def _distinct_second_best(similarity: torch.Tensor, kpts: torch.Tensor, radius: float) -> torch.Tensor:
    """Per row, the best similarity among columns whose keypoint lies more than ``radius`` px from
    the row's best column (so near-duplicate detections don't count as rivals)."""
    best = similarity.argmax(dim=1)
    near = torch.cdist(kpts[best], kpts) <= radius  # (rows, cols); includes the best itself
    masked = similarity.masked_fill(near, float("-inf"))
    second = masked.max(dim=1).values
    return torch.where(torch.isfinite(second), second, similarity.max(dim=1).values)


def auto_dustbin_score(
    similarity: torch.Tensor, kpts0: torch.Tensor, kpts1: torch.Tensor, radius: float = 4.0
) -> float:
    """Data-driven dustbin: the median similarity of second-nearest neighbours (both directions).

    A keypoint whose best candidate is no more similar than a typical *wrong* candidate prefers
    the dustbin; this adapts to each descriptor type (RootSIFT cosines are high, DISK's lower).
    Candidates within ``radius`` px of the best one are not rivals: dense detectors put several
    keypoints on one corner with near-identical descriptors.
    """
    rows = _distinct_second_best(similarity, kpts1, radius)
    cols = _distinct_second_best(similarity.T, kpts0, radius)
    return float(torch.cat([rows, cols]).median())


@MATCHERS.register("sinkhorn")
class SinkhornMatcher(Matcher):
    """Optimal transport over cosine similarity with a dustbin; any descriptor.

    Config: ``sinkhorn_iterations``, ``temperature`` (scores = cosine / temperature),
    ``match_threshold`` (minimum assignment probability); matches are mutual best entries of the
    assignment. ``options.dustbin_score`` is the cosine similarity at which staying unmatched is
    as likely as matching: a number, or ``"auto"`` (default: :func:`auto_dustbin_score` per pair,
    ignoring rivals within ``options.dustbin_radius`` px, default 4, of the best candidate).
    """

    uses = ("sinkhorn_iterations", "temperature", "match_threshold", "options")

    name = "sinkhorn"

    def __init__(self, conf):
        super().__init__(conf)
        if conf.temperature <= 0:
            raise ConfigError(f"matching.temperature: must be > 0, got {conf.temperature}")
        if conf.sinkhorn_iterations < 1:
            raise ConfigError(f"matching.sinkhorn_iterations: must be >= 1, got {conf.sinkhorn_iterations}")
        dustbin = conf.options.get("dustbin_score", "auto")
        if dustbin != "auto":
            try:
                dustbin = float(dustbin)
            except (TypeError, ValueError) as err:
                raise ConfigError(
                    f"matching.options.dustbin_score: must be a number or 'auto', got {dustbin!r}"
                ) from err
        self.dustbin_score: float | str = dustbin
        self.dustbin_radius = float(conf.options.get("dustbin_radius", 4.0))

    def _match(self, f0, f1):
        with torch.inference_mode():
            d0 = _normalised(f0.descriptors, self.conf.device)
            d1 = _normalised(f1.descriptors, self.conf.device)
            similarity = d0 @ d1.T
            if self.dustbin_score == "auto":
                k0 = torch.from_numpy(f0.keypoints).to(self.conf.device)
                k1 = torch.from_numpy(f1.keypoints).to(self.conf.device)
                dustbin = auto_dustbin_score(similarity, k0, k1, self.dustbin_radius)
            else:
                dustbin = self.dustbin_score
            bin_score = torch.tensor(dustbin / self.conf.temperature)
            scores = similarity[None] / self.conf.temperature
            log_p = log_optimal_transport(scores, bin_score, self.conf.sinkhorn_iterations)
            m0, s0 = assignment_to_matches(log_p[0], self.conf.match_threshold)
        return m0.cpu().numpy(), s0.cpu().numpy()
