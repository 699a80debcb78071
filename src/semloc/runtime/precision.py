"""Numeric precision of the learned models, decided in one place.

``precision`` in the extractor and matcher configs is ``auto``, ``float32``, ``bfloat16`` or
``float16``. ``auto`` resolves at run time (:func:`resolve_precision`):

* CUDA device: ``bfloat16`` where the GPU supports it, else ``float16``;
* CPU with native bf16 arithmetic (the ``amx_bf16`` or ``avx512_bf16`` flags in ``/proc/cpuinfo``,
  or torch's own probe when torch is loaded): ``bfloat16``;
* anything else: ``float32`` (bf16 is emulated there and slower than float32).

The *resolved* value is what enters a stage's cache key (:func:`resolved_config`) and what the
features/matches files and the per-query log record, so a cache made in bf16 is never reused for a
float32 run. This module loads nothing heavy at import; CUDA probing imports torch on demand.
"""

from __future__ import annotations

import functools
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from semloc.config import to_dict

PRECISIONS = ("auto", "float32", "bfloat16", "float16")
#: CPU flags that mean native bf16 arithmetic (matrix tiles or AVX-512 dot products)
BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")


class PrecisionError(ValueError):
    """An unknown precision name."""


def check_precision(value: str, key: str = "precision") -> str:
    if value not in PRECISIONS:
        raise PrecisionError(f"{key} must be one of {'|'.join(PRECISIONS)}, got {value!r}")
    return value


@functools.lru_cache(maxsize=1)
def cpu_flags() -> frozenset[str]:
    """The CPU feature flags of the first processor in ``/proc/cpuinfo`` (empty where unreadable)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        if line.startswith(("flags", "Features")):
            return frozenset(line.split(":", 1)[1].split())
    return frozenset()


@dataclass(frozen=True)
class CpuPeak:
    """What ``threads`` cores of this CPU can compute in float32 at most: ``threads`` × 2 FMA units ×
    (8 lanes with AVX2, 16 with AVX-512) × 2 flop × ``clock_ghz``, the clock from BogoMIPS / 2 unless
    given. The compute-bound time of a model is its FLOPs ÷ this (the benchmarks' bound column)."""

    gflops: float
    threads: int
    lanes: int
    clock_ghz: float
    model: str

    def bound_seconds(self, flops: float) -> float:
        return flops / 1e9 / self.gflops

    def describe(self) -> str:
        isa = "AVX-512" if self.lanes == 16 else "AVX2"
        return (
            f"{self.model}; {isa}, native bf16: {cpu_supports_bf16()}; {self.threads} threads; peak "
            f"{self.gflops:.0f} GFLOP/s float32 ({self.threads} × 2 FMA × {self.lanes} lanes × 2 × {self.clock_ghz:.2f} GHz)"
        )


def cpu_peak(threads: int, clock_ghz: float = 0.0) -> CpuPeak:
    """This CPU's float32 peak for ``threads`` threads (see :class:`CpuPeak`)."""
    try:
        info = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        info = []
    if clock_ghz <= 0:
        bogomips = [float(line.split(":")[1]) for line in info if line.startswith("bogomips")]
        clock_ghz = bogomips[0] / 2000 if bogomips else 2.0
    model = next((line.split(":", 1)[1].strip() for line in info if line.startswith("model name")), "unknown CPU")
    lanes = 16 if "avx512f" in cpu_flags() else 8
    return CpuPeak(threads * 2 * lanes * 2 * clock_ghz, threads, lanes, clock_ghz, model)


def cpu_supports_bf16() -> bool:
    """Whether this CPU has native bf16 arithmetic (AMX-BF16 or AVX-512-BF16)."""
    if any(flag in cpu_flags() for flag in BF16_CPU_FLAGS):
        return True
    torch = sys.modules.get("torch")  # only ask torch when it is loaded anyway
    cpu = getattr(torch, "cpu", None) if torch is not None else None
    for probe in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"):
        fn = getattr(cpu, probe, None)
        if fn is not None:
            try:
                if fn():
                    return True
            except RuntimeError:
                pass
    return False


def _cuda_precision() -> str:
    import torch

    if not torch.cuda.is_available():
        return "float32"
    return "bfloat16" if torch.cuda.is_bf16_supported() else "float16"


def resolve_precision(precision: str, device: str = "cpu") -> str:
    """``auto`` → the precision this machine runs best (see the module docstring); others unchanged."""
    check_precision(precision)
    if precision != "auto":
        return precision
    if str(device).startswith("cuda"):
        return _cuda_precision()
    if str(device) == "cpu" and cpu_supports_bf16():
        return "bfloat16"
    return "float32"


def resolved_config(conf: Any) -> dict[str, Any]:
    """A config dataclass as a dict with its ``precision`` resolved (for cache keys and records)."""
    data = to_dict(conf)
    if "precision" in data:
        data["precision"] = resolve_precision(str(data["precision"]), str(data.get("device", "cpu")))
    return data
