"""Run every configuration of an experiment, sharing upstream work, resumable after a crash.

Layout of an experiment folder::

    EXP_DIR/
      experiment.yaml          the experiment as loaded (all keys, defaults filled in)
      plan.json                every configuration: id, label, varied keys, full pipeline config
      work/                    the pipeline's stage cache, shared by all configurations: each stage
                               lives under work/<stage>/<hash of its and upstream configs>/, so two
                               configurations that differ only in the matcher share the features
      configs/<id>/run-<seed>/ per-run output; result.json marks the run finished (atomic write)
      analysis.json            rankings, significance, confidence intervals, combined results
      summary.md               the ranked tables as Markdown

A configuration's id is its readable label plus a hash of its full pipeline config, so editing the
base config never silently reuses results computed with another one.
"""

from __future__ import annotations

import importlib
import itertools
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from tqdm import tqdm

from semloc.config import ConfigError, apply_overrides, config_hash, deep_merge, load_config, save_yaml, to_dict
from semloc.experiments.config import ConfigurationSpec, ExperimentConfig
from semloc.experiments.records import RunRecord, load_record
from semloc.io.atomic import atomic_write_text

logger = logging.getLogger(__name__)


@dataclass
class Configuration:
    config_id: str
    label: str
    params: dict[str, Any]  # the dotted keys this configuration sets over the base
    pipeline_config: dict[str, Any]  # full config (before the per-run seed)

    def as_dict(self) -> dict:
        return {
            "config_id": self.config_id,
            "label": self.label,
            "params": self.params,
            "pipeline_config": self.pipeline_config,
        }


@dataclass
class RunRequest:
    """What a runner receives for one configuration × seed."""

    configuration: Configuration
    seed: int
    pipeline_config: dict[str, Any]  # with the seed applied
    dataset: str
    work_dir: Path  # shared stage cache
    run_dir: Path  # private folder of this run
    thresholds: list[list[float]]  # from the experiment ([] = the evaluation's defaults)
    conditions: list[str]


class Runner(Protocol):
    """Runs one configuration × seed and returns its record (without writing result.json)."""

    def validate(self, pipeline_config: dict[str, Any]) -> dict[str, Any]: ...

    def __call__(self, request: RunRequest) -> RunRecord: ...


def _format_value(v: Any) -> str:
    if isinstance(v, (list, tuple)):
        return "+".join(_format_value(x) for x in v) or "none"
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def make_label(params: dict[str, Any]) -> str:
    """``{'features.max_keypoints': 1024}`` → ``max_keypoints=1024`` (last key part only)."""
    if not params:
        return "base"
    return ",".join(f"{k.split('.')[-1]}={_format_value(v)}" for k, v in params.items())


def _safe_name(label: str, limit: int = 48) -> str:
    keep = "".join(ch if ch.isalnum() or ch in "-_=.," else "_" for ch in label)
    return keep[:limit].rstrip("_") or "config"


def _overrides(params: dict[str, Any]) -> list[str]:
    return [f"{k}={json.dumps(v)}" for k, v in params.items()]


def expand(exp: ExperimentConfig, base: dict[str, Any]) -> list[Configuration]:
    """Every configuration of ``exp``: the grid's combinations, then the explicit ones."""
    specs: list[tuple[str, dict[str, Any]]] = []
    if exp.include_base:
        specs.append(("base", {}))
    if exp.grid:
        keys = list(exp.grid)
        for combo in itertools.product(*(exp.grid[k] for k in keys)):
            params = dict(zip(keys, combo))
            specs.append((make_label(params), params))
    for spec in exp.configurations:
        spec = spec if isinstance(spec, ConfigurationSpec) else ConfigurationSpec(**spec)
        specs.append((spec.name or make_label(spec.set), dict(spec.set)))
    if not specs:
        specs.append(("base", {}))
    configs: list[Configuration] = []
    seen: dict[str, str] = {}
    for label, params in specs:
        full = apply_overrides(base, _overrides(params))
        digest = config_hash(full, 8)
        if digest in seen:
            raise ConfigError(f"configurations '{seen[digest]}' and '{label}' are identical")
        seen[digest] = label
        configs.append(Configuration(f"{_safe_name(label)}-{digest}", label, params, full))
    labels = [c.label for c in configs]
    dupes = sorted({x for x in labels if labels.count(x) > 1})
    if dupes:
        raise ConfigError(f"configuration names must be unique, repeated: {dupes}")
    return configs


def with_seed(conf: dict[str, Any], seed_keys: list[str], seed: int) -> dict[str, Any]:
    return apply_overrides(conf, [f"{k}={seed}" for k in seed_keys])


def load_runner(spec: str) -> Runner:
    """``''`` → semloc's pipeline runner; ``'pkg.module:name'`` → that callable (or class, instantiated)."""
    if not spec:
        from semloc.experiments.runner import PipelineRunner

        return PipelineRunner()
    if ":" not in spec:
        raise ConfigError(f"runner: expected 'module:function', got {spec!r}")
    mod_name, attr = spec.split(":", 1)
    try:
        obj = getattr(importlib.import_module(mod_name), attr)
    except (ImportError, AttributeError) as err:
        raise ConfigError(f"runner: cannot load {spec!r}: {err}") from err
    return obj() if isinstance(obj, type) else obj


def validate(runner: Runner, pipeline_config: dict[str, Any]) -> dict[str, Any]:
    """The runner's validated/completed config (runners without ``validate`` take it as is)."""
    fn = getattr(runner, "validate", None)
    return fn(pipeline_config) if fn is not None else dict(pipeline_config)


def load_experiment(source: str | Path | dict, overrides: list[str] | None = None) -> ExperimentConfig:
    return load_config(ExperimentConfig, source, overrides)


def base_config(exp: ExperimentConfig, runner: Runner) -> dict[str, Any]:
    """Preset (if any) ← ``base``, validated and completed with defaults by the runner."""
    start: dict[str, Any] = {}
    if exp.preset:
        preset_fn: Callable[[str], Any] | None = getattr(runner, "preset", None)
        if preset_fn is None:
            raise ConfigError(f"preset: runner {type(runner).__name__} has no presets")
        start = to_dict(preset_fn(exp.preset))
    return validate(runner, deep_merge(start, exp.base))


@dataclass
class ExperimentRun:
    exp_dir: Path
    configurations: list[Configuration]
    records: list[RunRecord]
    ran: list[tuple[str, int]]  # (config id, seed) computed in this invocation
    skipped: list[tuple[str, int]]  # already finished before
    failed: list[tuple[str, int, str]]


def result_path(exp_dir: Path, config_id: str, seed: int) -> Path:
    return exp_dir / "configs" / config_id / f"run-{seed}" / "result.json"


def _finished(path: Path, fingerprint: str) -> RunRecord | None:
    if not path.exists():
        return None
    try:
        record = load_record(path)
    except ValueError as err:
        logger.warning("%s; running it again", err)
        return None
    if record.fingerprint != fingerprint:
        logger.warning("%s was made with another config; running it again", path)
        return None
    return record


def run_experiment(
    exp: ExperimentConfig,
    exp_dir: str | Path,
    runner: Runner | None = None,
    progress: bool = True,
    fail_fast: bool = False,
    work_dir: str | Path | None = None,
) -> ExperimentRun:
    """Run (or resume) every configuration × seed of ``exp`` under ``exp_dir``; the pipeline's stage
    cache is ``work_dir`` (default ``exp_dir/work``: several experiments on one dataset can share one)."""
    exp_dir = Path(exp_dir)
    runner = runner or load_runner(exp.runner)
    base = base_config(exp, runner)
    configs = expand(exp, base)
    for c in configs:  # fail on a typo in a varied key before anything runs
        c.pipeline_config = validate(runner, c.pipeline_config)
    exp_dir.mkdir(parents=True, exist_ok=True)
    save_yaml(exp, exp_dir / "experiment.yaml")
    atomic_write_text(exp_dir / "plan.json", json.dumps([c.as_dict() for c in configs], indent=1))
    work_dir = Path(work_dir) if work_dir is not None else exp_dir / "work"
    seeds = exp.run_seeds()
    records: list[RunRecord] = []
    ran: list[tuple[str, int]] = []
    skipped: list[tuple[str, int]] = []
    failed: list[tuple[str, int, str]] = []
    pending: list[tuple[Configuration, int, dict[str, Any], str, Path]] = []
    for conf in configs:  # finished runs first, so the progress bar's ETA counts only real work
        for seed in seeds:
            seeded = validate(runner, with_seed(conf.pipeline_config, exp.seed_keys, seed))
            fingerprint = config_hash({"config": seeded, "seed": seed}, 16)
            out = result_path(exp_dir, conf.config_id, seed)
            done = _finished(out, fingerprint)
            if done is not None:
                records.append(done)
                skipped.append((conf.config_id, seed))
            else:
                pending.append((conf, seed, seeded, fingerprint, out))
    if skipped:
        logger.info("%d of %d runs finished before; %d to run", len(skipped), len(configs) * len(seeds), len(pending))
    bar = tqdm(pending, desc=f"{exp.name}: configurations", unit="run", disable=not progress)
    for conf, seed, seeded, fingerprint, out in bar:
        bar.set_postfix_str(f"{conf.label} seed={seed}"[:60])
        request = RunRequest(conf, seed, seeded, exp.dataset, work_dir, out.parent, exp.thresholds, exp.conditions)
        t0 = time.perf_counter()
        try:
            record = runner(request)
        except Exception as err:  # a failing configuration must not lose the others' results
            if fail_fast:
                raise
            logger.exception("configuration %s seed %d failed", conf.label, seed)
            failed.append((conf.config_id, seed, f"{type(err).__name__}: {err}"))
            continue
        record.config_id, record.label, record.seed = conf.config_id, conf.label, seed
        record.params, record.pipeline_config, record.fingerprint = conf.params, seeded, fingerprint
        record.timings.setdefault("total", time.perf_counter() - t0)
        record.save(out)  # atomic: this file marks the run finished
        records.append(record)
        ran.append((conf.config_id, seed))
    logger.info(
        "experiment %s: %d runs computed, %d already finished, %d failed", exp.name, len(ran), len(skipped), len(failed)
    )
    return ExperimentRun(exp_dir, configs, records, ran, skipped, failed)


def collect_records(exp_dir: str | Path) -> tuple[list[Configuration], list[RunRecord]]:
    """Configurations of ``plan.json`` and every finished run record under ``exp_dir``."""
    exp_dir = Path(exp_dir)
    plan_path = exp_dir / "plan.json"
    if not plan_path.exists():
        raise FileNotFoundError(f"{plan_path} not found: is {exp_dir} an experiment folder?")
    configs = [Configuration(**c) for c in json.loads(plan_path.read_text())]
    records = []
    for c in configs:
        for path in sorted((exp_dir / "configs" / c.config_id).glob("run-*/result.json")):
            records.append(load_record(path))
    return configs, records
