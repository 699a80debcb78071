"""The core's promises: a cache that cannot go stale, stores that refuse to mix producers, the stage
table as the one source of wiring, and plug-ins that are one file."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from skimage import data as skdata

from semloc.datasets import load_dataset
from semloc.features.base import EXTRACTORS, ExtractorConfig
from semloc.features.extract import extract, read_features
from semloc.io.h5 import StoreError, read_matches
from semloc.io.pairs import write_pairs
from semloc.matching.base import MatcherConfig
from semloc.matching.match import match
from semloc.pipeline import run_pipeline
from semloc.pipeline.presets import build_pipeline_config
from semloc.pipeline.stages import STAGES, plan_stages, replace_stage
from semloc.testing import SIFT_NN_RATIO

#: SIFT + NN with the ratio test on the tiny benchmark: seconds per run, no network
CHEAP = SIFT_NN_RATIO


@pytest.fixture(scope="module")
def cheap(tiny_benchmark, tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("core")
    conf = build_pipeline_config("synth-tiny", CHEAP)
    out = root / "out"
    first = run_pipeline(load_dataset(tiny_benchmark), conf, out)
    return {"root": root, "conf": conf, "out": out, "first": first, "data": tiny_benchmark}


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)  # copy2: sizes and mtimes kept, so the image fingerprint is the same
    return dst


def test_same_inputs_reuse_every_stage(cheap):
    again = run_pipeline(load_dataset(cheap["data"]), cheap["conf"], cheap["out"])
    assert set(again.skipped) == set(again.stages)
    assert again.poses.read_bytes() == cheap["first"].poses.read_bytes()


def test_edited_reference_pose_recomputes_what_depends_on_it(cheap, tmp_path):
    data = _copy(cheap["data"], tmp_path / "data")
    ds = load_dataset(data)
    ref = ds.references[3].name
    lines = (data / "poses.txt").read_text().splitlines()
    for i, line in enumerate(lines):
        fields = line.split()
        if fields and fields[0] == ref:
            fields[-1] = f"{float(fields[-1]) + 0.5:.6f}"  # move the camera 0.5 m along z
            lines[i] = " ".join(fields)
            break
    else:
        pytest.fail(f"{ref} not in poses.txt")
    (data / "poses.txt").write_text("\n".join(lines) + "\n")
    edited = run_pipeline(load_dataset(data), cheap["conf"], cheap["out"])
    # the images did not change: the features are reused; everything that reads the poses is redone
    assert edited.skipped == ["features"]
    assert {"reference_pairs", "mapping", "query_pairs", "localization"} <= set(edited.stages) - set(edited.skipped)


def test_bumped_stage_version_recomputes_it_and_its_descendants_only(cheap):
    table = replace_stage(STAGES, "mapping", version=STAGES[[s.name for s in STAGES].index("mapping")].version + 1)
    bumped = run_pipeline(load_dataset(cheap["data"]), cheap["conf"], cheap["out"], table=table)
    assert sorted(set(bumped.stages) - set(bumped.skipped)) == ["localization", "mapping"]
    # the same seeds on the same inputs: the recomputed poses equal the first run's
    assert bumped.poses.read_bytes() == cheap["first"].poses.read_bytes()


def test_plan_keys_cover_dataset_and_semloc_version(cheap):
    ds = load_dataset(cheap["data"])
    stages = plan_stages(cheap["conf"], ds, cheap["out"])
    assert stages["features"].key["dataset"].keys() == {"images"}
    assert stages["mapping"].key["dataset"].keys() == {"references"}
    assert all(s.key["semloc"] for s in stages.values())
    # the retrieval pairs do not read the query ground truth; the oracle pairs do
    assert "query_poses" not in stages["query_pairs"].key["dataset"]
    oracle = plan_stages(build_pipeline_config("synth-tiny", [*CHEAP, "query_pairs.method=poses"]), ds, "x")
    assert "query_poses" in oracle["query_pairs"].key["dataset"]


@pytest.mark.slow
def test_regenerated_benchmark_with_another_seed_recomputes_every_stage(cheap, tmp_path):
    data = _copy(cheap["data"], tmp_path / "data")
    out = tmp_path / "out"
    first = run_pipeline(load_dataset(data), cheap["conf"], out)
    rc = subprocess.run(
        [
            sys.executable,
            "-m",
            "semloc.cli",
            "-q",
            "synth",
            "--preset",
            "tiny",
            "--seed",
            "5",
            "--overwrite",
            "--output",
            str(data),
        ],
        capture_output=True,
        text=True,
    )
    assert rc.returncode == 0, rc.stderr
    second = run_pipeline(load_dataset(data), cheap["conf"], out)
    assert second.skipped == []
    assert all(second.stages[n].hash != first.stages[n].hash for n in first.stages)
    assert second.poses.read_bytes() != first.poses.read_bytes()


# -- stores refuse to mix producers ---------------------------------------------------------------


@pytest.fixture(scope="module")
def photos(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("photos")
    img = cv2.cvtColor(skdata.astronaut(), cv2.COLOR_RGB2BGR)[:384, :384]
    cv2.imwrite(str(root / "a.png"), img)
    cv2.imwrite(str(root / "b.png"), img[:, 16:])  # b = a shifted 16 px to the left
    cv2.imwrite(str(root / "c.png"), cv2.GaussianBlur(img, (5, 5), 1.5))
    return {"root": root, "names": ["a.png", "b.png", "c.png"]}


@pytest.mark.slow  # a CLI process and two matchers (~7 s)
def test_two_matchers_into_one_store_are_refused(photos, tmp_path):
    feats = extract(photos["root"], ExtractorConfig(model="sift", max_keypoints=300, resize_max=0), tmp_path / "f.h5")
    pairs = write_pairs(tmp_path / "pairs.txt", [("a.png", "b.png"), ("a.png", "c.png")])
    out = tmp_path / "m.h5"
    match(pairs, feats, MatcherConfig(model="nn", ratio_threshold=0.8), out)
    with pytest.raises(StoreError) as err:
        match(pairs, feats, MatcherConfig(model="nn", ratio_threshold=0.6), out)
    message = str(err.value)
    assert "\n" not in message and str(out) in message and "another config" in message
    # the same through the CLI: one line, exit code 2, the first matcher's file untouched
    before = out.read_bytes()
    cmd = [sys.executable, "-m", "semloc.cli", "match", "--pairs", str(pairs), "--features", str(feats)]
    cmd += ["--output", str(out), "--preset", "nn-mutual"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 2
    errors = [line for line in proc.stderr.splitlines() if "ERROR" in line]
    assert len(errors) == 1 and str(out) in errors[0], proc.stderr
    assert out.read_bytes() == before
    # a knob LightGlue does not read would not have changed the key of an nn store either way;
    # but one nn reads is a different producer: refused above, accepted with overwrite
    match(pairs, feats, MatcherConfig(model="nn", ratio_threshold=0.6), out, overwrite=True)


# -- a new extractor is one file ---------------------------------------------------------------


def test_an_extractor_from_one_file_registers_and_runs(photos, tiny_benchmark, tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).parent / "plugins"))
    import tiny_extractor  # noqa: F401  -- registering is importing

    assert "tiny-grid" in EXTRACTORS.names()
    conf = ExtractorConfig(model="tiny-grid", options={"step": 16}, resize_max=0, remove_borders=0, max_keypoints=-1)
    feats = extract(photos["root"], conf, tmp_path / "f.h5", names=["a.png", "b.png"])
    fa, fb = read_features(feats, "a.png"), read_features(feats, "b.png")
    assert fa.descriptors.shape[1] == 25 and len(fa) > 300
    pairs = write_pairs(tmp_path / "pairs.txt", [("b.png", "a.png")])
    matches = match(pairs, feats, MatcherConfig(model="nn", mutual=True), tmp_path / "m.h5")
    m, _ = read_matches(matches, "b.png", "a.png")
    shift = fa.keypoints[m[:, 1]] - fb.keypoints[m[:, 0]]
    # b is a shifted by 16 px: most grid points find their twin 16 px to the right
    assert np.mean(np.all(np.abs(shift - [16, 0]) < 0.5, axis=1)) > 0.8
    # the plug-in's config enters the pipeline's features key, and nothing else of other models
    a = build_pipeline_config("synth-tiny", ["features.model=tiny-grid", "features.options={step: 16}"])
    b = build_pipeline_config("synth-tiny", ["features.model=tiny-grid", "features.options={step: 8}"])
    c = build_pipeline_config(
        "synth-tiny", ["features.model=tiny-grid", "features.options={step: 16}", "features.nms_radius=9"]
    )
    ds = load_dataset(tiny_benchmark)
    ka, kb, kc = (plan_stages(x, ds, tmp_path)["features"].hash for x in (a, b, c))
    assert ka != kb and ka == kc


# -- a new matcher with its own options is one file -------------------------------------------


def test_a_matcher_from_one_file_has_its_options_key_help_and_list_entry(monkeypatch, capsys):
    from semloc.cli import main as cli_main
    from semloc.config import ConfigError
    from semloc.features.base import build_extractor
    from semloc.matching.base import MATCHERS, build_matcher, matcher_key
    from semloc.testing import homography_pair, match_precision

    monkeypatch.syspath_prepend(str(Path(__file__).parent / "plugins"))
    import tiny_matcher  # noqa: F401  -- registering is importing

    assert "cosine-nn" in MATCHERS.names()
    # its options are typed and checked, named by their dotted key
    matcher = build_matcher(MatcherConfig(model="cosine-nn", options={"min_similarity": 0.9}))
    assert matcher.options.min_similarity == 0.9 and matcher.options.mutual is True
    with pytest.raises(ConfigError, match=r"matching\.options\.min_sim\b"):
        build_matcher(MatcherConfig(model="cosine-nn", options={"min_sim": 0.9}))
    with pytest.raises(ConfigError, match=r"matching\.options\.mutual"):
        build_matcher(MatcherConfig(model="cosine-nn", options={"mutual": "perhaps"}))
    # it matches: SIFT on a scikit-image photo and its homography-warped copy
    img0, img1, H = homography_pair("astronaut", seed=3)
    sift = build_extractor(ExtractorConfig(model="sift", max_keypoints=1024))
    f0, f1 = sift(img0), sift(img1)
    m0, _ = matcher(f0, f1)
    pairs = np.stack([np.flatnonzero(m0 >= 0), m0[m0 >= 0]], 1)
    assert len(pairs) > 50 and match_precision(f0.keypoints, f1.keypoints, pairs, H) > 0.9
    # its key: the options as read (defaults filled in); a shared knob it does not read changes nothing
    key = lambda **kw: matcher_key(MatcherConfig(model="cosine-nn", **kw))  # noqa: E731
    assert key() == key(options={"min_similarity": 0.8}) == key(ratio_threshold=0.5)
    assert key() != key(options={"min_similarity": 0.9}) != key(options={"mutual": False})
    # --help and --list show its options with their help text
    with pytest.raises(SystemExit):
        cli_main(["match", "--help"])
    help_text = capsys.readouterr().out
    assert "cosine-nn:" in help_text and "least cosine similarity of a kept match" in help_text
    assert cli_main(["match", "--list"]) == 0
    listing = capsys.readouterr().out
    assert "options.min_similarity" in listing and "options.mutual" in listing


def test_reading_a_pipeline_config_loads_no_model_code():
    """Checking a config (the matcher's name included) imports no torch: the registry finds a
    built-in plug-in's module without importing it."""
    code = (
        "import sys\n"
        "from semloc.pipeline.presets import build_pipeline_config\n"
        "conf = build_pipeline_config('synth-small', ['matching.model=lightglue'])\n"
        "assert conf.matching.model == 'lightglue'\n"
        "print('torch' in sys.modules)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "False"


# -- the dataset registry ----------------------------------------------------------------------


def test_dataset_registry_detects_every_kind_from_its_files(tmp_path):
    from semloc.datasets import DATASETS, detect_kind, reader_for

    assert {"synth", "aachen", "fourseasons", "colmap", "images"} <= set(DATASETS.names())
    lund = Path(__file__).parent / "data" / "lund_door"
    root = tmp_path / "door"
    root.mkdir()
    (root / "images").symlink_to(lund / "images")
    shutil.copytree(lund / "colmap", root / "sparse")
    assert detect_kind(root) == "colmap"
    ds = load_dataset(root)
    assert len(ds.references) == 12 and not ds.queries
    assert type(reader_for(ds)).__name__ == "ColmapReader"
    # the same photos with a poses file instead of the model: the images kind
    other = tmp_path / "door-poses"
    other.mkdir()
    (other / "images").symlink_to(lund / "images")
    from semloc.io.poses import write_submission

    write_submission(other / "poses.txt", {r.name: r.pose for r in ds.references if r.pose is not None})
    assert detect_kind(other) == "images"
    assert {r.name for r in load_dataset(other).references} == {r.name for r in ds.references}
    with pytest.raises(Exception, match="cannot tell the dataset kind"):
        detect_kind(tmp_path)


def test_every_command_builds_its_help(capsys):
    """Each `semloc COMMAND --help` (and the semantic studies under `semloc semantics`) imports and
    prints: the CLI modules are wired to what the library layers export."""
    from semloc.cli import build_parser, main

    parser = build_parser()
    commands = next(a for a in parser._actions if a.dest == "command").choices
    for name in [*commands, "semantics compare", "semantics masking", "semantics sweep"]:
        with pytest.raises(SystemExit) as done:
            main([*name.split(), "--help"])
        assert done.value.code == 0, name
        assert "usage: semloc" in capsys.readouterr().out
