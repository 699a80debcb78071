"""The evaluation's result: :class:`Metrics`, saved as ``evaluation/metrics.json`` (and, without the
per-query rows, in a run's ``result.json``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from semloc.evaluation.thresholds import Threshold, parse_thresholds
from semloc.io.records import JsonRecord, omit_none

ALL = "all"


@dataclass(eq=False)  # equality as a mapping: a Metrics equals the dict of its JSON
class Metrics(JsonRecord):
    """Recall per condition (and ``all``) at each threshold, median errors, counts, per-query rows.

    ``recall[condition][threshold label]`` is a fraction in [0, 1]; medians are over the queries
    with an estimate (None when there is none); ``num_missing`` counts queries without an estimate."""

    thresholds: list[list[float]]
    threshold_labels: list[str]
    recall: dict[str, dict[str, float]]
    median_translation_m: dict[str, float | None]
    median_rotation_deg: dict[str, float | None]
    num_queries: dict[str, int]
    num_missing: dict[str, int]
    translation_error: str = "center"
    queries: list[dict[str, Any]] = field(default_factory=list)
    files: dict[str, str] | None = omit_none()
    config: dict[str, Any] | None = omit_none()

    @property
    def conditions(self) -> list[str]:
        """The conditions evaluated, ``all`` last."""
        return [c for c in self.recall if c != ALL] + ([ALL] if ALL in self.recall else [])

    def threshold_list(self) -> list[Threshold]:
        return parse_thresholds(self.thresholds)

    def recall_at(self, threshold: Threshold | str | int, condition: str = ALL) -> float:
        """Recall (fraction) of ``condition`` at a threshold given as a :class:`Threshold`, its label
        or its index in :attr:`thresholds`."""
        if isinstance(threshold, int):
            label = self.threshold_labels[threshold]
        elif isinstance(threshold, Threshold):
            label = threshold.label
        else:
            label = threshold
        try:
            return float(self.recall[condition][label])
        except KeyError:
            raise KeyError(
                f"no recall for condition {condition!r} at {label!r} (have {self.conditions} at {self.threshold_labels})"
            ) from None

    def without_queries(self) -> Metrics:
        """A copy without the per-query rows (what ``result.json`` keeps)."""
        return Metrics.from_dict({**self.to_dict(), "queries": []})
