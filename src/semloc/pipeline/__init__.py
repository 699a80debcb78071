"""The end-to-end pipeline: composed config, cached stages, ``run_pipeline``.

Names are imported on first use: reading or checking a config (``semloc.pipeline.config``) loads no
stage and no model code.
"""

from __future__ import annotations

from typing import Any

_LAZY = {
    "PipelineConfig": "semloc.pipeline.config",
    "QueryPairsConfig": "semloc.pipeline.config",
    "PipelineResult": "semloc.pipeline.run",
    "run_pipeline": "semloc.pipeline.run",
    "plan_stages": "semloc.pipeline.stages",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'semloc.pipeline' has no attribute {name!r}")


__all__ = list(_LAZY)
