"""FLOPs of a call, for the compute-bound column of the benchmarks.

torch's ``FlopCounterMode`` counts matrix products and convolutions, and fused attention on CUDA,
but has no formula for the CPU's fused attention kernel
(``aten._scaled_dot_product_flash_attention_for_cpu``, what ``scaled_dot_product_attention`` runs on
the CPU): LightGlue's and LighterGlue's self-attention would count as free. :func:`count_flops` adds
it: ``2·L·S·E`` for the scores and ``2·L·S·Ev`` for the weighted sum, per batch and head (softmax and
masking not counted, as torch does not count them elsewhere).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any


def attention_flops(query: Sequence[int], key: Sequence[int], value: Sequence[int]) -> int:
    """FLOPs of ``softmax(q kᵀ) v`` for shapes ``(..., L, E)``, ``(..., S, E)``, ``(..., S, Ev)``."""
    batch = math.prod(query[:-2])
    length, dim = query[-2], query[-1]
    return 2 * batch * length * key[-2] * dim + 2 * batch * length * key[-2] * value[-1]


def _cpu_attention(query: Any, key: Any, value: Any, *args: Any, out_shape: Any = None, **kwargs: Any) -> int:
    return attention_flops(query, key, value)


def count_flops(fn: Callable[[], Any]) -> int:
    """The FLOPs torch's counter sees while ``fn()`` runs, the CPU's fused attention included."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    mapping: dict[Any, Any] = {}
    op = getattr(torch.ops.aten, "_scaled_dot_product_flash_attention_for_cpu", None)
    if op is not None:
        mapping[op] = _cpu_attention
    with FlopCounterMode(display=False, custom_mapping=mapping) as counter:
        fn()
    return int(counter.get_total_flops())
