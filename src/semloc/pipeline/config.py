"""The pipeline configuration: one dataclass composed of every stage's config."""

from __future__ import annotations

from dataclasses import dataclass

from semloc.config import ConfigError, FieldValueError, field, from_dict
from semloc.evaluation.evaluate import EvaluationConfig
from semloc.features.base import EXTRACTORS, ExtractorConfig
from semloc.features.normalize import NormalizeConfig
from semloc.localization.config import LocalizationConfig
from semloc.matching.base import MATCHERS, MatcherConfig
from semloc.pairs.config import PairsConfig
from semloc.reconstruction.config import MappingConfig
from semloc.retrieval.config import RetrievalConfig
from semloc.runtime.executor import ExecutorConfig
from semloc.semantics.config import SemanticsConfig

QUERY_PAIR_METHODS = ("retrieval", "poses", "exhaustive")


@dataclass
class QueryPairsConfig:
    """Where the query → reference pairs come from."""

    method: str = field(
        "retrieval", help="retrieval (global descriptors) | poses (oracle: GT query poses, for debugging) | exhaustive"
    )
    max_angle: float = field(0.0, help="poses: max viewing-angle difference (degrees); 0 = no limit")

    def __post_init__(self) -> None:
        if self.method not in QUERY_PAIR_METHODS:
            raise ValueError(f"query_pairs.method must be one of {'|'.join(QUERY_PAIR_METHODS)}, got {self.method!r}")


@dataclass
class PipelineConfig:
    """Every stage of ``semloc run``; see docs/pipeline.md for the stage layout on disk."""

    features: ExtractorConfig = field(ExtractorConfig(), help="local features of references and queries")
    normalize: NormalizeConfig = field(
        NormalizeConfig(), help="photo normalization before extraction (query photos by default); off by default"
    )
    matching: MatcherConfig = field(MatcherConfig(), help="pairwise matcher")
    reference_pairs: PairsConfig = field(PairsConfig(), help="which reference images are matched for the model")
    mapping: MappingConfig = field(MappingConfig(), help="reference model")
    query_pairs: QueryPairsConfig = field(QueryPairsConfig(), help="query → reference pairs")
    retrieval: RetrievalConfig = field(RetrievalConfig(), help="global retrieval (num_loc pairs per query)")
    localization: LocalizationConfig = field(LocalizationConfig(), help="PnP-RANSAC")
    semantics: SemanticsConfig = field(SemanticsConfig(), help="semantic masking / dynamic-keypoint filtering")
    evaluation: EvaluationConfig = field(EvaluationConfig(), help="recall thresholds")
    seed: int = field(0, help="seed of the localization RANSAC (mapping.seed and retrieval.seed seed those stages)")
    submission_names: str = field("full", help="names in submission.txt: full | basename (Aachen) | camera")
    executor: ExecutorConfig = field(
        ExecutorConfig(), help="where work units run (local | ray, docs/scale.md); not in any cache key"
    )

    def __post_init__(self) -> None:
        if self.submission_names not in ("full", "basename", "camera"):
            raise ValueError(f"submission_names must be full|basename|camera, got {self.submission_names!r}")
        if not EXTRACTORS.known(self.features.model):  # found now, not after the first stages ran
            raise FieldValueError(
                "features.model",
                f"unknown extractor {self.features.model!r}; available: {', '.join(EXTRACTORS.names())}",
            )
        cascade_matcher_config(self)  # a bad cascade matcher or option: found now too


def cascade_matcher_config(conf: PipelineConfig) -> MatcherConfig | None:
    """The cheap matcher of ``localization.cascade`` (None when it is off): that model with
    ``localization.cascade_options`` over the matcher defaults, on ``matching.device`` unless they say. The one
    place both the pipeline's localization stage and ``Map.localize`` build it from."""
    loc = conf.localization
    if not loc.cascade:
        return None
    if not MATCHERS.known(loc.cascade):
        raise FieldValueError(
            "localization.cascade", f"unknown matcher {loc.cascade!r}; available: {', '.join(MATCHERS.names())}"
        )
    if "model" in loc.cascade_options:
        raise ConfigError("localization.cascade_options.model: the cheap matcher is localization.cascade")
    data = {"device": conf.matching.device, **loc.cascade_options, "model": loc.cascade}
    return from_dict(MatcherConfig, data, "localization.cascade_options.")
