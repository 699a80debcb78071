"""``semloc experiment cities``: every study on every city, then the pooled per-claim statistics.

Each city is a dataset folder, rendered by ``semloc synth`` first when it is missing or incomplete
(:func:`ensure_city`). Every study runs with semloc's study code on the city's one stage cache:
the filtering comparison, the masking combinations and the noisy-mask filtering through the
experiment framework (:func:`semloc.experiments.sweep.run_experiment`: a finished run's
``result.json`` is read back, not redone), the static-keypoint sweep through
:func:`semloc.experiments.filtering_sweep.run_filtering_sweep` (a finished point's row is read
back). Then :mod:`semloc.experiments.pooled` tests the thesis's claims across the cities.

Layout of the output folder::

    cities.yaml                     the cities file as loaded (every key, defaults filled in)
    cities/<city>/city.json         dataset folder, rendering, dynamic share of the query keypoints
    cities/<city>/work/             the city's stage cache, shared by all its studies
    cities/<city>/filtering/        experiment folders (plan.json, configs/<id>/run-<seed>/result.json,
    cities/<city>/masking/          analysis.json, summary.md; masking also masking_table.md)
    cities/<city>/noise/
    cities/<city>/filtering/compare/  compare.md / compare.json: inliers on dynamic objects (first seed)
    cities/<city>/sweep/            the sweep (points/<point>/result.json, sweep.csv, figures)
    cities/<city>/timings.json      per study: runs, compute seconds per stage (from the records)
    pooled.json, claims.md          the claims tested across every city
    timings.md                      the study's timings per city, study and stage
    invocations.jsonl               one line per invocation: runs computed and read back per study
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from semloc.config import ConfigError, deep_merge, load_config, read_yaml, replace, save_yaml, to_dict
from semloc.errors import SemlocError
from semloc.experiments.cities_config import CitiesConfig, CitySpec
from semloc.experiments.compare_filtering import filtering_experiment, variant_settings
from semloc.experiments.config import ConfigurationSpec, ExperimentConfig
from semloc.experiments.filtering_sweep import SweepConfig, point_name, row_record, run_filtering_sweep
from semloc.experiments.masking_study import masking_experiment, write_masking_table
from semloc.experiments.records import RunRecord
from semloc.experiments.sweep import collect_records, run_experiment
from semloc.io.atomic import atomic_write_text
from semloc.semantics.cityscapes import parse_groups

logger = logging.getLogger(__name__)

#: the experiment-framework studies (the sweep has its own runner)
EXPERIMENT_STUDIES = ("filtering", "masking", "noise")


def load_cities(path: str | Path, overrides: Sequence[str] = ()) -> CitiesConfig:
    return load_config(CitiesConfig, Path(path), list(overrides))


# -- the cities' datasets ------------------------------------------------------------------------


def _resolve(text: str, conf_dir: Path, key: str) -> Path:
    """A file named in the cities file: as given (absolute or from the current folder), else next to it."""
    path = Path(text)
    if path.is_absolute() or path.exists():
        return path
    if (conf_dir / path).exists():
        return conf_dir / path
    raise FileNotFoundError(f"{key}: {text} not found (looked in . and {conf_dir})")


def synth_config(spec: CitySpec, conf_dir: Path) -> Any:
    """The city's :class:`~semloc.synth.config.SynthConfig`: ``semloc synth --preset P --config F --seed S``."""
    from semloc.synth.config import SynthConfig, preset_dict

    data = preset_dict(spec.synth_preset)
    if spec.synth:
        data = deep_merge(data, read_yaml(_resolve(spec.synth, conf_dir, f"cities.{spec.name}.synth")))
    overrides = list(spec.synth_set) + ([f"seed={spec.seed}"] if spec.seed >= 0 else [])
    return load_config(SynthConfig, data, overrides)


def rendered(folder: Path, synth: Any) -> bool:
    """Whether ``folder`` holds the complete rendering of ``synth`` (same config, every frame)."""
    cfg = folder / "config.yaml"
    if not (folder / "dataset.json").exists() or not cfg.exists():
        return False
    if cfg.read_text() != yaml.safe_dump(to_dict(synth), sort_keys=False):
        return False
    frames = sum(seq.frames for seq in synth.sequences)
    return len(list((folder / "meta").glob("*/*.json"))) >= frames


def ensure_city(spec: CitySpec, conf_dir: Path) -> dict[str, Any]:
    """The city's dataset folder, rendered (or its rendering resumed) when it is not complete."""
    folder = Path(spec.dataset)
    info: dict[str, Any] = {"name": spec.name, "dataset": str(folder)}
    if not spec.synth_preset:
        if not folder.is_dir():
            raise FileNotFoundError(
                f"cities.{spec.name}.dataset: {folder} not found (and no synth_preset to render it)"
            )
        return {**info, "rendered_now": False}
    synth = synth_config(spec, conf_dir)
    info.update({"synth_preset": spec.synth_preset, "synth": spec.synth, "synth_seed": synth.seed})
    if rendered(folder, synth):
        return {**info, "rendered_now": False}
    import torchvision  # noqa: F401  -- first imported after an EGL context exists, it segfaults

    from semloc.synth.generate import generate

    logger.info("city %s: rendering %s (seed %d)", spec.name, folder, synth.seed)
    report = generate(synth, folder)
    return {
        **info,
        "rendered_now": True,
        "frames_rendered": report.frames_rendered,
        "render_seconds": round(report.seconds_world + report.seconds_frames, 1),
    }


# -- the studies ---------------------------------------------------------------------------------


def study_base(conf: CitiesConfig) -> dict[str, Any]:
    """The pipeline keys of every study: ground-truth labels, the dynamic groups, the file's base."""
    sem = {"semantics": {"segmentation": {"provider": "labels"}, "filter": {"groups": list(conf.groups)}}}
    return deep_merge(sem, conf.base)


def study_experiment(conf: CitiesConfig, study: str, city: str, dataset: str) -> ExperimentConfig:
    """The experiment of a framework study on one city."""
    base, name = study_base(conf), f"{conf.name}-{city}-{study}"
    if study == "filtering":
        f = conf.filtering
        return filtering_experiment(
            dataset, base, f.variants, f.runs, thresholds=conf.thresholds, name=name, preset=conf.preset
        )
    if study == "masking":
        m = conf.masking
        groups = parse_groups(m.groups)
        return masking_experiment(
            dataset, base, groups, m.runs, thresholds=conf.thresholds, name=name, preset=conf.preset
        )
    if study != "noise":
        raise ConfigError(f"studies: {study!r} is not an experiment-framework study")
    configs = [ConfigurationSpec("none", variant_settings("none"))]
    for level in conf.noise.levels:
        seg = {f"semantics.segmentation.{k}": v for k, v in level.segmentation().items()}
        configs += [ConfigurationSpec(f"{v}@{level.name}", {**variant_settings(v), **seg}) for v in conf.noise.variants]
    return ExperimentConfig(
        name=name,
        dataset=dataset,
        preset=conf.preset,
        base=base,
        configurations=configs,
        runs=conf.noise.runs,
        seed_keys=["seed", "semantics.segmentation.noise_seed"],
        thresholds=[list(t) for t in conf.thresholds],
    )


def pipeline_config(conf: CitiesConfig) -> Any:
    """The pipeline config the studies start from (preset ← base, as the experiment framework builds it)."""
    from semloc.pipeline.config import PipelineConfig
    from semloc.pipeline.presets import preset_dict

    data = deep_merge(preset_dict(conf.preset) if conf.preset else {}, study_base(conf))
    if conf.thresholds:
        data = deep_merge(data, {"evaluation": {"thresholds": [list(t) for t in conf.thresholds]}})
    return load_config(PipelineConfig, data)


@dataclass
class StudyRun:
    """What one study did on one city in this invocation."""

    computed: int = 0  # runs (or sweep points) computed now
    read_back: int = 0  # finished before, read back
    failed: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {"computed": self.computed, "read_back": self.read_back, "failed": self.failed, "seconds": self.seconds}


def run_framework_study(
    conf: CitiesConfig, study: str, city: str, dataset: str, city_dir: Path, progress: bool, fail_fast: bool
) -> tuple[StudyRun, list[RunRecord]]:
    """Run (or resume) a framework study on one city; writes its analysis (and masking table)."""
    from semloc.experiments.analysis import analyze, write_analysis

    exp = study_experiment(conf, study, city, dataset)
    folder = city_dir / study
    result = run_experiment(exp, folder, progress=progress, fail_fast=fail_fast, work_dir=city_dir / "work")
    run = StudyRun(len(result.ran), len(result.skipped), [f"{c} seed {s}: {e}" for c, s, e in result.failed])
    if result.records:
        b = conf.claims.bootstrap
        analysis = analyze(result.records, thresholds=exp.thresholds, n_resamples=b.n_resamples, level=b.level)
        analysis.experiment = exp.name
        write_analysis(folder, analysis, exp.name)
        if study == "masking":
            write_masking_table(folder, result.records)
    return run, result.records


def sweep_points(conf: CitiesConfig) -> list[str]:
    s = conf.sweep
    return [point_name(st, d, r) for r in range(s.runs) for d in s.dynamic_levels for st in s.static_levels]


def run_sweep_study(conf: CitiesConfig, dataset: Any, city_dir: Path) -> tuple[StudyRun, list[RunRecord]]:
    """Run (or resume) the static-keypoint sweep on one city; its points as run records."""
    s = conf.sweep
    sweep = SweepConfig(
        static_levels=list(s.static_levels),
        dynamic_levels=list(s.dynamic_levels),
        runs=s.runs,
        seed=s.seed,
        groups=list(conf.groups),
        keep_files=s.keep_files,
    )
    files = run_filtering_sweep(dataset, pipeline_config(conf), sweep, city_dir / "sweep", city_dir / "work")
    summary = json.loads(Path(files["summary"]).read_text())
    run = StudyRun(summary["points"]["computed"], summary["points"]["read_back"])
    return run, sweep_records(city_dir, conf)


def sweep_records(city_dir: Path, conf: CitiesConfig) -> list[RunRecord]:
    out = []
    for name in sweep_points(conf):
        path = city_dir / "sweep" / "points" / name / "result.json"
        if path.exists():
            out.append(row_record(json.loads(path.read_text())))
    return out


def dynamic_counts(conf: CitiesConfig, dataset: Any, city_dir: Path, records: list[RunRecord]) -> Path | None:
    """``filtering/compare/compare.md``: inliers and 3D points on dynamic objects per variant, for the
    first seed (:func:`~semloc.experiments.compare_filtering.compare_filtering` on the city's stage
    cache: the variants' stages are finished, only the counts are computed). Kept while its config
    and variants are unchanged."""
    from semloc.experiments.compare_filtering import compare_filtering
    from semloc.pipeline.config import PipelineConfig

    runs = sorted((r for r in records if r.label == "none"), key=lambda r: r.seed)
    if not runs:
        return None
    pconf = load_config(PipelineConfig, runs[0].pipeline_config)
    if conf.thresholds:
        pconf = replace(pconf, {"evaluation": {"thresholds": [list(t) for t in conf.thresholds]}})
    out = city_dir / "filtering" / "compare"
    done = out / "compare.json"
    variants = list(conf.filtering.variants)
    if done.exists():
        old = json.loads(done.read_text())
        if old.get("config") == to_dict(pconf) and [v["variant"] for v in old.get("variants", [])] == variants:
            return out / "compare.md"
    compare_filtering(dataset, pconf, out, variants, list(conf.groups), pipeline_dir=city_dir / "work")
    return out / "compare.md"


# -- records, shares and timings -------------------------------------------------------------------


def city_records(conf: CitiesConfig, city_dir: Path) -> dict[str, dict[str, list[RunRecord]]]:
    """study -> label -> the finished runs of one city, read from its folders."""
    out: dict[str, dict[str, list[RunRecord]]] = {}
    for study in conf.studies:
        if study == "sweep":
            records = sweep_records(city_dir, conf)
        elif (city_dir / study / "plan.json").exists():
            records = collect_records(city_dir / study)[1]
        else:
            continue
        for r in records:
            out.setdefault(study, {}).setdefault(r.label, []).append(r)
    return out


def dynamic_share(city_dir: Path) -> dict[str, Any] | None:
    """Share of the query keypoints on dynamic objects: from the sweep's statistics, else the comparison's."""
    summary = city_dir / "sweep" / "summary.json"
    if summary.exists():
        q = json.loads(summary.read_text())["keypoints"]["queries"]
        return {"dynamic": q["dynamic"], "total": q["total"], "images": q["images"], "source": "sweep"}
    compare = city_dir / "filtering" / "compare" / "compare.json"
    if compare.exists():
        for v in json.loads(compare.read_text())["variants"]:
            if v["variant"] == "none":
                return {"dynamic": v["dynamic_query_keypoints"], "total": v["query_keypoints"], "source": "compare"}
    return None


def study_timings(records: Sequence[RunRecord]) -> dict[str, Any]:
    """Compute seconds of a study's runs, as each record logged them when it was computed: the total
    and the sum per stage (stages a run found finished, e.g. shared features, count zero there)."""
    stages: dict[str, float] = {}
    for r in records:
        for k, v in r.timings.items():
            if k.startswith("stage."):
                stages[k[len("stage.") :]] = stages.get(k[len("stage.") :], 0.0) + float(v)
    total = sum(float(r.timings.get("total", 0.0)) for r in records)
    return {"runs": len(records), "total_s": round(total, 1), "stages_s": {k: round(v, 1) for k, v in stages.items()}}


def timings_markdown(timings: dict[str, dict[str, Any]]) -> str:
    """City × study table of compute seconds, with the main stages."""
    stages = sorted({s for by_study in timings.values() for t in by_study.values() for s in t["stages_s"]})
    lines = [
        "| city | study | runs | compute [s] | " + " | ".join(stages) + " |",
        "|---|---|---|---|" + "---|" * len(stages),
    ]
    for city, by_study in timings.items():
        for study, t in by_study.items():
            cells = [f"{t['stages_s'].get(s, 0.0):.0f}" for s in stages]
            lines.append(f"| {city} | {study} | {t['runs']} | {t['total_s']:.0f} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# -- the whole study -----------------------------------------------------------------------------


def run_city(
    conf: CitiesConfig, spec: CitySpec, conf_dir: Path, out: Path, progress: bool = True, fail_fast: bool = False
) -> dict[str, Any]:
    """Render (if needed) and run every study of ``conf`` on one city; returns what it did."""
    from semloc.datasets import load_dataset

    city_dir = out / "cities" / spec.name
    info = ensure_city(spec, conf_dir)
    dataset = load_dataset(spec.dataset)
    did: dict[str, Any] = {}
    for study in conf.studies:
        t0 = time.perf_counter()
        try:
            if study == "sweep":
                run, records = run_sweep_study(conf, dataset, city_dir)
            else:
                run, records = run_framework_study(conf, study, spec.name, spec.dataset, city_dir, progress, fail_fast)
                if study == "filtering" and conf.filtering.dynamic_counts and records:
                    dynamic_counts(conf, dataset, city_dir, records)
        except Exception as err:  # one study failing must not lose the other studies and cities
            if fail_fast:
                raise
            logger.exception("city %s: study %s failed", spec.name, study)
            run, records = StudyRun(failed=[f"{type(err).__name__}: {err}"]), []
        run.seconds = round(time.perf_counter() - t0, 1)
        did[study] = run.as_dict()
        logger.info(
            "city %s, %s: %d computed, %d read back (%.0f s)",
            spec.name,
            study,
            run.computed,
            run.read_back,
            run.seconds,
        )
    info["dynamic_share"] = dynamic_share(city_dir)
    atomic_write_text(city_dir / "city.json", json.dumps(info, indent=1))
    return {"city": info, "studies": did}


def write_pooled_outputs(conf: CitiesConfig, out: Path) -> dict[str, Any]:
    """``pooled.json``, ``claims.md`` and ``timings.md`` from the records on disk."""
    from semloc.experiments.claims import thesis_claims
    from semloc.experiments.pooled import pooled_claims, write_pooled

    records: dict[str, dict[str, dict[str, list[RunRecord]]]] = {}
    timings: dict[str, dict[str, Any]] = {}
    cities: dict[str, Any] = {}
    found = {spec.name: city_records(conf, out / "cities" / spec.name) for spec in conf.cities}
    if not any(runs for by_study in found.values() for labels in by_study.values() for runs in labels.values()):
        raise SemlocError(
            f"{out}: no finished runs to pool (no study of {', '.join(found)} has records under {out / 'cities'}); "
            "run without --pooled-only first, or give the study's --output"
        )
    for spec in conf.cities:
        city_dir = out / "cities" / spec.name
        by_study = found[spec.name]
        for study, labels in by_study.items():
            records.setdefault(study, {})[spec.name] = labels
        timings[spec.name] = {s: study_timings([r for rs in ls.values() for r in rs]) for s, ls in by_study.items()}
        atomic_write_text(city_dir / "timings.json", json.dumps(timings[spec.name], indent=1))
        info = city_dir / "city.json"
        cities[spec.name] = json.loads(info.read_text()) if info.exists() else {"dataset": spec.dataset}
        cities[spec.name]["artifacts"] = _city_artifacts(by_study)
    pooled = pooled_claims(thesis_claims(conf), records, conf.claims)
    pooled.update({"name": conf.name, "city_info": cities, "timings": timings})
    tmd = timings_markdown(timings)
    atomic_write_text(out / "timings.md", tmd)
    write_pooled(out, pooled, shares_markdown(cities) + "\nCompute time per city and study [s]:\n\n" + tmd)
    return pooled


def _city_artifacts(by_study: dict[str, dict[str, list[RunRecord]]]) -> dict[str, str]:
    """Image and label folders of a city (for the report's gallery), from any of its records."""
    for labels in by_study.values():
        for runs in labels.values():
            for r in runs:
                if r.artifacts.get("image_dir"):
                    return {k: r.artifacts[k] for k in ("image_dir", "label_dir") if r.artifacts.get(k)}
    return {}


def shares_markdown(cities: dict[str, Any]) -> str:
    lines = ["Dynamic share of the query keypoints per city (human + vehicle, Eq. 10.1):", ""]
    lines += ["| city | dataset | query keypoints | on dynamic objects |", "|---|---|---|---|"]
    for name, info in cities.items():
        share = info.get("dynamic_share")
        cell = "—" if not share else f"{share['dynamic']:,} ({100 * share['dynamic'] / max(1, share['total']):.2f} %)"
        total = "—" if not share else f"{share['total']:,}"
        lines.append(f"| {name} | `{info.get('dataset', '')}` | {total} | {cell} |")
    return "\n".join(lines) + "\n"


def run_cities(
    conf: CitiesConfig,
    conf_dir: str | Path,
    out: str | Path,
    only: Sequence[str] = (),
    progress: bool = True,
    fail_fast: bool = False,
    run: bool = True,
) -> dict[str, Any]:
    """Run (or resume) every study on every city (``only``: these cities), then pool; returns the
    pooled result. ``run=False`` only pools the records already on disk."""
    out, conf_dir = Path(out), Path(conf_dir)
    unknown = sorted(set(only) - {c.name for c in conf.cities})
    if unknown:
        raise ConfigError(
            f"--cities: {', '.join(unknown)} not in the cities file ({', '.join(c.name for c in conf.cities)})"
        )
    did = []
    if run:
        out.mkdir(parents=True, exist_ok=True)
        save_yaml(conf, out / "cities.yaml")
        for spec in conf.cities:
            if not only or spec.name in only:
                did.append(run_city(conf, spec, conf_dir, out, progress, fail_fast))
        line = {"time": f"{_dt.datetime.now(_dt.UTC):%Y-%m-%dT%H:%M:%SZ}", "cities": did}
        with open(out / "invocations.jsonl", "a") as fh:
            fh.write(json.dumps(line) + "\n")
    pooled = write_pooled_outputs(conf, out)
    pooled["invocation"] = did
    return pooled
