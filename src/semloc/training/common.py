"""Shared training plumbing: resumable checkpoints, thread limits, the record of config and seed."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import torch

from semloc.config import to_dict
from semloc.errors import CheckpointError
from semloc.io.atomic import atomic_path, atomic_write_text

logger = logging.getLogger(__name__)


def set_threads(num_threads: int) -> None:
    """Limit torch's intra-op threads (the machines are shared); 0 leaves torch's default."""
    if num_threads > 0:
        torch.set_num_threads(num_threads)


def autocast(precision: str):
    """Mixed-precision context for CPU training: ``bf16`` (2–3× faster on CPUs with AMX/AVX512-BF16)
    or ``fp32``."""
    if precision not in ("bf16", "fp32"):
        raise ValueError(f"precision must be bf16 or fp32, got {precision!r}")
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16")


#: key under which the run's config is stored, as a JSON string (no Python objects to unpickle)
_CONFIG_JSON = "config_json"


def save_training_state(path: Path, state: dict[str, Any]) -> None:
    """Atomically write a training checkpoint (model, optimizer, step, metrics, config).

    Only tensors, numbers, strings and containers of them are stored (the config as JSON text), so
    :func:`load_training_state` reads it with ``weights_only=True``: loading a checkpoint never runs code.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    state = dict(state)
    if "config" in state:
        state[_CONFIG_JSON] = json.dumps(state.pop("config"), sort_keys=True, default=str)
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def load_training_state(path: Path) -> dict[str, Any] | None:
    """The checkpoint at ``path`` or None if there is none yet.

    Read with ``weights_only=True``: a file holding any other Python object (a crafted pickle, or a
    checkpoint pickled with objects by another program) is refused with one line, and nothing in it runs.
    """
    if not path.is_file():
        return None
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        if "weights_only" in str(err) or "Unsupported global" in str(err) or "Unpickl" in type(err).__name__:
            reason = "it holds Python objects other than tensors and numbers, which are not loaded"
        raise CheckpointError(
            f"cannot read training checkpoint {path}: {reason}; delete it (or use another output) to restart"
        ) from None
    if not isinstance(state, dict) or "model" not in state:
        raise CheckpointError(f"{path} is not a semloc training checkpoint (no model state); delete it to restart")
    if _CONFIG_JSON in state:
        state["config"] = json.loads(state.pop(_CONFIG_JSON))
    return state


def check_same_config(saved: dict[str, Any] | None, conf: Any, path: Path, ignore: tuple[str, ...] = ()) -> None:
    """Refuse to resume a run whose recorded config differs (except keys in ``ignore``)."""
    if saved is None:
        return
    old = {k: v for k, v in saved.items() if k not in ignore}
    new = {k: v for k, v in to_dict(conf).items() if k not in ignore}
    if json.dumps(old, sort_keys=True, default=str) != json.dumps(new, sort_keys=True, default=str):
        diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
        raise CheckpointError(
            f"{path} was written with a different config (keys: {', '.join(diff)}); "
            "use another output folder or delete the checkpoint"
        )


class RunLog:
    """Append-only JSON-lines log of a training run (one record per evaluation)."""

    def __init__(self, path: Path):
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)

    def write(self, **record: Any) -> None:
        record.setdefault("time", time.strftime("%Y-%m-%dT%H:%M:%S"))
        with open(self.path, "a") as fh:
            fh.write(json.dumps(record, default=str) + "\n")


def write_run_record(path: Path, conf: Any, extra: dict[str, Any]) -> None:
    """``config.json`` of a run: the full config (with seed) and facts about the result."""
    atomic_write_text(path, json.dumps({"config": to_dict(conf), **extra}, indent=2, default=str))
