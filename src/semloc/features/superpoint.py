"""SuperPoint (DeTone et al., 2018): network, checkpoint loader and extractor.

Architecture (from the paper): a VGG-style shared encoder of eight 3×3 convolutions
(``conv1a`` … ``conv4b``; 64, 64, 64, 64, 128, 128, 128, 128 channels, ReLU) with a 2×2 max-pool
after each of the first three pairs, so the encoder works on cells of 8×8 pixels. Two heads:

* detector: ``convPa`` (3×3, 256) → ``convPb`` (1×1, 65): per cell, a softmax over the 64 pixel
  positions plus a "no interest point" dustbin; dropping the dustbin and rearranging the 64
  channels into the 8×8 cell ("depth to space") gives a full-resolution heatmap;
* descriptor: ``convDa`` (3×3, 256) → ``convDb`` (1×1, 256): a semi-dense descriptor per cell,
  L2-normalised, bilinearly interpolated at the keypoints and normalised again.

The parameter names are those of the public SuperPoint checkpoint format (``conv1a.weight``, …,
``convDb.bias``), so a user's own checkpoint in that format loads with ``weights=PATH``. A
MagicPoint checkpoint is the same state dict without the ``convD*`` entries.

semloc ships its own CPU-trained weights (``semloc train``, see docs/superpoint.md) under
``semloc/weights/``; they are selected by ``variant`` (e.g. ``semloc``, ``semloc-masked``).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path
from typing import cast

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from semloc.errors import CheckpointError
from semloc.features.base import EXTRACTORS, Extractor, ExtractorConfig
from semloc.features.torchutils import autocast

logger = logging.getLogger(__name__)

CELL = 8
DESCRIPTOR_DIM = 256
ENCODER_CHANNELS = (64, 64, 64, 64, 128, 128, 128, 128)
ENCODER_LAYERS = ("conv1a", "conv1b", "conv2a", "conv2b", "conv3a", "conv3b", "conv4a", "conv4b")
DETECTOR_LAYERS = ("convPa", "convPb")
DESCRIPTOR_LAYERS = ("convDa", "convDb")

#: the package folder holding semloc's trained weights
WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
#: ``variant`` name → packaged weights file of the SuperPoint extractor
PACKAGED_WEIGHTS: dict[str, str] = {
    "semloc": "superpoint-semloc.pth",
    "semloc-masked": "superpoint-semloc-masked.pth",
    "semloc-pseudo-filtered": "superpoint-semloc-pseudo-filtered.pth",
}


class SuperPointNet(nn.Module):
    """The SuperPoint network; ``descriptor=False`` builds MagicPoint (encoder + detector head).

    ``batchnorm=True`` adds batch normalisation after every hidden convolution (under ``bn.*``)
    for faster training; :func:`fold_batchnorm` turns such a network back into the public format.
    """

    def __init__(self, descriptor: bool = True, descriptor_dim: int = DESCRIPTOR_DIM, batchnorm: bool = False):
        super().__init__()
        self.has_descriptor = descriptor
        c_in = 1
        hidden: dict[str, int] = {}
        for name, c_out in zip(ENCODER_LAYERS, ENCODER_CHANNELS):
            setattr(self, name, nn.Conv2d(c_in, c_out, 3, padding=1))
            hidden[name] = c_out
            c_in = c_out
        self.convPa = nn.Conv2d(c_in, 256, 3, padding=1)
        self.convPb = nn.Conv2d(256, CELL * CELL + 1, 1)
        hidden["convPa"] = 256
        if descriptor:
            self.convDa = nn.Conv2d(c_in, 256, 3, padding=1)
            self.convDb = nn.Conv2d(256, descriptor_dim, 1)
            hidden["convDa"] = 256
        self.bn = nn.ModuleDict({k: nn.BatchNorm2d(c) for k, c in hidden.items()}) if batchnorm else None

    def _hidden(self, name: str, x: torch.Tensor) -> torch.Tensor:
        x = getattr(self, name)(x)
        if self.bn is not None:
            x = self.bn[name](x)
        return F.relu(x)

    def encode(self, image: torch.Tensor) -> torch.Tensor:
        """B×1×H×W grayscale in [0, 1] → B×128×H/8×W/8 shared features."""
        x = image
        for i, name in enumerate(ENCODER_LAYERS):
            x = self._hidden(name, x)
            if i in (1, 3, 5):
                x = F.max_pool2d(x, 2)
        return x

    def detector_logits(self, feats: torch.Tensor) -> torch.Tensor:
        """Shared features → B×65×Hc×Wc cell logits (channel 64 is the dustbin)."""
        return self.convPb(self._hidden("convPa", feats))

    def dense_descriptors(self, feats: torch.Tensor) -> torch.Tensor:
        """Shared features → B×D×Hc×Wc L2-normalised cell descriptors."""
        if not self.has_descriptor:
            raise RuntimeError("this network was built without a descriptor head (MagicPoint)")
        return F.normalize(self.convDb(self._hidden("convDa", feats)), dim=1)

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """``logits`` (B×65×Hc×Wc), ``heatmap`` (B×H×W, 8·Hc × 8·Wc) and, with a descriptor head,
        ``descriptors`` (B×D×Hc×Wc)."""
        feats = self.encode(image)
        logits = self.detector_logits(feats)
        out = {"logits": logits, "heatmap": logits_to_heatmap(logits)}
        if self.has_descriptor:
            out["descriptors"] = self.dense_descriptors(feats)
        return out


def fold_batchnorm(net: SuperPointNet) -> SuperPointNet:
    """An equivalent network in the public format: each batch norm (eval statistics) folded into
    the convolution before it."""
    out = SuperPointNet(
        descriptor=net.has_descriptor, descriptor_dim=net.convDb.out_channels if net.has_descriptor else DESCRIPTOR_DIM
    )
    state = {k: v.detach().clone() for k, v in net.state_dict().items() if not k.startswith("bn.")}
    if net.bn is not None:
        for name, module in net.bn.items():
            bn = cast(nn.BatchNorm2d, module)
            assert bn.running_var is not None and bn.running_mean is not None
            scale = bn.weight.detach() / torch.sqrt(bn.running_var + bn.eps)
            state[f"{name}.weight"] = state[f"{name}.weight"] * scale[:, None, None, None]
            state[f"{name}.bias"] = (state[f"{name}.bias"] - bn.running_mean) * scale + bn.bias.detach()
    out.load_state_dict(state)
    return out.eval()


def logits_to_heatmap(logits: torch.Tensor) -> torch.Tensor:
    """B×65×Hc×Wc cell logits → B×(8Hc)×(8Wc) per-pixel interest-point probability."""
    prob = torch.softmax(logits, dim=1)[:, :-1]
    return F.pixel_shuffle(prob, CELL)[:, 0]


def pad_to_cells(image: torch.Tensor) -> tuple[torch.Tensor, tuple[int, int]]:
    """Replicate-pad a B×C×H×W tensor on the bottom/right to a multiple of 8; returns (padded, (H, W))."""
    h, w = image.shape[-2:]
    ph, pw = (-h) % CELL, (-w) % CELL
    if ph or pw:
        image = F.pad(image, (0, pw, 0, ph), mode="replicate")
    return image, (h, w)


def nms_mask(heatmap: torch.Tensor, radius: int) -> torch.Tensor:
    """Boolean mask of local maxima of a (B×)H×W heatmap in a (2r+1)² window; radius 0 keeps all."""
    if radius <= 0:
        return torch.ones_like(heatmap, dtype=torch.bool)
    squeeze = heatmap.dim() == 2
    h = heatmap[None] if squeeze else heatmap
    pooled = F.max_pool2d(h[:, None], 2 * radius + 1, stride=1, padding=radius)[:, 0]
    mask = h == pooled
    return mask[0] if squeeze else mask


def heatmap_keypoints(
    heatmap: torch.Tensor,
    threshold: float = 0.0,
    nms_radius: int = 4,
    max_keypoints: int = -1,
    border: int = 0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Keypoints of one H×W heatmap: NMS, border removal, score > threshold, best ``max_keypoints``.

    Returns ``(xy (N×2 float, pixel centres at integer coordinates), scores (N,))`` sorted by score.
    """
    keep = nms_mask(heatmap, nms_radius) & (heatmap > threshold)
    if border > 0:
        keep[:border] = False
        keep[-border:] = False
        keep[:, :border] = False
        keep[:, -border:] = False
    ys, xs = torch.nonzero(keep, as_tuple=True)
    scores = heatmap[ys, xs]
    order = torch.argsort(scores, descending=True, stable=True)
    if max_keypoints > 0:
        order = order[:max_keypoints]
    xy = torch.stack([xs[order], ys[order]], -1).to(heatmap.dtype)
    return xy, scores[order]


def sample_descriptors(dense: torch.Tensor, xy: torch.Tensor, cell: int = CELL) -> torch.Tensor:
    """Bilinearly interpolate D×Hc×Wc cell descriptors at N pixel positions → N×D, L2-normalised.

    Cell ``(i, j)`` describes the 8×8 block whose centre is pixel ``(8j + 3.5, 8i + 3.5)``.
    """
    d, hc, wc = dense.shape
    if len(xy) == 0:
        return dense.new_zeros((0, d))
    gx = (xy[:, 0] + 0.5) / (cell * wc) * 2 - 1
    gy = (xy[:, 1] + 0.5) / (cell * hc) * 2 - 1
    grid = torch.stack([gx, gy], -1).to(dense.dtype)[None, None]
    desc = F.grid_sample(dense[None], grid, mode="bilinear", padding_mode="border", align_corners=False)
    return F.normalize(desc[0, :, 0].T, dim=1)


# -- checkpoints ---------------------------------------------------------------------------------


def expected_keys(descriptor: bool = True) -> list[str]:
    """State-dict keys of the public SuperPoint format (MagicPoint: ``descriptor=False``)."""
    layers = ENCODER_LAYERS + DETECTOR_LAYERS + (DESCRIPTOR_LAYERS if descriptor else ())
    return [f"{layer}.{p}" for layer in layers for p in ("weight", "bias")]


def _unwrap_state_dict(obj: object, path: Path) -> Mapping[str, torch.Tensor]:
    """Accept a bare state dict or one nested under ``state_dict``/``model``/``model_state_dict``."""
    if isinstance(obj, Mapping):
        found: Mapping = obj
        for key in ("state_dict", "model_state_dict", "model"):
            if key in found and isinstance(found[key], Mapping):
                found = found[key]
                break
        tensors = {str(k).removeprefix("module."): v for k, v in found.items() if isinstance(v, torch.Tensor)}
        if tensors:
            return tensors
    raise CheckpointError(f"{path}: not a SuperPoint checkpoint (no state dict of tensors found)")


def read_checkpoint(path: str | Path) -> dict[str, torch.Tensor]:
    """Read a state dict (float32) from ``path``; clear errors for missing or unreadable files."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"SuperPoint checkpoint not found: {path}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for corrupt files
        raise CheckpointError(f"{path}: cannot read checkpoint ({type(err).__name__}: {err})") from err
    return {k: v.float() for k, v in _unwrap_state_dict(obj, path).items()}


def load_into(model: SuperPointNet, state: Mapping[str, torch.Tensor], path: str | Path) -> SuperPointNet:
    """Load ``state`` into ``model`` strictly; errors name the file and every offending key."""
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    wrong = [
        f"{k} {tuple(state[k].shape)} (expected {tuple(v.shape)})"
        for k, v in own.items()
        if k in state and state[k].shape != v.shape
    ]
    if missing or unexpected or wrong:
        parts = []
        if missing:
            parts.append(f"missing keys: {', '.join(missing)}")
        if unexpected:
            parts.append(f"unexpected keys: {', '.join(unexpected)}")
        if wrong:
            parts.append(f"shape mismatch: {', '.join(wrong)}")
        raise CheckpointError(f"{path}: state dict does not fit SuperPoint ({'; '.join(parts)})")
    model.load_state_dict(dict(state))
    return model


def load_superpoint(path: str | Path, descriptor: bool | None = None) -> SuperPointNet:
    """A network with the weights of ``path``; ``descriptor=None`` infers SuperPoint vs MagicPoint."""
    state = read_checkpoint(path)
    if descriptor is None:
        descriptor = any(k.startswith("convD") for k in state)
    dim = state["convDb.weight"].shape[0] if descriptor and "convDb.weight" in state else DESCRIPTOR_DIM
    return load_into(SuperPointNet(descriptor=descriptor, descriptor_dim=dim), state, path).eval()


def save_state_dict(model: nn.Module, path: str | Path, half: bool = False) -> Path:
    """Save ``model``'s state dict in the public format (optionally float16), atomically."""
    from semloc.io.atomic import atomic_path

    state = {k: (v.half() if half else v.float()).contiguous() for k, v in model.state_dict().items()}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        torch.save(state, tmp)
        tmp.chmod(0o644)  # a shippable file, readable like any package data
    return path


def resolve_weights(weights: str, variant: str) -> Path:
    """The checkpoint to use: ``weights`` (a path) wins; else the packaged weights of ``variant``."""
    if weights:
        return Path(weights).expanduser()
    if not variant:
        raise CheckpointError(
            "SuperPoint needs weights: set weights=PATH to a checkpoint in the SuperPoint state-dict "
            f"format, or variant= one of the packaged models ({', '.join(PACKAGED_WEIGHTS)})"
        )
    if variant not in PACKAGED_WEIGHTS:
        raise CheckpointError(
            f"unknown SuperPoint variant '{variant}'; packaged: {', '.join(PACKAGED_WEIGHTS)} (or give weights=PATH)"
        )
    path = WEIGHTS_DIR / PACKAGED_WEIGHTS[variant]
    if not path.is_file():
        raise CheckpointError(
            f"packaged SuperPoint weights for variant '{variant}' not found: {path} "
            "(train them with `semloc train superpoint`, or give weights=PATH)"
        )
    return path


# -- extractor -----------------------------------------------------------------------------------


@EXTRACTORS.register("superpoint")
class SuperPoint(Extractor):
    """SuperPoint keypoints (heatmap NMS with ``nms_radius``, ``detection_threshold`` on the
    heatmap probability) and 256-D descriptors. Weights: ``weights`` = a checkpoint path in the
    public SuperPoint state-dict format, or ``variant`` = a packaged semloc model."""

    uses = ("nms_radius", "weights")

    name = "superpoint"
    family = "superpoint"
    unit_descriptors = True
    descriptor_dim = DESCRIPTOR_DIM
    uses_precision = True

    def __init__(self, conf: ExtractorConfig):
        super().__init__(conf)
        self.weights_path = resolve_weights(conf.weights, conf.variant)
        self.net = load_superpoint(self.weights_path, descriptor=True).to(conf.device)
        if self.net.convDb.out_channels != DESCRIPTOR_DIM:
            raise CheckpointError(
                f"{self.weights_path}: descriptor dimension {self.net.convDb.out_channels}, expected {DESCRIPTOR_DIM}"
            )
        logger.info("SuperPoint weights: %s", self.weights_path)

    def info(self) -> dict:
        out = super().info()
        out["weights_file"] = str(self.weights_path)
        return out

    def _extract(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        gray = image if image.ndim == 2 else image @ np.array([0.299, 0.587, 0.114], np.float32)
        tensor = torch.from_numpy(np.ascontiguousarray(gray, np.float32))[None, None].to(self.conf.device)
        with torch.inference_mode():
            padded, (h, w) = pad_to_cells(tensor)
            with autocast(self.precision, self.conf.device):
                out = self.net(padded)
            out = {k: v.float() for k, v in out.items()}  # keypoints and descriptor sampling in float32
            heatmap = out["heatmap"][0, :h, :w]
            # threshold 0 keeps every local maximum with a non-zero score (fixed top-k)
            xy, scores = heatmap_keypoints(
                heatmap,
                threshold=self.conf.detection_threshold,
                nms_radius=self.conf.nms_radius,
                max_keypoints=self.conf.max_keypoints,
                border=self.conf.remove_borders,
            )
            desc = sample_descriptors(out["descriptors"][0], xy)
        return xy.cpu().numpy(), scores.cpu().numpy(), desc.cpu().numpy()
