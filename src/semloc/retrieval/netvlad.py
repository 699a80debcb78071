"""NetVLAD layer: VLAD with a differentiable soft assignment (thesis Eq. 4.4-4.6; Arandjelović et al. 2016).

The hard assignment of VLAD is replaced by

    a_i(x) = exp(-alpha ||x - c_i||²) / sum_i' exp(-alpha ||x - c_i'||²)          (Eq. 4.4)
           = exp(w_i·x + b_i) / sum_i' exp(w_i'·x + b_i'),  w_i = 2 alpha c_i,  b_i = -alpha ||c_i||²   (Eq. 4.5)

(the ``||x||²`` term cancels), and ``V_i = sum_n a_i(x_n) (x_n - c_i)`` (Eq. 4.6). ``w``, ``b`` and ``c``
are independent trainable parameters; :meth:`NetVLAD.from_vocabulary` initialises them from a k-means
vocabulary so that, untrained, the layer is a soft version of VLAD. As ``alpha → ∞`` it becomes hard VLAD.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


class NetVLAD(nn.Module):
    """Soft-assignment VLAD over sets of local descriptors.

    Input: ``B×N×D`` descriptors and an optional ``B×N`` boolean mask of valid entries (for padded
    batches). :meth:`aggregate` returns the ``B×K×D`` residual sums; :meth:`forward` the
    intra- and L2-normalised ``B×(K·D)`` descriptor of the NetVLAD paper.
    """

    def __init__(self, num_clusters: int, dim: int):
        super().__init__()
        self.num_clusters, self.dim = int(num_clusters), int(dim)
        self.assign = nn.Linear(dim, num_clusters, bias=True)
        self.centroids = nn.Parameter(torch.zeros(num_clusters, dim))

    @classmethod
    def from_vocabulary(cls, centroids: np.ndarray, alpha: float) -> NetVLAD:
        """Initialise ``w_i = 2 alpha c_i``, ``b_i = -alpha ||c_i||²`` and ``c`` from a vocabulary (Eq. 4.5)."""
        c = torch.as_tensor(np.asarray(centroids, np.float32))
        layer = cls(c.shape[0], c.shape[1])
        with torch.no_grad():
            layer.centroids.copy_(c)
            layer.assign.weight.copy_(2.0 * alpha * c)
            layer.assign.bias.copy_(-alpha * (c * c).sum(1))
        return layer

    def soft_assignment(self, x: torch.Tensor) -> torch.Tensor:
        """``B×N×K`` assignment weights (Eq. 4.5)."""
        return torch.softmax(self.assign(x), dim=-1)

    def aggregate(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """``B×K×D`` soft residual sums (Eq. 4.6)."""
        if x.dim() == 2:
            x = x[None]
        a = self.soft_assignment(x)
        if mask is not None:
            a = a * mask[..., None].to(a.dtype)
        # sum_n a_nk x_n - (sum_n a_nk) c_k
        return torch.einsum("bnk,bnd->bkd", a, x) - a.sum(1)[..., None] * self.centroids[None]

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        v = self.aggregate(x, mask)
        v = nn.functional.normalize(v, dim=-1)
        return nn.functional.normalize(v.flatten(1), dim=-1)
