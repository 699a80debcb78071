"""One identity rule: a plug-in's key (its used config + weights stamp + precision) is what the stage
keys, the store producers and the map manifest hold, for every packaged preset; a knob the model does
not use changes none of them, a knob it uses changes all of them (tests/data: scikit-image photos via
the ``homography_images`` fixture)."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import pytest

from semloc.datasets.base import ImageRecord, LocalizationDataset
from semloc.features.base import ExtractorConfig, extractor_key
from semloc.features.extract import extract
from semloc.features.presets import EXTRACTOR_PRESETS, extractor_preset
from semloc.geometry import Camera, Pose
from semloc.io.features import features_info, features_producer
from semloc.io.h5 import PRODUCER_ATTR, StoreError, read_attrs
from semloc.map.build import MAP_STAGES, plan_map, plugin_keys
from semloc.matching.base import MatcherConfig, matcher_key
from semloc.matching.match import match
from semloc.matching.presets import MATCHER_PRESETS, matcher_preset
from semloc.pipeline.config import PipelineConfig
from semloc.pipeline.presets import pipeline_preset, preset_names
from semloc.pipeline.stages import plan_stages


def _legacy_info(conf: ExtractorConfig, precision: str) -> dict:
    """The extractor description a features file of semloc 0.1.x recorded (no key)."""
    return {"extractor": conf.model, "variant": conf.variant, "precision": precision, "conf": dataclasses.asdict(conf)}


def _agree(conf: PipelineConfig, dataset: LocalizationDataset, root: Path) -> None:
    """The stage keys' plug-in parts, the store producers' keys and the map manifest's keys are one."""
    stages = plan_map(dataset, conf, root)
    keys = plugin_keys(conf)  # what build_map writes under manifest["keys"]
    feats, matcher = extractor_key(conf.features), matcher_key(conf.matching)
    assert stages["features"].key["config"]["features"] == feats == keys["features"]
    assert stages["reference_matches"].key["config"]["matching"] == matcher == keys["matcher"]
    # the features store's producer is the key, also for a file written before keys were recorded
    producer = features_producer({"key": feats})
    assert producer == {"stage": "features", **feats}
    assert features_producer(_legacy_info(conf.features, feats["precision"])) == producer


def _dataset(images: dict) -> LocalizationDataset:
    root = Path(images["root"])
    cam = Camera("SIMPLE_PINHOLE", 512, 512, [400.0, 256.0, 256.0])
    names = sorted(n for pair in images["pairs"] for n in pair[:2])
    refs = [ImageRecord(n, cam, Pose.identity()) for n in names[:3]]
    return LocalizationDataset("identity", root, root, refs, [ImageRecord(names[3], cam)])


@pytest.mark.parametrize("name", sorted(EXTRACTOR_PRESETS))
def test_every_extractor_preset_has_one_key(name, homography_images, tmp_path):
    conf = pipeline_preset("default")
    conf.features = extractor_preset(name)
    _agree(conf, _dataset(homography_images), tmp_path)


@pytest.mark.parametrize("name", sorted(MATCHER_PRESETS))
def test_every_matcher_preset_has_one_key(name, homography_images, tmp_path):
    conf = pipeline_preset("default")
    conf.matching = matcher_preset(name)
    _agree(conf, _dataset(homography_images), tmp_path)


@pytest.mark.parametrize("name", preset_names())
def test_every_pipeline_preset_has_one_key(name, homography_images, tmp_path):
    _agree(pipeline_preset(name), _dataset(homography_images), tmp_path)


def _hashes(conf: PipelineConfig, dataset: LocalizationDataset, root: Path) -> dict[str, str]:
    return {n: s.hash for n, s in plan_stages(conf, dataset, root).items()}


def test_an_unused_knob_changes_no_key_a_used_one_changes_all(homography_images, tmp_path):
    ds = _dataset(homography_images)
    base = pipeline_preset("default")
    base.features = extractor_preset("sift")
    base.matching = matcher_preset("lightglue")
    before = _hashes(base, ds, tmp_path)
    for section, knob, value in (
        ("matching", "ratio_threshold", 0.8),  # not LightGlue's
        ("features", "nms_radius", 9),  # not SIFT's
        ("features", "max_pixels", 1000),  # refuses images, computes nothing else
        ("features", "device", "cuda"),
    ):
        conf = dataclasses.replace(base, **{section: dataclasses.replace(getattr(base, section), **{knob: value})})
        assert extractor_key(conf.features) == extractor_key(base.features), knob
        assert matcher_key(conf.matching) == matcher_key(base.matching), knob
        assert plugin_keys(conf) == plugin_keys(base) and _hashes(conf, ds, tmp_path) == before, knob
    used = dataclasses.replace(base, matching=dataclasses.replace(base.matching, filter_threshold=0.3))
    after = _hashes(used, ds, tmp_path)
    assert plugin_keys(used)["matcher"] != plugin_keys(base)["matcher"]
    assert after["features"] == before["features"] and after["reference_matches"] != before["reference_matches"]
    assert after["mapping"] != before["mapping"]  # downstream of the matches
    used = dataclasses.replace(base, features=dataclasses.replace(base.features, resize_max=640))
    after = _hashes(used, ds, tmp_path)
    assert plugin_keys(used)["features"] != plugin_keys(base)["features"]
    assert features_producer({"key": extractor_key(used.features)}) != features_producer(
        {"key": extractor_key(base.features)}
    )
    assert all(after[n] != before[n] for n in ("features", "reference_matches", "mapping"))


def test_real_stores_record_the_key_and_reuse_on_an_unused_knob(homography_images, tmp_path, caplog):
    """A SIFT features file and its NN matches: the stored producers are the plug-in keys; an unused
    knob reuses the file (no store error), a used one is refused with one line."""
    root = Path(homography_images["root"])
    names = list(homography_images["pairs"][0][:2])
    conf = dataclasses.replace(extractor_preset("sift"), max_keypoints=256, resize_max=320)
    out = extract(root, conf, tmp_path / "features.h5", names=names)
    assert read_attrs(out)[PRODUCER_ATTR] == {"stage": "features", **extractor_key(conf)}
    assert features_producer(features_info(out)) == read_attrs(out)[PRODUCER_ATTR]
    with caplog.at_level(logging.INFO):
        extract(root, dataclasses.replace(conf, nms_radius=9, max_pixels=10**6), out, names=names)
    assert "2 of 2 images already done" in caplog.text
    with pytest.raises(StoreError) as err:
        extract(root, dataclasses.replace(conf, resize_max=400), out, names=names)
    assert "\n" not in str(err.value)
    mconf = MatcherConfig(model="nn", ratio_threshold=0.9)
    matches = match([tuple(names)], out, mconf, tmp_path / "matches.h5")
    stored = read_attrs(matches)[PRODUCER_ATTR]
    assert stored["matcher"] == matcher_key(mconf) and stored["features"] == read_attrs(out)[PRODUCER_ATTR]
    caplog.clear()
    with caplog.at_level(logging.INFO):  # LightGlue knobs under NN change nothing: the same file is reused
        match([tuple(names)], out, dataclasses.replace(mconf, depth_confidence=0.5), matches)
    assert "1 of 1 pairs already done" in caplog.text


def test_the_map_table_is_the_reference_side_plus_a_retrieval_index(homography_images, tmp_path):
    ds = _dataset(homography_images)
    stages = plan_map(ds, pipeline_preset("default"), tmp_path)
    assert list(stages) == [s.name for s in MAP_STAGES if s.name not in ("segmentation", "filter")]  # no filter set
    assert stages["retrieval_index"].inputs == {"features": "features.features", "model": "mapping.model"}
    # the references-only view: the query photo is not part of the features stage's identity
    full = plan_stages(pipeline_preset("default"), ds, tmp_path)
    refs_only = plan_stages(pipeline_preset("default"), dataclasses.replace(ds, queries=[]), tmp_path)
    assert stages["features"].hash == refs_only["features"].hash != full["features"].hash


def test_a_stage_keyed_by_the_previous_rule_is_said_to_be_recomputed(homography_images, tmp_path, caplog):
    """A features folder finished under the previous key rule (``weights`` beside the extractor key) is
    not reused, and the run says so in one warning naming the folder."""
    import json

    from semloc.map.build import stage_config
    from semloc.pipeline.run import run_stages

    ds = _dataset(homography_images)
    conf = pipeline_preset("default")
    conf.features = dataclasses.replace(extractor_preset("sift"), max_keypoints=128, resize_max=256)
    stages = plan_map(ds, conf, tmp_path, tuple(s for s in MAP_STAGES if s.name == "features"))
    run_stages(stages, ds, stage_config(conf), tmp_path)
    marker = stages["features"].dir / "stage.json"
    info = json.loads(marker.read_text())
    old = {**info["key"]["config"]["features"], "max_pixels": 100_000_000}
    info["key"]["config"] = {"features": old, "weights": None, "masking": None}
    marker.write_text(json.dumps(info))
    conf.features = dataclasses.replace(conf.features, resize_max=200)
    stages = plan_map(ds, conf, tmp_path, tuple(s for s in MAP_STAGES if s.name == "features"))
    with caplog.at_level(logging.WARNING):
        run_stages(stages, ds, stage_config(conf), tmp_path)
    assert "before its one identity rule" in caplog.text and info["hash"] in caplog.text
