"""The inlier correspondences of localized queries: ``inliers.jsonl`` next to a localization log.

One JSON object per query, appended as queries finish (like ``log.jsonl``; a truncated last line
from a killed run is skipped when reading)::

    {"query": "q/0001.png",
     "references": ["r/0003.png", "r/0004.png"],   # the reference images the inliers come through
     "keypoint":  [12, 40, ...],                    # query keypoint index (into its features file)
     "point3D":   [981, 77, ...],                   # 3D point id of the reference model
     "reference": [0, 1, ...]}                      # index into "references"

Only the RANSAC inliers of the accepted pose are listed; a query whose pose fell back has none.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np

logger = logging.getLogger(__name__)

INLIERS_FILE = "inliers.jsonl"


@dataclass
class QueryInliers:
    """Inlier 2D–3D correspondences of one query."""

    query: str
    references: list[str] = field(default_factory=list)
    keypoint: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    point3D: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    reference: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def __post_init__(self) -> None:
        self.keypoint = np.asarray(self.keypoint, np.int64).reshape(-1)
        self.point3D = np.asarray(self.point3D, np.int64).reshape(-1)
        self.reference = np.asarray(self.reference, np.int64).reshape(-1)
        n = len(self.keypoint)
        if len(self.point3D) != n or len(self.reference) != n:
            raise ValueError(
                f"inliers of {self.query}: {n} keypoints, {len(self.point3D)} 3D points, {len(self.reference)} references"
            )
        if n and (self.reference.min() < 0 or self.reference.max() >= len(self.references)):
            raise ValueError(f"inliers of {self.query}: a reference index is outside the {len(self.references)} names")

    def __len__(self) -> int:
        return len(self.keypoint)

    def reference_names(self) -> list[str]:
        """The reference image of every inlier."""
        return [self.references[i] for i in self.reference]

    def to_json(self) -> str:
        return json.dumps(
            {
                "query": self.query,
                "references": list(self.references),
                "keypoint": self.keypoint.tolist(),
                "point3D": self.point3D.tolist(),
                "reference": self.reference.tolist(),
            }
        )


def write_inliers(fh: IO[str], inliers: QueryInliers) -> None:
    """Append one query's line to an open ``inliers.jsonl`` and flush it."""
    fh.write(inliers.to_json() + "\n")
    fh.flush()


def read_inliers(path: str | Path) -> dict[str, QueryInliers]:
    """query name → :class:`QueryInliers` (the last line of a query wins; broken lines are skipped)."""
    path = Path(path)
    out: dict[str, QueryInliers] = {}
    if not path.exists():
        return out
    for k, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            data = json.loads(line)
            entry = QueryInliers(
                data["query"], list(data["references"]), data["keypoint"], data["point3D"], data["reference"]
            )
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
            logger.warning("%s:%d: ignoring an unreadable line (%s)", path, k, err)
            continue
        out[entry.query] = entry
    return out
