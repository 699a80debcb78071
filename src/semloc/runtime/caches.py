"""Where semloc and the libraries it runs keep their caches: under the user's cache folder, never
the system temp folder.

* :func:`cache_root` — ``$SEMLOC_CACHE_DIR``, else ``$XDG_CACHE_HOME/semloc``, else ``~/.cache/semloc``;
* :func:`route_library_caches` — points torch's compile caches there (``TORCHINDUCTOR_CACHE_DIR``,
  ``TRITON_CACHE_DIR``) unless the user set them. Importing torchvision imports ``torch._dynamo``,
  whose module-level ``DiskDynamoCache`` creates the inductor cache folder at import time — by
  default ``<temp>/torchinductor_<user>``, the empty folder a ``semloc run`` used to leave behind.
  The variables are read when that folder is first made, so :mod:`semloc` sets them when it is
  imported, before anything imports torch;
* :func:`cache_dir` — a named subfolder of the root (``onnx`` for exported models), created on demand.

This module imports nothing heavy.
"""

from __future__ import annotations

import os
from pathlib import Path

#: environment variable that moves every semloc cache (exported models, torch's compile caches)
CACHE_ENV = "SEMLOC_CACHE_DIR"
#: library cache variables routed under :func:`cache_root` → their subfolder
LIBRARY_CACHES = {"TORCHINDUCTOR_CACHE_DIR": "torchinductor", "TRITON_CACHE_DIR": "triton"}


def cache_root() -> Path:
    """semloc's cache folder (see the module docstring); not created here."""
    explicit = os.environ.get(CACHE_ENV)
    if explicit:
        return Path(explicit).expanduser().absolute()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return (base / "semloc").absolute()


def cache_dir(name: str) -> Path:
    """``cache_root() / name``, created if missing."""
    path = cache_root() / name
    path.mkdir(parents=True, exist_ok=True)
    return path


def route_library_caches() -> dict[str, str]:
    """Point the library cache variables that are unset at subfolders of :func:`cache_root`;
    returns the values in effect. Creates nothing (the libraries make their folders on use)."""
    root = cache_root()
    for var, sub in LIBRARY_CACHES.items():
        os.environ.setdefault(var, str(root / sub))
    return {var: os.environ[var] for var in LIBRARY_CACHES}
