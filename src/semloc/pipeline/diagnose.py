"""``semloc diagnose``: the failure diagnosis (:mod:`semloc.evaluation.diagnose`) of a finished
``semloc run`` folder.

It reads what the run wrote — ``result.json`` (stage folders, poses, log), the retrieval pairs of
the ``query_pairs`` stage (the rank order), the matches of the ``query_matches`` stage (or, for a
progressive run, the pairs the localization matched on demand), the localization's ``log.jsonl``
and ``inliers.jsonl`` — and the dataset's query and reference poses (the folder recorded in
``result.json``, or the one given).
"""

from __future__ import annotations

import json
import logging
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from semloc.datasets.base import LocalizationDataset
from semloc.evaluation.diagnose import (
    DIAGNOSIS_FILE,
    Diagnosis,
    DiagnosisConfig,
    DiagnosisError,
    QueryEvidence,
    diagnose,
)
from semloc.io.h5 import EntryReader, names_to_pair
from semloc.io.inliers import read_inliers
from semloc.io.poses import read_submission
from semloc.pipeline.localize import read_log, retrieved_by_query

logger = logging.getLogger(__name__)


class RunFolder:
    """The files of one finished ``semloc run`` (its top output folder or a ``runs/<hash>/`` folder)."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        path = self.folder / "result.json"
        if not self.folder.is_dir():
            raise DiagnosisError(f"run folder not found: {self.folder}")
        if not path.is_file():
            raise DiagnosisError(f"{self.folder}: not a pipeline run folder (no result.json; see 'semloc run')")
        try:
            self.summary: dict[str, Any] = json.loads(path.read_text())
            self.stages: dict[str, dict[str, Any]] = self.summary["stages"]
        except (json.JSONDecodeError, KeyError, TypeError) as err:
            raise DiagnosisError(f"{path}: not a pipeline result ({err})") from None
        # the output folder holding the stage folders: OUTPUT/result.json or OUTPUT/runs/<hash>/result.json
        self.root = self.folder.parent.parent if self.folder.parent.name == "runs" else self.folder

    @property
    def config_hash(self) -> str:
        return str(self.summary.get("config_hash", ""))

    def stage_dir(self, stage: str) -> Path:
        info = self.stages.get(stage)
        if info is None:
            raise DiagnosisError(f"{self.folder}/result.json: the run has no {stage} stage")
        recorded = Path(info["dir"])
        # a run written with a relative --output records relative folders: fall back on the layout
        return recorded if recorded.is_dir() else self.root / stage / str(info.get("hash", recorded.name))

    def stage_output(self, stage: str, key: str, default: str | None = None) -> Path:
        folder = self.stage_dir(stage)
        marker = folder / "stage.json"
        if not marker.is_file():
            raise DiagnosisError(f"{marker} not found: the {stage} stage of the run did not finish")
        outputs = json.loads(marker.read_text()).get("outputs", {})
        name = outputs.get(key, default)
        if name is None:
            raise DiagnosisError(f"{marker}: the {stage} stage has no output {key!r}")
        return folder / name

    def stage_config(self, stage: str) -> dict[str, Any]:
        marker = self.stage_dir(stage) / "stage.json"
        return dict(json.loads(marker.read_text()).get("key", {}).get("config", {})) if marker.is_file() else {}

    def file(self, key: str) -> Path:
        """A file named in result.json (``poses``, ``log``), found as :meth:`stage_dir` finds folders."""
        recorded = Path(self.summary[key])
        if recorded.is_file():
            return recorded
        if key == "poses" and (self.folder / "poses.txt").is_file():
            return self.folder / "poses.txt"
        return self.stage_output("localization", key)

    def retrieval_pairs(self) -> Path:
        if "query_pairs" not in self.stages:
            raise DiagnosisError(f"{self.folder}: the run has no retrieval (no query_pairs stage): nothing to diagnose")
        method = self.stage_config("query_pairs").get("method", "retrieval")
        if method != "retrieval":
            raise DiagnosisError(
                f"{self.folder}: the run has no retrieval (query_pairs.method is {method!r}): nothing to diagnose"
            )
        return self.stage_output("query_pairs", "pairs")

    @property
    def progressive(self) -> bool:
        return "query_matches" not in self.stages

    def matches_file(self) -> Path | None:
        """The matches of the query pairs: the query_matches stage's, or a progressive localization's."""
        if self.progressive:
            path = self.stage_output("localization", "matches", default="matches.h5")
        else:
            path = self.stage_output("query_matches", "matches")
        return path if path.is_file() else None


def load_run_dataset(run: RunFolder, dataset: str | Path | None = None) -> LocalizationDataset:
    """The dataset of a run: ``dataset`` when given, else the folder recorded in its result.json."""
    from semloc.datasets import load_dataset

    kind = "auto"
    if dataset is None:
        recorded = run.summary.get("dataset_root")
        if not recorded:
            raise DiagnosisError(
                f"{run.folder}/result.json does not name the dataset folder (a run of an older semloc): give --dataset"
            )
        dataset, kind = recorded, str(run.summary.get("dataset_kind") or "auto")
    if not Path(dataset).is_dir():
        raise DiagnosisError(f"dataset folder not found: {dataset}")
    return load_dataset(dataset, kind)


def _match_counts(matches: EntryReader | None, query: str, references: list[str]) -> dict[str, int]:
    """Matches per reference of ``references`` (a pair not in the file has none)."""
    out = {}
    for ref in references:
        count = 0
        if matches is not None:
            for key in (names_to_pair(query, ref), names_to_pair(ref, query)):
                if matches.has(key, "matches0"):
                    count = int(np.count_nonzero(matches.array(key, "matches0") >= 0))
                    break
        out[ref] = count
    return out


def run_evidence(run: RunFolder, groups: dict[str, str]) -> list[QueryEvidence]:
    """Per query of the localization log: its retrieval list, matches and inliers per reference."""
    log = read_log(run.file("log"))
    pairs = retrieved_by_query(run.retrieval_pairs())
    inliers_path = run.stage_output("localization", "inliers", default="inliers.jsonl")
    inliers = read_inliers(inliers_path)
    if not inliers_path.is_file():
        logger.warning("%s not found: inliers per retrieved image unknown", inliers_path)
    matches_path = run.matches_file()
    out = []
    reader = EntryReader(matches_path, "matches file") if matches_path is not None else None
    try:
        for name, res in sorted(log.items()):
            retrieved = pairs.get(name) or list(res.retrieved)
            # a progressive run matched only the references it used; the others were never matched
            used = set(res.matched)
            matched = [r for r in retrieved if r in used] if run.progressive else retrieved
            per_ref = None  # no accepted pose (a fallback), or no inliers file: unknown
            if not res.fallback and inliers_path.is_file():
                accepted = inliers.get(name)
                per_ref = dict(Counter(accepted.reference_names())) if accepted is not None else {}
            out.append(
                QueryEvidence(
                    name,
                    groups.get(name, ""),
                    retrieved,
                    _match_counts(reader, name, matched),
                    per_ref,
                    res.num_inliers,
                    res.fallback,
                    res.reason,
                )
            )
    finally:
        if reader is not None:
            reader.close()
    return out


def diagnose_run(
    folder: str | Path, dataset: str | Path | LocalizationDataset | None = None, conf: DiagnosisConfig | None = None
) -> Diagnosis:
    """The diagnosis of the run in ``folder`` against the poses of ``dataset`` (default: its own)."""
    conf = conf or DiagnosisConfig()
    run = RunFolder(folder)
    ds = dataset if isinstance(dataset, LocalizationDataset) else load_run_dataset(run, dataset)
    truth = {q.name: q.pose for q in ds.queries}
    if not any(p is not None for p in truth.values()):
        raise DiagnosisError(f"dataset {ds.root}: no query has a ground-truth pose: nothing to diagnose")
    groups = {q.name: (q.condition if conf.by == "condition" else q.sequence) for q in ds.queries}
    evidence = run_evidence(run, groups)
    strangers = [e.name for e in evidence if e.name not in truth]
    if strangers:
        raise DiagnosisError(
            f"dataset {ds.root} does not hold the run's query {strangers[0]!r} ({len(strangers)} of "
            f"{len(evidence)}): give the dataset the run localized with --dataset"
        )
    refs = {r.name: r.pose for r in ds.references}
    diagnosis = diagnose(evidence, read_submission(run.file("poses")), truth, refs, conf, run.progressive)
    diagnosis.meta = {
        "run": str(run.folder.resolve()),
        "config_hash": run.config_hash,
        "dataset": str(Path(ds.root).resolve()),
        "image_dir": str(Path(ds.image_dir).resolve()),
    }
    return diagnosis


def write_diagnosis(diagnosis: Diagnosis, folder: str | Path, output: str | Path | None = None) -> Path:
    """Save ``diagnosis`` as ``folder/diagnosis.json`` (or ``output``: a .json file or a folder)."""
    path = Path(output) if output is not None else Path(folder) / DIAGNOSIS_FILE
    if path.suffix != ".json":
        path = path / DIAGNOSIS_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    return diagnosis.save(path)
