"""Helpers shared by the torch-based extractors (ALIKED, DISK, XFeat).

* :func:`cached_model` keeps one loaded network per process and key (loading the packaged
  weights takes a noticeable fraction of a second per model), so building many extractors with
  the same variant — e.g. one per configuration of a sweep — loads the weights once.
* :func:`image_tensor` turns the base class's float32 image into a ``1×C×H×W`` tensor.

Torch's thread count is left as the user set it (``torch.set_num_threads`` or ``OMP_NUM_THREADS``).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
import torch

logger = logging.getLogger(__name__)

M = TypeVar("M", bound=torch.nn.Module)

_MODELS: dict[tuple, torch.nn.Module] = {}
_LOCK = threading.Lock()


def cached_model(key: tuple, loader: Callable[[], M]) -> M:
    """The network stored under ``key``, loaded with ``loader()`` (then ``.eval()``) on first use.

    Cached networks are shared between extractor instances: they must not be mutated per
    configuration (keep per-configuration state, such as detector settings, in the extractor).
    """
    with _LOCK:
        model = _MODELS.get(key)
        if model is None:
            t0 = time.perf_counter()
            model = loader().eval()
            for p in model.parameters():
                p.requires_grad_(False)
            _MODELS[key] = model
            logger.debug("loaded %s in %.2f s", key, time.perf_counter() - t0)
        return model  # type: ignore[return-value]


def clear_model_cache() -> None:
    """Forget all cached networks (frees their memory)."""
    with _LOCK:
        _MODELS.clear()


_AUTOCAST_DTYPES = {"bfloat16": torch.bfloat16, "float16": torch.float16}


def autocast(precision: str, device: str | torch.device) -> contextlib.AbstractContextManager[Any]:
    """``torch.autocast`` for a resolved precision (``bfloat16``/``float16``); float32: a no-op."""
    dtype = _AUTOCAST_DTYPES.get(precision)
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type=torch.device(device).type, dtype=dtype)


def _float32_forward(forward: Callable[..., Any], device_type: str) -> Callable[..., Any]:
    def run(*args: Any, **kwargs: Any) -> Any:
        args = tuple(a.float() if isinstance(a, torch.Tensor) and a.is_floating_point() else a for a in args)
        with torch.autocast(device_type=device_type, enabled=False):
            return forward(*args, **kwargs)

    return run


def keep_float32(model: torch.nn.Module, class_names: tuple[str, ...], device_type: str = "cpu") -> int:
    """Run every submodule whose class is named in ``class_names`` in float32 even under autocast
    (for ops without a bf16 kernel, e.g. torchvision's CPU ``deform_conv2d``). Wraps those
    instances' ``forward`` once (idempotent; a no-op outside autocast); returns how many."""
    count = 0
    for module in model.modules():
        if type(module).__name__ in class_names and not getattr(module, "_semloc_float32", False):
            vars(module)["forward"] = _float32_forward(module.forward, device_type)
            vars(module)["_semloc_float32"] = True
            count += 1
    return count


def image_tensor(image: np.ndarray, device: str | torch.device) -> torch.Tensor:
    """H×W×3 or H×W float32 [0, 1] numpy image → 1×C×H×W float tensor on ``device``."""
    arr = image[..., None] if image.ndim == 2 else image
    return torch.from_numpy(np.ascontiguousarray(arr.transpose(2, 0, 1), dtype=np.float32))[None].to(device)


def to_numpy(tensor: torch.Tensor) -> np.ndarray:
    return tensor.detach().to("cpu", torch.float32).numpy()


def empty_features(descriptor_dim: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(keypoints 0×2, scores 0, descriptors 0×D) for an image without detections."""
    return np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros((0, descriptor_dim), np.float32)
