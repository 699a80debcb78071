"""One accuracy threshold: a query is localized at ``Threshold(d, θ)`` if its camera centre is within
``d`` metres of the truth and its rotation within ``θ`` degrees; ``θ`` None means translation only
(the 4Seasons convention; configuration files write it as ``[d, 0]``).

Every module that reads, labels or applies thresholds uses this type: the evaluation, the experiment
records and analyses, the reports. Its label (``0.25m,2deg`` / ``0.1m``) is the key of the recall
tables in ``metrics.json``, ``result.json`` and ``analysis.json``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple


class Threshold(NamedTuple):
    metres: float
    degrees: float | None = None  # None: translation only

    @classmethod
    def parse(cls, value: Threshold | Sequence[float | None]) -> Threshold:
        """``[0.25, 2]`` → ``Threshold(0.25, 2.0)``; ``[0.1, 0]``, ``[0.1, None]`` or ``[0.1]`` → translation only."""
        if isinstance(value, Threshold):
            return value
        items = list(value)
        if not items or items[0] is None:
            raise ValueError(f"threshold {items!r}: the translation threshold (metres) is required")
        if len(items) > 2:
            raise ValueError(f"threshold {items!r}: expected [metres, degrees]")
        metres = float(items[0])
        if not metres > 0:
            raise ValueError(f"threshold {items!r}: metres must be > 0")
        raw = items[1] if len(items) > 1 else None
        degrees = None if raw is None or float(raw) <= 0 else float(raw)
        return cls(metres, degrees)

    @property
    def label(self) -> str:
        """``0.25m,2deg`` or ``0.1m`` (translation only)."""
        return f"{self.metres:g}m,{self.degrees:g}deg" if self.degrees is not None else f"{self.metres:g}m"

    def as_list(self) -> list[float]:
        """The configuration-file form ``[metres, degrees]`` (degrees 0 = translation only)."""
        return [self.metres, 0.0 if self.degrees is None else self.degrees]

    def passes(self, t_err: float, r_err: float) -> bool:
        """Whether errors (metres, degrees) are within the threshold; infinite or NaN errors never are."""
        if not (math.isfinite(t_err) and t_err <= self.metres):
            return False
        return self.degrees is None or (math.isfinite(r_err) and r_err <= self.degrees)


def parse_thresholds(raw: Sequence[Threshold | Sequence[float | None]]) -> list[Threshold]:
    return [Threshold.parse(entry) for entry in raw]
