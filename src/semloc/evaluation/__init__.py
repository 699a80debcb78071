"""Localization evaluation: recall at (m, °) thresholds per condition, median errors, per-query CSV.

from semloc.evaluation import EvaluationConfig, evaluate, format_recall_table
metrics = evaluate(estimates, gt, conditions, EvaluationConfig.aachen(), output_dir)
print(format_recall_table(metrics))
"""

from semloc.evaluation.evaluate import (
    EVALUATION_PRESETS,
    EvaluationConfig,
    evaluate,
    format_recall_table,
    read_conditions,
    threshold_label,
)
from semloc.evaluation.metrics import Metrics
from semloc.evaluation.thresholds import Threshold

__all__ = [
    "EVALUATION_PRESETS",
    "EvaluationConfig",
    "Metrics",
    "Threshold",
    "evaluate",
    "format_recall_table",
    "read_conditions",
    "threshold_label",
]
