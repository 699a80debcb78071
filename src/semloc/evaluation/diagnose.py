"""Failure diagnosis: why each query of a run is not localized.

Every query with a ground-truth pose falls in one class at an accuracy threshold ``(d, θ)``:

- ``localized``: its estimate is within ``d`` metres and ``θ`` degrees of the truth (as the
  evaluation counts it, :class:`~semloc.evaluation.thresholds.Threshold`);
- ``good_retrieved``: failed although retrieval returned a *good* reference;
- ``retrieval_missed``: failed; a good reference exists in the map but retrieval did not return it;
- ``no_good_reference``: failed; no reference of the map is good for it.

A reference is *good* for a query when its camera centre is within ``good_distance_m`` of the
query's true centre and their optical axes (the cameras' z axes) differ by at most
``good_angle_deg``. Only references with a known pose can be good.

Per retrieved image the diagnosis keeps its rank, distance and axis angle to the true query
camera, the number of matches (None: the image was not matched, e.g. by progressive localization
that stopped early) and the PnP inliers of the accepted pose that come through it (None: no pose
was accepted). This module classifies given data; :mod:`semloc.pipeline.diagnose` reads a run folder.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from semloc.config import field, to_dict
from semloc.errors import SemlocError
from semloc.evaluation.evaluate import EvaluationConfig, evaluate
from semloc.evaluation.metrics import ALL
from semloc.evaluation.thresholds import Threshold
from semloc.geometry import Pose
from semloc.io.atomic import atomic_write_text

DIAGNOSIS_FILE = "diagnosis.json"

#: the classes, in table order, and their column titles
CLASSES: dict[str, str] = {
    "localized": "localized",
    "good_retrieved": "failed, good retrieved",
    "retrieval_missed": "failed, retrieval missed",
    "no_good_reference": "failed, no good reference",
}
FAILED = tuple(c for c in CLASSES if c != "localized")


class DiagnosisError(SemlocError, ValueError):
    """Input a diagnosis cannot be made from (no run folder, no ground truth, no retrieval); one line."""


@dataclass
class DiagnosisConfig:
    """Thresholds of the failure diagnosis (``semloc diagnose``)."""

    max_error_m: float = field(0.5, help="a query is localized within this camera-centre error (metres)")
    max_error_deg: float = field(5.0, help="... and this rotation error (degrees; <= 0: translation only)")
    good_distance_m: float = field(8.0, help="a good reference's camera centre is within this of the query's (m)")
    good_angle_deg: float = field(35.0, help="... and its optical axis within this angle of the query's (degrees)")
    by: str = field("condition", help="rows of the table: condition | sequence (e.g. the route: car / walk)")

    def __post_init__(self) -> None:
        for name in ("max_error_m", "good_distance_m", "good_angle_deg"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.by not in ("condition", "sequence"):
            raise ValueError(f"by must be condition or sequence, got {self.by!r}")

    @property
    def threshold(self) -> Threshold:
        return Threshold.parse([self.max_error_m, self.max_error_deg])


@dataclass
class QueryEvidence:
    """What a run did for one query: the retrieval list in rank order, the matches per matched
    reference (a reference not in ``matches`` was not matched), the accepted pose's inliers per
    reference (None: no accepted pose) and the localization log's counts."""

    name: str
    group: str
    retrieved: list[str]
    matches: dict[str, int] = dataclasses.field(default_factory=dict)
    inliers: dict[str, int] | None = None
    num_inliers: int = 0
    fallback: bool = False
    reason: str = ""


@dataclass
class RetrievedImage:
    name: str
    rank: int  # 1-based
    distance_m: float | None  # camera centre to the query's true centre; None: no reference pose
    angle_deg: float | None  # between the optical axes
    good: bool
    num_matches: int | None  # None: not matched
    num_inliers: int | None  # inliers of the accepted pose through this image; None: no accepted pose


@dataclass
class QueryDiagnosis:
    name: str
    group: str
    category: str
    t_err: float | None  # None: no estimate
    r_err: float | None
    first_good_rank: int | None  # rank of the first good reference in the retrieval list
    num_good_references: int  # good references in the whole map
    nearest_good: str | None  # the closest good reference of the map
    nearest_reference: str | None  # the closest reference of the map (good or not)
    nearest_distance_m: float | None
    nearest_angle_deg: float | None
    num_inliers: int
    fallback: bool
    reason: str
    retrieved: list[RetrievedImage] = dataclasses.field(default_factory=list)

    @property
    def failed(self) -> bool:
        return self.category != "localized"

    @property
    def first_good(self) -> str | None:
        """The first good reference retrieved, else the map's nearest good one."""
        if self.first_good_rank is not None:
            return self.retrieved[self.first_good_rank - 1].name
        return self.nearest_good


@dataclass
class Diagnosis:
    config: DiagnosisConfig
    queries: list[QueryDiagnosis]
    progressive: bool = False  # the run matched only some retrieved images
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)  # run folder, config hash, dataset ...

    def counts(self) -> dict[str, dict[str, int]]:
        """group → class → queries; groups sorted, ``all`` last."""
        out: dict[str, dict[str, int]] = {}
        for group in sorted({q.group for q in self.queries}) + [ALL]:
            rows = [q for q in self.queries if group in (ALL, q.group)]
            out[group] = {c: sum(q.category == c for q in rows) for c in CLASSES}
        return out

    def failures(self) -> list[QueryDiagnosis]:
        return [q for q in self.queries if q.failed]

    def to_dict(self) -> dict[str, Any]:
        return {
            "thresholds": to_dict(self.config),
            "classes": dict(CLASSES),
            "progressive": self.progressive,
            **self.meta,
            "counts": self.counts(),
            "queries": [dataclasses.asdict(q) for q in self.queries],
        }

    def save(self, path: str | Path) -> Path:
        return atomic_write_text(Path(path), json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> Diagnosis:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
            conf = DiagnosisConfig(**data["thresholds"])
            queries = [
                QueryDiagnosis(**{**q, "retrieved": [RetrievedImage(**r) for r in q["retrieved"]]})
                for q in data["queries"]
            ]
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
            raise DiagnosisError(f"{path}: not a diagnosis file ({err})") from None
        known = {"thresholds", "classes", "progressive", "counts", "queries"}
        meta = {k: v for k, v in data.items() if k not in known}
        return cls(conf, queries, bool(data.get("progressive", False)), meta)


class ReferenceViews:
    """Camera centres and optical axes of the posed references, for distance / angle look-ups."""

    def __init__(self, references: Mapping[str, Pose]):
        self.names = sorted(references)
        self.index = {n: i for i, n in enumerate(self.names)}
        poses = [references[n] for n in self.names]
        self.centres = np.stack([p.center for p in poses]) if poses else np.zeros((0, 3))
        self.axes = np.stack([p.R[2] for p in poses]) if poses else np.zeros((0, 3))

    def offsets(self, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
        """(centre distances in metres, optical-axis angles in degrees) of every reference to ``pose``."""
        dist = np.linalg.norm(self.centres - pose.center, axis=1)
        cos = np.clip(self.axes @ pose.R[2], -1.0, 1.0)
        return dist, np.degrees(np.arccos(cos))


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _category(localized: bool, first_good_rank: int | None, num_good: int) -> str:
    if localized:
        return "localized"
    if first_good_rank is not None:
        return "good_retrieved"
    return "retrieval_missed" if num_good else "no_good_reference"


def diagnose_query(
    evidence: QueryEvidence,
    truth: Pose,
    errors: tuple[float, float],
    views: ReferenceViews,
    conf: DiagnosisConfig,
) -> QueryDiagnosis:
    """The class of one query, its first good rank and what each retrieved image gave."""
    dist, angle = views.offsets(truth)
    good = (dist <= conf.good_distance_m) & (angle <= conf.good_angle_deg)
    retrieved = []
    for rank, name in enumerate(evidence.retrieved, 1):
        i = views.index.get(name)
        inliers = None if evidence.inliers is None or name not in evidence.matches else evidence.inliers.get(name, 0)
        retrieved.append(
            RetrievedImage(
                name,
                rank,
                None if i is None else float(dist[i]),
                None if i is None else float(angle[i]),
                i is not None and bool(good[i]),
                evidence.matches.get(name),
                inliers,
            )
        )
    first = next((r.rank for r in retrieved if r.good), None)
    good_idx = np.flatnonzero(good)
    nearest = int(np.argmin(dist)) if len(dist) else None
    t_err, r_err = errors
    return QueryDiagnosis(
        evidence.name,
        evidence.group,
        _category(conf.threshold.passes(t_err, r_err), first, len(good_idx)),
        _finite(t_err),
        _finite(r_err),
        first,
        int(len(good_idx)),
        views.names[int(good_idx[np.argmin(dist[good_idx])])] if len(good_idx) else None,
        None if nearest is None else views.names[nearest],
        None if nearest is None else float(dist[nearest]),
        None if nearest is None else float(angle[nearest]),
        evidence.num_inliers,
        evidence.fallback,
        evidence.reason,
        retrieved,
    )


def diagnose(
    evidence: Sequence[QueryEvidence],
    estimates: Mapping[str, Pose],
    truth: Mapping[str, Pose | None],
    references: Mapping[str, Pose | None],
    conf: DiagnosisConfig | None = None,
    progressive: bool = False,
) -> Diagnosis:
    """Classify every query of ``evidence`` that has a ground-truth pose in ``truth``.

    Errors are the evaluation's (:func:`~semloc.evaluation.evaluate.evaluate`: camera-centre
    distance and rotation angle, estimate names matched as it matches them; no estimate = failed).
    """
    conf = conf or DiagnosisConfig()
    known = {n: p for n, p in truth.items() if p is not None}
    posed_refs = {n: p for n, p in references.items() if p is not None}
    if not known:
        raise DiagnosisError("no query has a ground-truth pose: nothing to diagnose")
    if not posed_refs:
        raise DiagnosisError("no reference has a pose: good references cannot be found")
    wanted = {e.name: e for e in evidence if e.name in known}
    if not wanted:
        raise DiagnosisError("none of the run's queries has a ground-truth pose")
    metrics = evaluate(
        estimates, {n: known[n] for n in wanted}, conf=EvaluationConfig(thresholds=[conf.threshold.as_list()])
    )
    errors = {
        row["name"]: (
            math.inf if row["t_err"] is None else float(row["t_err"]),
            math.inf if row["r_err"] is None else float(row["r_err"]),
        )
        for row in metrics.queries
    }
    views = ReferenceViews(posed_refs)
    queries = [diagnose_query(wanted[n], known[n], errors[n], views, conf) for n in sorted(wanted)]
    return Diagnosis(conf, queries, progressive)


# -- tables --------------------------------------------------------------------------------------------


def _row(cells: Sequence[Any]) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def format_diagnosis_table(diagnosis: Diagnosis, title: str | None = None) -> str:
    """Markdown: one row per condition (or sequence), ``all`` last; queries per class."""
    header = [diagnosis.config.by, *CLASSES.values()]
    lines = [f"**{title}**", ""] if title else []
    lines += [_row(header), "|---|" + "---:|" * len(CLASSES)]
    for group, counts in diagnosis.counts().items():
        lines.append(_row([group, *(counts[c] for c in CLASSES)]))
    return "\n".join(lines)


def retrieved_summary(image: RetrievedImage) -> str:
    """``#2 ref/0003.png (good, 4.1 m, 12°): 230 matches, 41 inliers`` or ``...: not matched``."""
    where = "no pose" if image.distance_m is None else f"{image.distance_m:.1f} m, {image.angle_deg:.0f}°"
    good = "good, " if image.good else ""
    if image.num_matches is None:
        what = "not matched"
    else:
        inl = "" if image.num_inliers is None else f", {image.num_inliers} inliers"
        what = f"{image.num_matches} matches{inl}"
    return f"#{image.rank} {image.name} ({good}{where}): {what}"


def format_error(q: QueryDiagnosis) -> str:
    return "no estimate" if q.t_err is None or q.r_err is None else f"{q.t_err:.3g} m, {q.r_err:.3g}°"


def format_failures(diagnosis: Diagnosis) -> str:
    """Markdown: one row per failed query (class, error, first good rank, each retrieved image)."""
    header = ["query", diagnosis.config.by, "class", "error", "first good rank", "inliers", "retrieved"]
    lines = [_row(header), "|" + "---|" * len(header)]
    for q in diagnosis.failures():
        rank = "none" if q.first_good_rank is None else str(q.first_good_rank)
        lines.append(
            _row(
                [
                    q.name,
                    q.group,
                    CLASSES[q.category],
                    format_error(q),
                    rank,
                    q.num_inliers,
                    "; ".join(retrieved_summary(r) for r in q.retrieved) or "nothing retrieved",
                ]
            )
        )
    return "\n".join(lines)
