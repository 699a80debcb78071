"""The matcher interface: two feature sets in, ``matches0`` / ``matching_scores0`` out."""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from semloc.config import ConfigView, FieldValueError, check_number, field, plugin_options, plugin_options_help, to_dict
from semloc.errors import SemlocError
from semloc.features.base import Features
from semloc.io.identity import file_stamp
from semloc.registry import Registry
from semloc.runtime.precision import check_precision, resolve_precision

#: matcher plug-ins: one module per model in this package, found by the registry (:mod:`semloc.registry`)
MATCHERS: Registry = Registry(
    "matcher", package="semloc.matching", entry_points="semloc.matchers", skip=("base", "match", "presets")
)

#: fields that change where a matcher runs, not what it computes (never in cache keys)
RUNTIME_FIELDS = ("device", "precision")


class IncompatibleFeaturesError(SemlocError, ValueError):
    """A matcher was given features it cannot consume (e.g. LightGlue-ALIKED on SIFT)."""


@dataclass
class MatcherConfig:
    """Options of all matchers; each matcher reads the ones it has, extras go in ``options``."""

    model: str = field("lightglue", help="registered matcher: nn, sinkhorn, lightglue, lighterglue, superglue")
    features: str = field(
        "", help="feature family the matcher is built for (lightglue: aliked|disk); '' = from the features file"
    )
    weights: str = field("", help="checkpoint file for matchers without packaged weights (superglue)")
    mutual: bool = field(True, help="nn: keep mutual nearest neighbours only")
    ratio_threshold: float = field(0.0, help="nn: Lowe ratio test threshold (0 = off)")
    distance_threshold: float = field(0.0, help="nn: max descriptor L2 distance (0 = off)")
    sinkhorn_iterations: int = field(50, help="sinkhorn/superglue: optimal-transport iterations")
    temperature: float = field(0.1, help="sinkhorn: softmax temperature of descriptor similarity")
    match_threshold: float = field(0.2, help="sinkhorn/superglue: min assignment probability")
    depth_confidence: float = field(0.95, help="lightglue: early-stopping confidence (-1 = off)")
    width_confidence: float = field(0.99, help="lightglue: point-pruning confidence (-1 = off)")
    filter_threshold: float = field(0.1, help="lightglue/lighterglue: min match score")
    device: str = field("cpu", help="torch device")
    precision: str = field(
        "auto", help="learned matchers: auto (bf16 on AMX/AVX512-BF16 CPUs and CUDA, else float32) | float32 | bfloat16"
    )
    options: dict[str, Any] = field({}, help="matcher-specific options")

    def __post_init__(self) -> None:
        if not MATCHERS.known(self.model):  # found now, not after minutes of extraction
            raise FieldValueError("model", f"unknown matcher {self.model!r}; available: {', '.join(MATCHERS.names())}")
        check_number(self.ratio_threshold, "ratio_threshold", minimum=0, maximum=1)
        check_number(self.distance_threshold, "distance_threshold", minimum=0)
        check_number(self.sinkhorn_iterations, "sinkhorn_iterations", minimum=1)
        check_number(self.temperature, "temperature", minimum=0)
        check_number(self.match_threshold, "match_threshold", minimum=0, maximum=1)
        check_number(self.filter_threshold, "filter_threshold", minimum=0, maximum=1)
        for name in ("depth_confidence", "width_confidence"):
            check_number(getattr(self, name), name, minimum=0, maximum=1, allowed=(-1,))
        check_precision(self.precision, "matching.precision")


class Matcher(abc.ABC):
    name: ClassVar[str] = ""
    #: the MatcherConfig fields this matcher reads; they, and only they (with ``model``), enter the
    #: cache key (:func:`matcher_key`), and reading any other field is an error
    uses: ClassVar[tuple[str, ...]] = ()
    #: feature families this matcher accepts; empty = any descriptor
    accepts: ClassVar[tuple[str, ...]] = ()

    #: whether the model runs under autocast when ``precision`` resolves to bf16/fp16 (learned matchers)
    uses_precision: ClassVar[bool] = False
    #: whether :meth:`match_guided` uses a known two-view geometry (see semloc.matching.guided)
    uses_geometry: ClassVar[bool] = False
    #: this model's own options: a dataclass whose fields (with :func:`semloc.config.field` help
    #: texts) are read from ``MatcherConfig.options``; resolved in :attr:`options`, and — defaults
    #: filled in — part of the cache key. None: the model reads no ``options`` of its own
    Options: ClassVar[type | None] = None

    def __init__(self, conf: MatcherConfig):
        allowed = ("model", *RUNTIME_FIELDS, *self.fields_read(conf))
        self.conf: MatcherConfig = ConfigView(conf, allowed)  # type: ignore[assignment]
        #: the precision the model runs in (``float32`` for matchers without a learned network)
        self.precision = resolve_precision(conf.precision, conf.device) if self.uses_precision else "float32"
        #: the resolved :attr:`Options` (None for a model without them)
        self.options: Any = resolved_options(type(self), conf)

    @classmethod
    def fields_read(cls, conf: MatcherConfig) -> tuple[str, ...]:
        """The MatcherConfig fields this matcher reads for ``conf`` (default :attr:`uses`, plus
        ``options`` for a model with :attr:`Options`; a matcher that wraps another adds the inner one's)."""
        return cls.uses if cls.Options is None or "options" in cls.uses else (*cls.uses, "options")

    def load(self) -> None:
        """Load the model's weights now (matchers that build their network lazily); idempotent."""
        return None

    def info(self) -> dict[str, Any]:
        """What is recorded in a matches file about the matcher that wrote it."""
        return {"matcher": self.name, "precision": self.precision}

    def check(self, info: dict[str, Any]) -> None:
        """Raise :class:`IncompatibleFeaturesError` if features described by ``info`` don't fit."""
        family = info.get("family", "")
        if self.accepts and family not in self.accepts:
            raise IncompatibleFeaturesError(
                f"matcher '{self.name}' needs {' or '.join(self.accepts)} features, "
                f"but the features file holds '{family or info.get('extractor', '?')}' features"
            )

    def __call__(self, f0: Features, f1: Features) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(matches0, scores0)``: for each keypoint of f0 its index in f1 or -1."""
        n0 = len(f0)
        if n0 == 0 or len(f1) == 0:
            return np.full(n0, -1, np.int32), np.zeros(n0, np.float32)
        m0, s0 = self._match(f0, f1)
        m0 = np.asarray(m0, np.int32).reshape(n0)
        s0 = np.asarray(s0, np.float32).reshape(n0)
        s0[m0 < 0] = 0.0
        return m0, s0

    def match_guided(self, f0: Features, f1: Features, F: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Like ``self(f0, f1)``, given the pair's fundamental matrix (None: unknown); matchers
        without :attr:`uses_geometry` ignore it."""
        return self(f0, f1)

    @abc.abstractmethod
    def _match(self, f0: Features, f1: Features) -> tuple[np.ndarray, np.ndarray]:
        """Model-specific work; see the class docstring."""


def build_matcher(conf: MatcherConfig) -> Matcher:
    return MATCHERS.get(conf.model)(conf)


def resolved_options(cls: type[Matcher], conf: MatcherConfig) -> Any:
    """``conf.options`` read into the matcher's :attr:`~Matcher.Options` (None without one)."""
    return None if cls.Options is None else plugin_options(cls.Options, conf.options, "matching.options.")


def matcher_options_help() -> str:
    """Every registered matcher's own options, for ``semloc match --help`` / ``--list``."""
    blocks = [
        plugin_options_help(name, cls.Options, "options.")
        for name in MATCHERS.names()
        if (cls := MATCHERS.get(name)).Options is not None
    ]
    return "matcher options (--set options.KEY=VALUE, or matching.options.KEY in a pipeline):\n" + (
        "\n".join(blocks) if blocks else "  (no matcher declares options of its own)"
    )


def matcher_key(conf: MatcherConfig) -> dict[str, Any]:
    """The identity of the matches ``conf`` makes, the one rule every cache uses (the matching stages'
    keys, the matches file's producer, the map manifest): the model, the fields it reads
    (:meth:`Matcher.fields_read`; a change to ``ratio_threshold`` under LightGlue changes nothing), the
    stamp of its weights file when it reads one, and the precision it runs in on this machine."""
    cls = MATCHERS.get(conf.model)
    fields = tuple(dict.fromkeys(("model", *cls.fields_read(conf))))
    key: dict[str, Any] = {f: getattr(conf, f) for f in fields}
    if cls.Options is not None:  # the options as the model reads them: defaults filled in
        key["options"] = to_dict(resolved_options(cls, conf))
    if "weights" in fields:
        key["weights_stamp"] = file_stamp(conf.weights)
    # the precision it runs in, resolved on this machine ("auto" is bf16 on some CPUs only)
    key["precision"] = resolve_precision(conf.precision, conf.device) if cls.uses_precision else "float32"
    return key
