"""What one finished run (configuration × seed) leaves behind: per-query errors and recalls.

A run's ``result.json`` is written atomically when the run is complete; its existence is what marks
the run finished, so a crash or kill leaves either no file or a complete one.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from semloc.evaluation.thresholds import Threshold, parse_thresholds
from semloc.io.atomic import atomic_write_text

#: Aachen-style (metres, degrees) thresholds, the evaluation default when none are given
DEFAULT_THRESHOLDS: list[Threshold] = [Threshold(0.25, 2.0), Threshold(0.5, 5.0), Threshold(5.0, 10.0)]


@dataclass
class QueryOutcome:
    name: str
    condition: str
    t_err: float  # metres; inf when not localized / no estimate
    r_err: float  # degrees; inf when not localized
    fallback: bool = False
    extra: dict[str, Any] = field(default_factory=dict)  # e.g. inliers, retrieved images

    def succeeds(self, thresholds: Sequence[Threshold]) -> list[bool]:
        """Within each threshold (:meth:`Threshold.passes`)."""
        return [Threshold.parse(th).passes(self.t_err, self.r_err) for th in thresholds]


def threshold_label(t: float, r: float | None) -> str:
    """``0.25m,2deg`` / ``0.1m``: :attr:`Threshold.label`."""
    return Threshold.parse((t, r)).label


def normalize_thresholds(raw: Sequence[Sequence[float | None]]) -> list[Threshold]:
    """``[[0.25, 2], [0.1, 0]]`` → ``[Threshold(0.25, 2.0), Threshold(0.1, None)]`` (degrees <= 0 or
    None: translation only, the convention of :mod:`semloc.evaluation.evaluate`)."""
    return parse_thresholds(raw)


@dataclass
class RunRecord:
    """Everything later analysis and the report need from one configuration × seed."""

    config_id: str
    label: str
    seed: int
    params: dict[str, Any]
    pipeline_config: dict[str, Any]
    thresholds: list[Threshold]
    queries: list[QueryOutcome]
    artifacts: dict[str, str] = field(default_factory=dict)  # results file, per-query log, stage dirs
    timings: dict[str, float] = field(default_factory=dict)
    fingerprint: str = ""  # hash of the full pipeline config + seed that produced it

    def conditions(self) -> list[str]:
        return sorted({q.condition for q in self.queries})

    def success(self, condition: str | None = None) -> tuple[list[str], np.ndarray]:
        """(query names, successes (queries × thresholds)) for one condition or all queries."""
        qs = [q for q in self.queries if condition is None or q.condition == condition]
        qs.sort(key=lambda q: q.name)
        arr = np.array([q.succeeds(self.thresholds) for q in qs], dtype=bool).reshape(len(qs), len(self.thresholds))
        return [q.name for q in qs], arr

    def recall(self, condition: str | None = None) -> list[float]:
        _, s = self.success(condition)
        return (100.0 * s.mean(axis=0)).tolist() if len(s) else [float("nan")] * len(self.thresholds)

    def to_json(self) -> dict:
        return {
            "config_id": self.config_id,
            "label": self.label,
            "seed": self.seed,
            "params": self.params,
            "pipeline_config": self.pipeline_config,
            "thresholds": [[t, r] for t, r in self.thresholds],  # degrees None = translation only
            "recall": {c: self.recall(c) for c in self.conditions()},
            "queries": [
                {
                    "name": q.name,
                    "condition": q.condition,
                    "t_err": _finite_or_none(q.t_err),
                    "r_err": _finite_or_none(q.r_err),
                    "fallback": q.fallback,
                    **({"extra": q.extra} if q.extra else {}),
                }
                for q in self.queries
            ],
            "artifacts": self.artifacts,
            "timings": self.timings,
            "fingerprint": self.fingerprint,
        }

    @classmethod
    def from_json(cls, data: dict) -> RunRecord:
        return cls(
            config_id=data["config_id"],
            label=data["label"],
            seed=int(data["seed"]),
            params=data.get("params", {}),
            pipeline_config=data.get("pipeline_config", {}),
            thresholds=normalize_thresholds(data["thresholds"]),
            queries=[
                QueryOutcome(
                    q["name"],
                    q.get("condition", ""),
                    _inf_if_none(q.get("t_err")),
                    _inf_if_none(q.get("r_err")),
                    bool(q.get("fallback", False)),
                    q.get("extra", {}),
                )
                for q in data["queries"]
            ],
            artifacts=data.get("artifacts", {}),
            timings=data.get("timings", {}),
            fingerprint=data.get("fingerprint", ""),
        )

    def save(self, path: str | Path) -> Path:
        return atomic_write_text(path, json.dumps(self.to_json(), indent=1))


def load_record(path: str | Path) -> RunRecord:
    path = Path(path)
    try:
        return RunRecord.from_json(json.loads(path.read_text()))
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{path}: not a valid run record: {err}") from err


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _inf_if_none(x: Any) -> float:
    if x is None or x == "":
        return math.inf
    v = float(x)
    return v if math.isfinite(v) else math.inf
