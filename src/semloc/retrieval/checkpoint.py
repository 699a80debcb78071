"""The slot for a learned global descriptor loaded from a user-given checkpoint.

Declared interface: a global-descriptor model maps one image's input to one vector,

* ``input="descriptors"``: the image's local descriptors as a ``1×N×D`` float32 tensor (normalised as
  ``RetrievalConfig.local_norm`` says) → ``1×G``;
* ``input="image"``: the RGB image as a ``1×3×H×W`` float32 tensor in [0, 1] (longest side
  ``RetrievalConfig.image_resize``) → ``1×G``.

The output is L2-normalised by semloc. Two checkpoint files are accepted:

1. a **semloc checkpoint**, written by :func:`save_checkpoint`: ``torch.save`` of
   ``{"semloc_global_descriptor": {"arch": NAME, "input": ..., **constructor kwargs}, "state_dict": ...}``
   where ``NAME`` is registered in :data:`ARCHITECTURES` (``netvlad``: a trained
   :class:`~semloc.retrieval.netvlad.NetVLAD` layer, kwargs ``num_clusters``, ``dim``). Loaded with
   ``weights_only=True`` (no code is unpickled);
2. a **torch.export archive** (``.pt2``, ``torch.export.save``) of any module with the interface above;
   its input kind comes from ``RetrievalConfig.checkpoint_input``.

Nothing is downloaded: the file must exist locally.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from semloc.errors import CheckpointError
from semloc.registry import Registry
from semloc.retrieval.netvlad import NetVLAD

#: name → constructor(**kwargs) of global-descriptor architectures a semloc checkpoint may name
ARCHITECTURES: Registry[Callable[..., nn.Module]] = Registry("global descriptor architecture")
ARCHITECTURES.register("netvlad")(NetVLAD)

_META_KEY = "semloc_global_descriptor"


def save_checkpoint(path: str | Path, module: nn.Module, arch: str, input: str = "descriptors", **kwargs: Any) -> Path:
    """Save ``module``'s weights as a semloc checkpoint that :func:`load_global_model` can rebuild."""
    from semloc.io.atomic import atomic_path

    ARCHITECTURES.get(arch)  # fail early on an unknown name
    payload = {
        _META_KEY: {"arch": arch, "input": input, **kwargs},
        "state_dict": {k: v.detach().cpu() for k, v in module.state_dict().items()},
    }
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return Path(path)


class GlobalDescriptorModel:
    """A loaded checkpoint behind the declared interface: ``model(array) -> (G,) float32, L2-normalised``."""

    def __init__(self, module: Callable, input: str, source: Path, device: str = "cpu"):
        if input not in ("descriptors", "image"):
            raise CheckpointError(f"{source}: input must be 'descriptors' or 'image', got {input!r}")
        self.module, self.input, self.source, self.device = module, input, source, device

    @torch.no_grad()
    def __call__(self, x: np.ndarray) -> np.ndarray:
        t = torch.as_tensor(np.ascontiguousarray(x, np.float32), device=self.device)
        if self.input == "descriptors":
            if t.dim() != 2:
                raise ValueError(f"descriptor-input model expects N×D descriptors, got shape {tuple(t.shape)}")
            t = t[None]
        else:
            if t.dim() == 2:
                t = t[..., None].expand(-1, -1, 3)
            t = t.permute(2, 0, 1)[None]
        out = self.module(t)
        if isinstance(out, (tuple, list)):
            out = out[0]
        if not isinstance(out, torch.Tensor):
            raise CheckpointError(f"{self.source}: model returned {type(out).__name__}, expected a tensor")
        v = out.detach().float().reshape(-1).cpu().numpy()
        if not np.all(np.isfinite(v)):
            raise CheckpointError(f"{self.source}: model returned non-finite values")
        return v / max(float(np.linalg.norm(v)), 1e-12)


def load_global_model(path: str | Path, input: str = "descriptors", device: str = "cpu") -> GlobalDescriptorModel:
    """Load a checkpoint (see the module docstring); ``input`` applies to ``.pt2`` archives only."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"global descriptor checkpoint not found: {path}")
    if path.suffix == ".pt2":
        try:
            module = torch.export.load(str(path)).module()
        except Exception as err:
            raise CheckpointError(f"{path}: not a readable torch.export archive ({err})") from err
        return GlobalDescriptorModel(module, input, path, device)
    try:
        payload = torch.load(path, map_location=device, weights_only=True)
    except Exception as err:
        raise CheckpointError(
            f"{path}: cannot read as a semloc checkpoint ({type(err).__name__}: {err}); "
            "save one with semloc.retrieval.checkpoint.save_checkpoint or export a .pt2 archive"
        ) from err
    if not isinstance(payload, dict) or _META_KEY not in payload or "state_dict" not in payload:
        keys = sorted(payload)[:8] if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(
            f"{path}: not a semloc global-descriptor checkpoint (expected keys '{_META_KEY}' and 'state_dict', got {keys})"
        )
    meta = dict(payload[_META_KEY])
    arch, ckpt_input = meta.pop("arch", None), meta.pop("input", "descriptors")
    try:
        module = ARCHITECTURES.get(str(arch))(**meta)
    except (KeyError, TypeError) as err:
        raise CheckpointError(f"{path}: cannot build architecture {arch!r} with {meta}: {err}") from err
    try:
        module.load_state_dict(payload["state_dict"], strict=True)
    except RuntimeError as err:
        raise CheckpointError(f"{path}: weights do not fit architecture {arch!r}: {err}") from err
    module.to(device).eval()
    return GlobalDescriptorModel(module, ckpt_input, path, device)
