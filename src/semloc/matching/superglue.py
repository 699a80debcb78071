"""SuperGlue (Sarlin et al., CVPR 2020): the network and a loader for a user-given checkpoint.

Architecture (from the paper):

1. **Keypoint encoder** — an MLP of 1×1 convolutions (3 → 32 → 64 → 128 → 256 → D, batch norm and
   ReLU between layers) lifts each keypoint's normalised position and detection score to a D-dim
   vector that is added to its descriptor. Positions are centred on the image and divided by
   0.7 × the longest image side.
2. **Attentional graph neural network** — L layers alternating *self* (messages from the same
   image) and *cross* (messages from the other image) attention. Each layer computes a message
   with multi-head attention (1×1 convolutions project queries, keys, values; a ``merge``
   convolution mixes the heads), concatenates it with the descriptor, passes [x ‖ m] through an
   MLP (2D → 2D → D) and adds the result to the descriptor (residual update).
3. **Final projection** — a 1×1 convolution; the score matrix is the inner product of the
   projected descriptors divided by √D.
4. **Optimal transport** — the score matrix is augmented with a dustbin row and column filled
   with one learned scalar (``bin_score``) and ``sinkhorn_iterations`` log-domain Sinkhorn
   iterations give a soft assignment. Matches are mutual maxima above ``match_threshold``.

Parameter names follow the public SuperGlue checkpoint format (``kenc.encoder.N.*``,
``gnn.layers.N.attn.proj.M.*``, ``gnn.layers.N.attn.merge.*``, ``gnn.layers.N.mlp.*``,
``final_proj.*``, ``bin_score``), and attention heads split channels the same way, so weights a
user owns load with ``weights=PATH``. No weights are packaged and nothing is downloaded.

Options (``MatcherConfig.options``): ``descriptor_dim`` (256), ``keypoint_encoder``
([32, 64, 128, 256]), ``gnn_layers`` (number of self+cross pairs, 9), ``num_heads`` (4),
``families`` (feature families accepted, ["superpoint"]).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from semloc.errors import CheckpointError
from semloc.matching.base import MATCHERS, IncompatibleFeaturesError, Matcher, MatcherConfig
from semloc.matching.sinkhorn import assignment_to_matches, log_optimal_transport

logger = logging.getLogger(__name__)

DEFAULT_KEYPOINT_ENCODER = (32, 64, 128, 256)


class PointwiseConv(nn.Conv1d):
    """A 1×1 ``Conv1d`` (same parameters and state-dict entries) evaluated as a matrix product,
    several times faster on CPU than the convolution kernel."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__(in_channels, out_channels, kernel_size=1, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x.transpose(1, 2), self.weight[:, :, 0], self.bias).transpose(1, 2)


def conv_mlp(channels: Sequence[int]) -> nn.Sequential:
    """1×1-convolution MLP; batch norm + ReLU after every layer but the last (bias of the last = 0)."""
    layers: list[nn.Module] = []
    for i in range(1, len(channels)):
        layers.append(PointwiseConv(channels[i - 1], channels[i]))
        if i < len(channels) - 1:
            layers.append(nn.BatchNorm1d(channels[i]))
            layers.append(nn.ReLU())
    nn.init.constant_(cast(Any, layers[-1]).bias, 0.0)
    return nn.Sequential(*layers)


def normalize_keypoints(kpts: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
    """(B, N, 2) pixels → centred coordinates in units of 0.7 × the longest side."""
    w, h = image_size
    centre = kpts.new_tensor([w / 2.0, h / 2.0])
    return (kpts - centre) / (0.7 * max(w, h))


class KeypointEncoder(nn.Module):
    """Position (x, y) and detection score → D-dim positional embedding."""

    def __init__(self, descriptor_dim: int, hidden: Sequence[int]):
        super().__init__()
        self.encoder = conv_mlp([3, *hidden, descriptor_dim])

    def forward(self, kpts: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        x = torch.cat([kpts.transpose(1, 2), scores[:, None, :]], dim=1)
        return self.encoder(x)


class MultiHeadAttention(nn.Module):
    """Multi-head attention over 1×1-convolution projections.

    Channel ``c`` of a projection belongs to head ``c % num_heads`` (channels are viewed as
    ``(head_dim, num_heads)``), the layout of the public checkpoints.
    """

    def __init__(self, num_heads: int, dim: int):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"descriptor_dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.merge = PointwiseConv(dim, dim)
        self.proj = nn.ModuleList([PointwiseConv(dim, dim) for _ in range(3)])

    def forward(self, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
        b = query.shape[0]
        q, k, v = (
            proj(x).view(b, self.head_dim, self.num_heads, -1) for proj, x in zip(self.proj, (query, key, value))
        )
        logits = torch.einsum("bdhn,bdhm->bhnm", q, k) / self.head_dim**0.5
        attn = torch.softmax(logits, dim=-1)
        out = torch.einsum("bhnm,bdhm->bdhn", attn, v)
        return self.merge(out.reshape(b, self.head_dim * self.num_heads, -1))


class AttentionalPropagation(nn.Module):
    """One GNN layer: message from ``source`` by attention, then MLP([x ‖ message]) as the update."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.attn = MultiHeadAttention(num_heads, dim)
        self.mlp = conv_mlp([2 * dim, 2 * dim, dim])

    def forward(self, x: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
        message = self.attn(x, source, source)
        return self.mlp(torch.cat([x, message], dim=1))


class AttentionalGNN(nn.Module):
    """Alternating self / cross attention layers with residual updates."""

    def __init__(self, dim: int, layer_names: Sequence[str], num_heads: int):
        super().__init__()
        self.names = list(layer_names)
        self.layers = nn.ModuleList([AttentionalPropagation(dim, num_heads) for _ in self.names])

    def forward(self, desc0: torch.Tensor, desc1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        for layer, kind in zip(self.layers, self.names):
            src0, src1 = (desc1, desc0) if kind == "cross" else (desc0, desc1)
            delta0, delta1 = layer(desc0, src0), layer(desc1, src1)
            desc0, desc1 = desc0 + delta0, desc1 + delta1
        return desc0, desc1


class SuperGlueNet(nn.Module):
    """The SuperGlue network (state-dict keys in the public checkpoint format)."""

    bin_score: nn.Parameter  # registered in __init__

    def __init__(
        self,
        descriptor_dim: int = 256,
        keypoint_encoder: Sequence[int] = DEFAULT_KEYPOINT_ENCODER,
        gnn_layers: int = 9,
        num_heads: int = 4,
    ):
        super().__init__()
        self.descriptor_dim = descriptor_dim
        self.kenc = KeypointEncoder(descriptor_dim, keypoint_encoder)
        self.gnn = AttentionalGNN(descriptor_dim, ["self", "cross"] * gnn_layers, num_heads)
        self.final_proj = PointwiseConv(descriptor_dim, descriptor_dim)
        self.register_parameter("bin_score", nn.Parameter(torch.tensor(1.0)))

    def scores(
        self,
        kpts0: torch.Tensor,
        kpts1: torch.Tensor,
        scores0: torch.Tensor,
        scores1: torch.Tensor,
        desc0: torch.Tensor,
        desc1: torch.Tensor,
        size0: tuple[int, int],
        size1: tuple[int, int],
    ) -> torch.Tensor:
        """Score matrix (B, M, N) before optimal transport. Keypoints (B, N, 2) in pixels,
        detection scores (B, N), descriptors (B, D, N)."""
        desc0 = desc0 + self.kenc(normalize_keypoints(kpts0, size0), scores0)
        desc1 = desc1 + self.kenc(normalize_keypoints(kpts1, size1), scores1)
        desc0, desc1 = self.gnn(desc0, desc1)
        mdesc0, mdesc1 = self.final_proj(desc0), self.final_proj(desc1)
        return torch.einsum("bdn,bdm->bnm", mdesc0, mdesc1) / self.descriptor_dim**0.5

    def forward(self, data: Mapping[str, Any], sinkhorn_iterations: int = 100) -> torch.Tensor:
        """Log assignment (B, M+1, N+1) for ``data`` with keys ``keypoints0/1``, ``scores0/1``,
        ``descriptors0/1`` (as in :meth:`scores`) and ``image_size0/1`` ((w, h) tuples)."""
        s = self.scores(
            data["keypoints0"],
            data["keypoints1"],
            data["scores0"],
            data["scores1"],
            data["descriptors0"],
            data["descriptors1"],
            data["image_size0"],
            data["image_size1"],
        )
        return log_optimal_transport(s, self.bin_score, sinkhorn_iterations)


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """Tensors of a SuperGlue checkpoint (bare state dict, or nested under ``state_dict``/``model``)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"SuperGlue checkpoint not found: {path}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many error types for corrupt files
        raise CheckpointError(f"{path}: cannot read SuperGlue checkpoint ({type(err).__name__}: {err})") from err
    if isinstance(obj, Mapping):
        for key in ("state_dict", "model_state_dict", "model"):
            if isinstance(obj.get(key), Mapping):
                obj = obj[key]
                break
        state = {str(k).removeprefix("module."): v for k, v in obj.items() if isinstance(v, torch.Tensor)}
        if state:
            return state
    raise CheckpointError(f"{path}: not a SuperGlue checkpoint (no state dict of tensors found)")


def load_state_dict_strict(model: nn.Module, state: Mapping[str, torch.Tensor], path: str | Path) -> None:
    """Load ``state`` into ``model``; any missing, unexpected or mis-shaped key is an error naming it."""
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    wrong = [
        f"{k} {tuple(state[k].shape)} (expected {tuple(v.shape)})"
        for k, v in own.items()
        if k in state and tuple(state[k].shape) != tuple(v.shape)
    ]
    problems = []
    for label, keys in (("missing keys", missing), ("unexpected keys", unexpected), ("shape mismatch", wrong)):
        if keys:
            shown = ", ".join(keys[:12]) + (f", … ({len(keys)} in all)" if len(keys) > 12 else "")
            problems.append(f"{label}: {shown}")
    if problems:
        raise CheckpointError(f"{path}: state dict does not fit the SuperGlue network ({'; '.join(problems)})")
    model.load_state_dict({k: v.to(own[k].dtype) for k, v in state.items()})


def build_network(options: Mapping[str, Any]) -> SuperGlueNet:
    """A SuperGlue network with the architecture options of :class:`MatcherConfig.options`."""
    return SuperGlueNet(
        descriptor_dim=int(options.get("descriptor_dim", 256)),
        keypoint_encoder=tuple(int(c) for c in options.get("keypoint_encoder", DEFAULT_KEYPOINT_ENCODER)),
        gnn_layers=int(options.get("gnn_layers", 9)),
        num_heads=int(options.get("num_heads", 4)),
    )


def load_superglue(path: str | Path, options: Mapping[str, Any] | None = None) -> SuperGlueNet:
    """A SuperGlue network (eval mode) with the weights of checkpoint ``path``."""
    net = build_network(options or {})
    load_state_dict_strict(net, read_state_dict(path), path)
    return net.eval()


@MATCHERS.register("superglue")
class SuperGlue(Matcher):
    """SuperGlue with a user-given checkpoint (``weights``); ``sinkhorn_iterations``, ``match_threshold``."""

    uses = ("sinkhorn_iterations", "match_threshold", "weights", "options")

    name = "superglue"

    def __init__(self, conf: MatcherConfig):
        super().__init__(conf)
        if not conf.weights:
            raise CheckpointError(
                "matcher 'superglue' needs a checkpoint: set weights=PATH (a state dict in the public "
                "SuperGlue format); semloc ships no SuperGlue weights and downloads nothing"
            )
        self.families = tuple(conf.options.get("families", ["superpoint"]))
        self.net = load_superglue(conf.weights, conf.options).to(conf.device)
        logger.info("SuperGlue weights loaded from %s", conf.weights)

    @property
    def accepts(self) -> tuple[str, ...]:  # type: ignore[override]
        return self.families

    def check(self, info: dict[str, Any]) -> None:
        super().check(info)
        dim = info.get("descriptor_dim")
        if dim and int(dim) != self.net.descriptor_dim:
            raise IncompatibleFeaturesError(
                f"matcher 'superglue' expects {self.net.descriptor_dim}-dim descriptors, "
                f"the features file holds {dim}-dim ones"
            )

    def _tensors(self, f) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if f.descriptors.shape[1] != self.net.descriptor_dim:
            raise IncompatibleFeaturesError(
                f"matcher 'superglue' expects {self.net.descriptor_dim}-dim descriptors, got {f.descriptors.shape[1]}"
            )
        dev = self.conf.device
        kpts = torch.from_numpy(f.keypoints).to(dev)[None]
        scores = torch.from_numpy(f.scores).to(dev)[None]
        desc = torch.from_numpy(np.ascontiguousarray(f.descriptors.T)).to(dev)[None]
        return kpts, scores, desc

    def _match(self, f0, f1):
        k0, s0, d0 = self._tensors(f0)
        k1, s1, d1 = self._tensors(f1)
        data = {
            "keypoints0": k0, "keypoints1": k1, "scores0": s0, "scores1": s1,
            "descriptors0": d0, "descriptors1": d1, "image_size0": f0.image_size, "image_size1": f1.image_size,
        }  # fmt: skip
        with torch.inference_mode():
            log_p = self.net(data, self.conf.sinkhorn_iterations)
            m0, sc0 = assignment_to_matches(log_p[0], self.conf.match_threshold)
        return m0.cpu().numpy(), sc0.cpu().numpy()
