"""The matching cascade of progressive localization (``localization.cascade``): a cheap matcher first,
its pose accepted only under the early-stop rule, the configured matcher otherwise (issue 22)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from semloc.config import ConfigError, config_hash, replace
from semloc.localization import LocalizationConfig
from semloc.pipeline.localize import localize, read_log, read_pair_matches, retrieved_by_query
from semloc.pipeline.presets import build_pipeline_config, pipeline_preset
from semloc.pipeline.stages import STAGES

#: the fields a cascade may change: everything else of a log entry is the configured matcher's
CASCADE_ONLY = ("cascade", "cascade_matched", "cascade_stop_reason", "time_s")


class Counting:
    """A match function that counts its calls per query (and answers from a dict or another function)."""

    def __init__(self, answer, name: str = ""):
        self.answer, self.name, self.calls = answer, name, {}

    def __call__(self, query: str, reference: str) -> np.ndarray:
        self.calls[query] = self.calls.get(query, 0) + 1
        return self.answer(query, reference)

    def info(self) -> dict:
        return {"matcher": self.name, "precision": "float32"}


def _same_but_cascade(a, b) -> bool:
    da, db = dataclasses.asdict(a), dataclasses.asdict(b)
    return all(da[k] == db[k] for k in da if k not in CASCADE_ONLY)


# -- the rule, on a generated scene (fast) ---------------------------------------------------------


@pytest.fixture(scope="module")
def scene_queries(tmp_path_factory):
    """A triangulated synthetic scene and two queries, each matched twice to its 4 references: a
    clean set (10 % outliers) and a noisy one (75 %). Same keypoints, different matches."""
    from semloc.reconstruction import MappingConfig, triangulate
    from test_localization import write_query
    from test_reconstruction import look_at, synthetic_scene

    root = tmp_path_factory.mktemp("cascade-scene")
    scene = synthetic_scene(root, num_images=6, num_points=500, outlier_ratio=0.1, seed=2)
    model = triangulate(
        scene["records"], root, scene["features"], scene["matches"], scene["pairs"], MappingConfig(), root / "m"
    )
    truth = {
        "easy": look_at(np.array([0.5, 1.0, 1.5]), np.array([0.2, 9.5, 2.0])),
        "hard": look_at(np.array([0.7, 1.0, 1.5]), np.array([0.2, 9.5, 2.0])),
    }
    out = {"model": model, "truth": truth}
    for kind, outliers in (("clean", 0.1), ("noisy", 0.75)):
        folder = root / kind
        folder.mkdir()
        queries = {name: (pose, None, None) for name, pose in truth.items()}
        recs, feats, matches, pairs = write_query(scene, folder, queries, outlier_ratio=outliers)
        out.update(records=recs, features=feats, pairs=pairs)
        out[kind] = matches
    return out


def _pair_fn(matches_file, pairs_file):
    """A match function answering from a matches file (what an on-demand matcher would compute)."""
    retrieved = retrieved_by_query(pairs_file)
    cache = {q: read_pair_matches(q, refs, matches_file) for q, refs in retrieved.items()}
    return lambda q, r: cache[q].get(r, np.zeros((0, 2), np.int64))


def _conf(**kw) -> LocalizationConfig:
    base = dict(progressive=True, early_stop_inliers=40, early_stop_inlier_ratio=0.5, ransac_max_error=4.0)
    return LocalizationConfig(**{**base, **kw})


def _run(s, tmp_path, name: str, conf: LocalizationConfig, cheap_kind: dict[str, str]):
    """Localize both queries: the configured matcher answers with the clean matches, the cheap one
    with ``cheap_kind[query]`` (clean | noisy); returns (log, configured matcher calls per query)."""
    clean, noisy = _pair_fn(s["clean"], s["pairs"]), _pair_fn(s["noisy"], s["pairs"])
    full = Counting(clean, "full")
    cheap = Counting(lambda q, r: (clean if cheap_kind[q] == "clean" else noisy)(q, r), "cheap")
    out = tmp_path / name
    kwargs = {"cascade": cheap} if conf.cascade else {}
    localize(s["records"], s["model"], s["features"], None, s["pairs"], conf, out, seed=0, match_fn=full, **kwargs)
    return read_log(out / "log.jsonl"), full.calls, json.loads((out / "summary.json").read_text())


def test_cascade_accepts_only_what_passes_the_rule_and_is_the_plain_path_otherwise(scene_queries, tmp_path):
    """The cheap matcher's clean matches pass the rule: its pose is taken and the configured matcher
    is never called for that query; its noisy matches do not: the configured matcher runs and the
    entry equals the plain progressive one (but for the cascade fields and the time)."""
    s = scene_queries
    kinds = {"easy": "clean", "hard": "noisy"}
    plain, plain_calls, _ = _run(s, tmp_path, "plain", _conf(), kinds)
    casc, calls, summary = _run(s, tmp_path, "cascade", _conf(cascade="nn"), kinds)
    e, h = casc["easy"], casc["hard"]
    assert e.cascade == "accepted" and e.matcher == "cheap" and not e.fallback, e
    assert calls.get("easy", 0) == 0 < plain_calls["easy"]
    assert e.num_inliers >= 40 and e.num_inliers / e.num_correspondences >= 0.5 and e.stop == "early"
    assert e.matched == e.cascade_matched == e.retrieved[: len(e.matched)]
    assert h.cascade == "escalated" and h.matcher == "full" and h.cascade_matched == h.retrieved
    assert "all 4 references matched" in h.cascade_stop_reason
    assert calls["hard"] == plain_calls["hard"] and _same_but_cascade(h, plain["hard"])
    assert summary["num_cascade_accepted"] == 1 and summary["cascade"] == "nn"
    assert summary["num_matcher_pairs"] == calls["hard"] and summary["num_cascade_pairs"] == len(e.matched) + 4
    # the same pose the configured matcher gives on the same (clean) matches
    assert np.allclose(e.qvec, plain["easy"].qvec, atol=1e-6) and np.allclose(e.tvec, plain["easy"].tvec, atol=1e-6)


def test_a_threshold_nobody_meets_gives_the_plain_path(scene_queries, tmp_path):
    """With ``cascade_min_inliers`` above any query's correspondences every query escalates, and
    the log is the plain progressive log: same poses, inliers, references matched, matcher calls."""
    s = scene_queries
    kinds = {"easy": "clean", "hard": "clean"}
    plain, plain_calls, _ = _run(s, tmp_path, "plain", _conf(), kinds)
    never, calls, summary = _run(s, tmp_path, "never", _conf(cascade="nn", cascade_min_inliers=10**6), kinds)
    assert calls == plain_calls and summary["num_cascade_accepted"] == 0
    for name, r in never.items():
        assert r.cascade == "escalated" and ">= 1000000 inliers" in r.cascade_stop_reason, r
        assert _same_but_cascade(r, plain[name]), name
    assert (tmp_path / "never" / "poses.txt").read_bytes() == (tmp_path / "plain" / "poses.txt").read_bytes()


def test_rerank_orders_by_the_cheap_matchers_pnp_and_keeps_the_best(scene_queries, tmp_path):
    """``localization.rerank``: the cheap matcher's matches to each retrieved image alone are checked by
    PnP; the image whose cheap matches are clean (retrieved last) goes first, the configured matcher
    then matches only the ``rerank_keep`` best, and with ``cascade_accept: false`` the pose is always the
    configured matcher's. Each cheap pair is matched once."""
    s = scene_queries
    retrieved = retrieved_by_query(s["pairs"])
    clean, noisy = _pair_fn(s["clean"], s["pairs"]), _pair_fn(s["noisy"], s["pairs"])
    best = {q: refs[-1] for q, refs in retrieved.items()}  # the last-ranked image holds the clean matches
    cheap = Counting(lambda q, r: clean(q, r) if r == best[q] else noisy(q, r)[:20], "cheap")
    full = Counting(clean, "full")
    conf = _conf(cascade="nn", rerank=True, rerank_keep=1, cascade_accept=False)
    out = tmp_path / "rerank"
    localize(s["records"], s["model"], s["features"], None, s["pairs"], conf, out, seed=0, match_fn=full, cascade=cheap)
    log, summary = read_log(out / "log.jsonl"), json.loads((out / "summary.json").read_text())
    for q, refs in retrieved.items():
        r = log[q]
        assert r.reranked[0] == best[q] and sorted(r.reranked) == sorted(refs), r
        assert r.rerank_inliers == sorted(r.rerank_inliers, reverse=True) and r.rerank_inliers[0] >= 40
        assert r.rerank_inliers[1:] == [0] * (len(refs) - 1)  # 20 noisy matches: too few to solve
        assert r.matched == [best[q]] and r.matcher == "full" and r.cascade == "" and not r.fallback, r
        assert full.calls[q] == 1 and cheap.calls[q] == len(refs)  # memoized: no second cheap pass
    assert summary["num_rerank_pairs"] == sum(len(refs) for refs in retrieved.values())
    # accepting the cheap pose: the cascade's pass runs in the re-ranked order on the same (memoized) matches
    cheap.calls, full.calls = {}, {}
    conf = _conf(cascade="nn", rerank=True, early_stop_inliers=40)
    out = tmp_path / "rerank-accept"
    localize(s["records"], s["model"], s["features"], None, s["pairs"], conf, out, seed=0, match_fn=full, cascade=cheap)
    log = read_log(out / "log.jsonl")
    for q, refs in retrieved.items():
        assert log[q].cascade == "accepted" and log[q].cascade_matched == [best[q]], log[q]
        assert full.calls.get(q, 0) == 0 and cheap.calls[q] == len(refs)


def test_rerank_config_needs_the_cascade_and_enters_the_key_only_when_set():
    with pytest.raises(ConfigError, match="localization.rerank: needs localization.cascade"):
        build_pipeline_config("default", ["localization.rerank=true"])
    with pytest.raises(ConfigError, match="localization.rerank_keep"):
        build_pipeline_config("default", ["localization.cascade=nn", "localization.rerank_keep=-1"])
    with pytest.raises(ConfigError, match="localization.cascade_accept: false needs rerank"):
        build_pipeline_config("default", ["localization.cascade=nn", "localization.cascade_accept=false"])
    on = replace(pipeline_preset("default"), ["localization.cascade=nn"])
    variants = [
        replace(on, sets) for sets in ([], ["localization.rerank=true"], ["localization.rerank=true",
        "localization.rerank_keep=5"], ["localization.rerank=true", "localization.cascade_accept=false"])
    ]  # fmt: skip
    keys = [_localization_key(c) for c in variants]
    assert len({config_hash(k) for k in keys}) == 4
    # at their defaults the later fields are not in the key: cascade folders made before them stay valid
    assert not {"rerank", "rerank_keep", "cascade_accept"} & set(keys[0]["localization"])
    assert keys[2]["localization"]["rerank_keep"] == 5 and "cascade_accept" not in keys[2]["localization"]


def test_cascade_needs_its_matches_and_progressive(scene_queries, tmp_path):
    s = scene_queries
    with pytest.raises(ConfigError, match="localization.cascade: 'nn' needs progressive: true"):
        build_pipeline_config("default", ["localization.progressive=false", "localization.cascade=nn"])
    with pytest.raises(ValueError, match="cascade"):  # on, but no cheap matches given
        localize(s["records"], s["model"], s["features"], s["clean"], s["pairs"], _conf(cascade="nn"), tmp_path / "x")


# -- the config key -----------------------------------------------------------------------------------


def _localization_key(conf) -> dict:
    spec = next(s for s in STAGES if s.name == "localization")
    return spec.config(conf)


def test_cascade_is_in_the_stage_key_and_off_keeps_the_old_key():
    base = pipeline_preset("default")
    on = replace(base, ["localization.cascade=nn"])
    ratio = replace(on, ["localization.cascade_options.ratio_threshold=0.9"])
    stricter = replace(on, ["localization.cascade_min_inliers=300"])
    keys = [config_hash(_localization_key(c)) for c in (base, on, ratio, stricter)]
    assert len(set(keys)) == 4
    # the cheap matcher's resolved key (its defaults filled in) is part of it
    assert _localization_key(ratio)["cascade_matching"]["ratio_threshold"] == 0.9
    assert _localization_key(on)["cascade_matching"]["model"] == "nn"
    # off: no cascade field in the key, so localization folders made before the cascade stay valid
    assert not {"cascade", "cascade_options", "cascade_min_inliers"} & set(_localization_key(base)["localization"])
    assert "cascade_matching" not in _localization_key(base)


def test_cascade_config_errors_name_the_key():
    with pytest.raises(ConfigError, match="localization.cascade: unknown matcher 'nope'"):
        build_pipeline_config("default", ["localization.cascade=nope"])
    with pytest.raises(ConfigError, match="localization.cascade_options.ratio"):
        build_pipeline_config("default", ["localization.cascade=nn", "localization.cascade_options.ratio=0.9"])
    with pytest.raises(ConfigError, match="localization.cascade_options.ratio_threshold"):
        build_pipeline_config("default", ["localization.cascade=nn", "localization.cascade_options.ratio_threshold=2"])
    with pytest.raises(ConfigError, match="localization.cascade_min_inliers"):
        build_pipeline_config("default", ["localization.cascade=nn", "localization.cascade_min_inliers=-1"])


# -- real descriptors: the rendered tiny benchmark, LightGlue behind mutual nearest neighbours --------


class CachedMatcher(Counting):
    """An on-demand matcher whose answers are kept across runs (LightGlue is deterministic on the CPU;
    each run's calls are counted all the same)."""

    def __init__(self, matcher):
        self.matcher, self.cache = matcher, {}
        super().__init__(self._answer, matcher.info()["matcher"])

    def _answer(self, query: str, reference: str) -> np.ndarray:
        if (query, reference) not in self.cache:
            self.cache[query, reference] = self.matcher(query, reference)
        return self.cache[query, reference]

    def info(self) -> dict:
        return self.matcher.info()


@pytest.mark.slow  # LightGlue on about 40 tiny pairs
def test_cascade_on_tiny_saves_lightglue_calls_and_never_meets_gives_lightglue(tiny_pipeline_run, tmp_path):
    """ALIKED features of the rendered benchmark, LightGlue as the configured matcher and mutual
    nearest neighbours as the cheap one: queries whose NN pose passes the rule are taken from NN
    (recorded, no LightGlue call), LightGlue is called fewer times in all; a threshold nobody meets
    gives the LightGlue log."""
    from semloc.matching.base import MatcherConfig
    from semloc.matching.on_demand import OnDemandMatcher

    run, conf, dataset = tiny_pipeline_run["result"], tiny_pipeline_run["conf"], tiny_pipeline_run["dataset"]
    feats = run.stages["features"].outputs["features"]
    model = run.stages["mapping"].outputs["model"]
    pairs = run.stages["query_pairs"].outputs["pairs"]
    rule = dict(early_stop_inliers=60, early_stop_inlier_ratio=0.4)
    loc = dataclasses.replace(conf.localization, progressive=True, **rule)
    lightglue = CachedMatcher(OnDemandMatcher(MatcherConfig(model="lightglue", features="aliked"), feats, feats))
    logs, calls = {}, {}
    for name, extra in (("plain", {}), ("cascade", {"cascade": "nn"}), ("never", {"cascade": "nn"})):
        lconf = dataclasses.replace(loc, **extra, cascade_min_inliers=10**6 if name == "never" else 0)
        lightglue.calls = {}
        with OnDemandMatcher(MatcherConfig(model="nn"), feats, feats, tmp_path / f"{name}-nn.h5") as nn:
            cheap = {"cascade": nn} if lconf.cascade else {}
            out = tmp_path / name
            localize(dataset.queries, model, feats, None, pairs, lconf, out, seed=0, match_fn=lightglue, **cheap)
        logs[name], calls[name] = read_log(out / "log.jsonl"), dict(lightglue.calls)
    plain, casc, never = logs["plain"], logs["cascade"], logs["never"]
    accepted = [r for r in casc.values() if r.cascade == "accepted"]
    assert accepted, {r.name: r.cascade_stop_reason for r in casc.values()}
    assert len(accepted) < len(casc)  # and some queries needed LightGlue
    for r in accepted:
        assert r.matcher == "nn" and r.precision == "float32" and calls["cascade"].get(r.name, 0) == 0
        assert r.num_inliers >= 60 and r.num_inliers >= 0.4 * r.num_correspondences and not r.fallback
    for r in casc.values():
        if r.cascade == "escalated":
            assert r.matcher == "lightglue" and _same_but_cascade(r, plain[r.name]), r.name
    assert sum(calls["cascade"].values()) < sum(calls["plain"].values())
    assert calls["never"] == calls["plain"]
    assert all(r.cascade == "escalated" for r in never.values())
    assert all(_same_but_cascade(never[q], plain[q]) for q in plain)


@pytest.mark.slow  # two spawned workers import torch
def test_cascade_on_worker_processes_is_the_local_one(tiny_pipeline_run, tmp_path):
    """With ``executor.kind=processes`` each worker builds both matchers, the driver stores what each
    matched: the same log (accepted / escalated, poses) and the same two matches files as locally."""
    from semloc.io.h5 import iter_entries
    from semloc.matching.base import MatcherConfig
    from semloc.matching.on_demand import OnDemandMatcher
    from semloc.runtime.executor import ExecutorConfig

    run, conf, dataset = tiny_pipeline_run["result"], tiny_pipeline_run["conf"], tiny_pipeline_run["dataset"]
    feats = run.stages["features"].outputs["features"]
    model = run.stages["mapping"].outputs["model"]
    pairs = run.stages["query_pairs"].outputs["pairs"]
    loc = dataclasses.replace(
        conf.localization, progressive=True, early_stop_inliers=60, early_stop_inlier_ratio=0.4, cascade="nn"
    )
    cheap_conf = MatcherConfig(model="nn", ratio_threshold=0.9)
    logs, stored = {}, {}
    for kind in ("local", "processes"):
        out = tmp_path / kind
        executor = ExecutorConfig(kind=kind, num_workers=2, num_cpus=1, chunk_size=2)
        with (
            OnDemandMatcher(conf.matching, feats, feats, out / "matches.h5") as full,
            OnDemandMatcher(cheap_conf, feats, feats, out / "cascade.h5") as cheap,
        ):
            localize(
                dataset.queries, model, feats, None, pairs, loc, out, seed=0, match_fn=full, cascade=cheap,
                executor=executor,
            )  # fmt: skip
        logs[kind] = read_log(out / "log.jsonl")
        stored[kind] = {f: dict(iter_entries(out / f)) for f in ("matches.h5", "cascade.h5")}
    local, pooled = logs["local"], logs["processes"]
    assert {r.cascade for r in local.values()} == {"accepted", "escalated"}  # both paths exercised
    for name, a in local.items():
        b = pooled[name]
        assert (a.cascade, a.matched, a.cascade_matched, a.num_inliers, a.matcher) == (
            b.cascade, b.matched, b.cascade_matched, b.num_inliers, b.matcher
        ), name  # fmt: skip
        assert np.allclose(a.qvec, b.qvec) and np.allclose(a.tvec, b.tvec), name
    for f in ("matches.h5", "cascade.h5"):
        assert stored["local"][f].keys() == stored["processes"][f].keys() and stored["local"][f], f
    # every pair the cheap matcher matched is stored, in its own file
    assert len(stored["local"]["cascade.h5"]) == sum(len(r.cascade_matched) for r in local.values())
