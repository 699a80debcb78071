"""The multi-city experiment file: cities, the studies run on each, and the pooled statistics.

A cities file looks like (``benchmarks/cities/claims.yaml`` is the five-city one)::

    name: claims
    preset: synth-small               # pipeline preset of every study ('' = the built-in defaults)
    base: {}                          # pipeline keys merged over the preset, for every study
    cities:
      - {name: small, dataset: data/cities/small, synth_preset: small, seed: 0}
      - {name: busy, dataset: data/cities/busy, synth_preset: small, synth: busy.yaml}
      - {name: aachen, dataset: /data/aachen}          # an existing dataset folder
    studies: [filtering, masking, sweep, noise]
    filtering: {variants: [none, query-drop, reference-drop, both-drop, query-weight], runs: 1}
    masking: {groups: hvsn, runs: 1}
    sweep: {static_levels: [1.0, 0.95, ...], dynamic_levels: [1.0, 0.0], runs: 3}
    noise: {variants: [query-drop], levels: [{name: mild, noise_dilate: 2}, ...]}
    claims: {alpha: 0.05, sweep_levels: [1.0, 0.3, 0.2, 0.1]}

See ``docs/experiments.md`` (section "Every study on every city") for every key.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from semloc.config import ConfigError, field
from semloc.experiments.compare_filtering import DEFAULT_VARIANTS, parse_variant
from semloc.experiments.config import BootstrapConfig
from semloc.experiments.filtering_sweep import DEFAULT_STATIC_LEVELS
from semloc.semantics.cityscapes import parse_groups

#: the studies a cities file can run on every city
STUDIES = ("filtering", "masking", "sweep", "noise")


@dataclass
class CitySpec:
    """One city: a dataset folder, rendered by ``semloc synth`` when it is missing."""

    name: str = field("", help="city name (folder name of its records; unique)")
    dataset: str = field("", help="dataset folder (relative: to the current folder); rendered there when missing")
    synth_preset: str = field(
        "", help="synth size preset (tiny | small | full) to render the city with; '' = an existing folder only"
    )
    synth: str = field(
        "", help="`semloc synth --config` YAML merged over the preset (relative: to the cities file's folder)"
    )
    seed: int = field(-1, help="synth seed (-1 = the synth config's / preset's)")
    synth_set: list[str] = field([], help="more synth overrides, KEY=VALUE each")

    def __post_init__(self) -> None:
        if not self.name or any(ch in self.name for ch in "/\\ "):
            raise ConfigError(f"name: a city needs a name without slashes or spaces, got {self.name!r}")
        if not self.dataset:
            raise ConfigError(f"dataset: city {self.name} names no dataset folder")
        if (self.synth or self.seed >= 0 or self.synth_set) and not self.synth_preset:
            raise ConfigError(f"synth_preset: city {self.name} has synth settings but no size preset (tiny/small/full)")


@dataclass
class FilteringStudy:
    """The dynamic-filtering comparison (thesis §10.6): one pipeline run per variant."""

    variants: list[str] = field(list(DEFAULT_VARIANTS), help="none | <query|reference|both>-<drop|weight>")
    runs: int = field(1, help="seeded repetitions (seeds 0 .. runs-1 go to the pipeline's seed)")
    dynamic_counts: bool = field(
        True, help="also write compare.md (inliers and 3D points on dynamic objects) from the first seed's runs"
    )

    def __post_init__(self) -> None:
        for v in self.variants:
            parse_variant(v)
        if "none" not in self.variants:
            raise ConfigError("filtering.variants: needs 'none' (the baseline every variant is tested against)")
        if self.runs < 1:
            raise ConfigError(f"filtering.runs: must be at least 1, got {self.runs}")


@dataclass
class MaskingStudy:
    """The 15 masking combinations (thesis Table 8.1) and the unmasked baseline."""

    groups: str = field("hvsn", help="groups combined (aliases or names, e.g. hvsn or human,vehicle)")
    runs: int = field(1, help="seeded repetitions of every combination")

    def __post_init__(self) -> None:
        parse_groups(self.groups)
        if self.runs < 1:
            raise ConfigError(f"masking.runs: must be at least 1, got {self.runs}")


@dataclass
class SweepStudy:
    """The static-keypoint sweep (thesis §10.3): static share × dynamic share × seeded runs."""

    static_levels: list[float] = field(DEFAULT_STATIC_LEVELS, help="shares of static query keypoints kept")
    dynamic_levels: list[float] = field([1.0, 0.0], help="shares of dynamic query keypoints kept")
    runs: int = field(3, help="repetitions; run r draws its subsets (and RANSAC) with seed + r")
    seed: int = field(0, help="seed of run 0")
    keep_files: bool = field(False, help="keep each point's subsampled features and matches (see semantics sweep)")

    def __post_init__(self) -> None:
        if self.runs < 1:
            raise ConfigError(f"sweep.runs: must be at least 1, got {self.runs}")
        for v in list(self.static_levels) + list(self.dynamic_levels):
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"sweep: keypoint shares must lie in [0, 1], got {v}")


@dataclass
class NoiseLevel:
    """One segmentation-noise level: keys of the ``noisy`` provider (semantics.segmentation.noise_*)."""

    name: str = field("", help="label of the level (the variant is named <variant>@<name>)")
    noise_dilate: int = field(0, help="grow (> 0) or shrink (< 0) every object mask by this many px")
    noise_drop_prob: float = field(0.0, help="probability of dropping a whole instance")
    noise_confuse_prob: float = field(0.0, help="probability of relabelling an instance to another class")

    def __post_init__(self) -> None:
        if not self.name or "@" in self.name:
            raise ConfigError(f"noise.levels: each level needs a name without '@', got {self.name!r}")

    def segmentation(self) -> dict[str, Any]:
        return {
            "provider": "noisy",
            "noise_dilate": self.noise_dilate,
            "noise_drop_prob": self.noise_drop_prob,
            "noise_confuse_prob": self.noise_confuse_prob,
        }


def _default_levels() -> list[NoiseLevel]:
    return [
        NoiseLevel("mild", noise_dilate=2, noise_drop_prob=0.1, noise_confuse_prob=0.05),
        NoiseLevel("strong", noise_dilate=-3, noise_drop_prob=0.3, noise_confuse_prob=0.2),
    ]


@dataclass
class NoiseStudy:
    """Filtering with degraded masks (the ``noisy`` provider), against the unfiltered baseline."""

    variants: list[str] = field(["query-drop"], help="filtering variants run at every noise level")
    levels: list[NoiseLevel] = dataclasses.field(
        default_factory=_default_levels, metadata={"help": "noise levels (name + noisy provider keys)"}
    )
    runs: int = field(1, help="seeded repetitions; the run's seed is also the noise seed")

    def __post_init__(self) -> None:
        for v in self.variants:
            if v == "none":
                raise ConfigError("noise.variants: 'none' is the baseline (always run); list filtering variants")
            parse_variant(v)
        names = [lv.name for lv in self.levels]
        if not names or len(set(names)) != len(names):
            raise ConfigError(f"noise.levels: need at least one level, with distinct names, got {names}")
        if self.runs < 1:
            raise ConfigError(f"noise.runs: must be at least 1, got {self.runs}")


@dataclass
class ClaimsConfig:
    """The pooled statistics over every city (semloc.experiments.pooled)."""

    alpha: float = field(0.05, help="significance level of the Holm-adjusted tests")
    bootstrap: BootstrapConfig = field(BootstrapConfig(), help="bootstrap confidence intervals of the effects")
    margin: float = field(
        2.0, help="non-inferiority margin in percentage points ('at least as good' claims: CI lower bound >= -margin)"
    )
    sweep_levels: list[float] = field([1.0, 0.3, 0.2, 0.1], help="static shares of the sweep tested as claim rows")
    error_cap: float = field(100.0, help="Wilcoxon: position error (m) of a query that is not localized, and the cap")
    gallery: int = field(6, help="failure gallery: queries filtering wins and loses, per filtering row")

    def __post_init__(self) -> None:
        if not 0 < self.alpha < 1:
            raise ConfigError(f"claims.alpha: must be in (0, 1), got {self.alpha}")
        if self.margin < 0 or self.error_cap <= 0:
            raise ConfigError("claims.margin must be >= 0 and claims.error_cap > 0")


@dataclass
class CitiesConfig:
    """Every study on every city, then the pooled per-claim statistics."""

    name: str = field("cities", help="study name (report title; default output folder experiments/<name>)")
    preset: str = field("", help="pipeline preset of every study ('' = the built-in defaults)")
    base: dict[str, Any] = field({}, help="pipeline keys merged over the preset (every study, every city)")
    cities: list[CitySpec] = field([], help="the cities (name, dataset, optional synth config to render it)")
    studies: list[str] = field(list(STUDIES), help=f"studies to run on every city: {', '.join(STUDIES)}")
    filtering: FilteringStudy = field(FilteringStudy(), help="the dynamic-filtering comparison")
    masking: MaskingStudy = field(MaskingStudy(), help="the masking combinations")
    sweep: SweepStudy = field(SweepStudy(), help="the static-keypoint sweep")
    noise: NoiseStudy = field(NoiseStudy(), help="filtering with segmentation noise")
    claims: ClaimsConfig = field(ClaimsConfig(), help="pooled statistics")
    thresholds: list[list[float]] = field([], help="[metres, degrees] thresholds ([] = the evaluation's)")
    groups: list[str] = field(["human", "vehicle"], help="dynamic groups of every study (Eq. 10.1)")

    def __post_init__(self) -> None:
        if not self.cities:
            raise ConfigError("cities: the file names no city")
        names = [c.name for c in self.cities]
        if len(set(names)) != len(names):
            raise ConfigError(f"cities: names must be unique, got {names}")
        unknown = [s for s in self.studies if s not in STUDIES]
        if unknown or not self.studies:
            raise ConfigError(f"studies: use some of {', '.join(STUDIES)}, got {self.studies}")
        for t in self.thresholds:
            if len(t) != 2:
                raise ConfigError(f"thresholds: each entry is [metres, degrees], got {t}")
        self.groups = parse_groups(self.groups)
