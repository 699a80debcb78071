"""Helpers shared by the torch-based extractors (ALIKED, DISK, XFeat).

* :func:`cached_model` keeps one loaded network per process and key (loading the packaged
  weights takes a noticeable fraction of a second per model), so building many extractors with
  the same variant — e.g. one per configuration of a sweep — loads the weights once.
* :func:`image_tensor` turns the base class's float32 image into a ``1×C×H×W`` tensor.

Torch's thread count is left as the user set it (``torch.set_num_threads`` or ``OMP_NUM_THREADS``).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import TypeVar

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


def image_tensor(image: np.ndarray, device: str | torch.device) -> torch.Tensor:
    """H×W×3 or H×W float32 [0, 1] numpy image → 1×C×H×W float tensor on ``device``."""
    arr = image[..., None] if image.ndim == 2 else image
    return torch.from_numpy(np.ascontiguousarray(arr.transpose(2, 0, 1), dtype=np.float32))[None].to(device)


def to_numpy(tensor: torch.Tensor) -> np.ndarray:
    return tensor.detach().to("cpu", torch.float32).numpy()


def empty_features(descriptor_dim: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(keypoints 0×2, scores 0, descriptors 0×D) for an image without detections."""
    return np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros((0, descriptor_dim), np.float32)
