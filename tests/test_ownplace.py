"""Your own place: COLMAP / photo-folder readers, EXIF, persistent maps, ``semloc map`` and ``semloc localize``.

Real data: tests/data/lund_door (12 photos of a door and their COLMAP ground truth, downscaled; see its
README). The leave-one-out tests build, for each photo, a map from the other eleven and localize the
photo with ``semloc localize`` against it. They use SIFT + mutual nearest neighbours (OpenCV SIFT at
the photos' full 648×968 size): ALIKED + LightGlue takes about 20 s per pair on the shared 2-core
machine, SIFT meets the accuracy bar with a wide margin. Features and matches of all photos are
computed once (``semloc map build --cache``) and reused by every fold.
"""

from __future__ import annotations

import io
import json
import logging
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from semloc.datasets.colmap import load_colmap, read_colmap_model
from semloc.datasets.common import DatasetFormatError
from semloc.datasets.images import load_images, read_pose_file
from semloc.geometry import Camera, Pose, pose_error
from semloc.io.exif import (
    FULL_FRAME_DIAGONAL_MM,
    ImageDecodeError,
    decode_image,
    default_camera,
    exif_camera,
    read_exif,
)
from semloc.io.images import image_size, read_image
from semloc.io.poses import PoseFileError, write_submission
from semloc.testing import LUND_SIFT_MAP, strip_exif

LUND = Path(__file__).parent / "data" / "lund_door"
LUND_IMAGES = LUND / "images"
LUND_MODEL = LUND / "colmap"
NAMES = [f"DSC_{i:04d}.JPG" for i in range(1, 13)]

#: a fast map preset for the Lund photos: OpenCV SIFT at full size, mutual NN + ratio test, 4 retrieved images
FAST = LUND_SIFT_MAP
SET_FAST = [a for kv in FAST for a in ("--set", kv)]


def cli(*args: str) -> int:
    from semloc.cli import main

    return main([str(a) for a in args])


def cli_subprocess(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "semloc.cli", *map(str, args)],
        capture_output=True,
        text=True,
        env={**__import__("os").environ, "OMP_NUM_THREADS": "1"},
        timeout=300,
    )


def gt_poses() -> dict[str, Pose]:
    return read_colmap_model(LUND_MODEL)[1]


def gt_camera() -> Camera:
    return read_colmap_model(LUND_MODEL)[0][NAMES[0]]


def median_spacing(poses: dict[str, Pose]) -> float:
    """Median distance of each ground-truth camera to its nearest neighbour."""
    c = np.stack([p.center for p in poses.values()])
    d = np.linalg.norm(c[:, None] - c[None], axis=2)
    np.fill_diagonal(d, np.inf)
    return float(np.median(d.min(1)))


def write_fold_model(dst: Path, exclude: str) -> Path:
    """The ground-truth text model without ``exclude``."""
    dst.mkdir(parents=True, exist_ok=True)
    shutil.copy(LUND_MODEL / "cameras.txt", dst / "cameras.txt")
    shutil.copy(LUND_MODEL / "points3D.txt", dst / "points3D.txt")
    lines = [ln for ln in (LUND_MODEL / "images.txt").read_text().splitlines() if not ln.startswith("#")]
    out = []
    for i in range(0, len(lines), 2):
        if lines[i].split()[-1] != exclude:
            out += [lines[i], ""]
    (dst / "images.txt").write_text("\n".join(out) + "\n")
    return dst


def intrinsics_json(cam: Camera) -> str:
    return json.dumps({"model": cam.model, "width": cam.width, "height": cam.height, "params": cam.params.tolist()})


def read_results(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


# -- EXIF ----------------------------------------------------------------------------------------

#: stored pixels for each EXIF orientation, given the upright image
_STORED = {
    1: lambda a: a,
    2: lambda a: a[:, ::-1],
    3: lambda a: a[::-1, ::-1],
    4: lambda a: a[::-1],
    5: lambda a: a.swapaxes(0, 1),
    6: lambda a: np.rot90(a, 1),
    7: lambda a: a[::-1, ::-1].swapaxes(0, 1),
    8: lambda a: np.rot90(a, -1),
}


@pytest.mark.parametrize("orientation", range(1, 9))
def test_every_exif_orientation_gives_the_upright_image(tmp_path, orientation):
    upright = (np.random.default_rng(orientation).random((40, 60, 3)) * 255).astype(np.uint8)
    exif = Image.Exif()
    exif[0x0112] = orientation
    path = tmp_path / "o.png"
    Image.fromarray(np.ascontiguousarray(_STORED[orientation](upright))).save(path, exif=exif)
    assert np.allclose(read_image(path), upright / 255.0, atol=1e-6)
    assert image_size(path) == (60, 40)
    decoded, info = decode_image(path.read_bytes())
    assert np.array_equal(decoded, upright) and info.orientation == orientation


def test_exif_focal_rules():
    info = read_exif(LUND_IMAGES / NAMES[0])
    assert info.focal_35mm == 43 and info.focal_mm == 29 and info.orientation == 1
    cam, rule = exif_camera(info, 648, 968)
    assert rule == "35mm-equivalent"
    assert cam.params[0] == pytest.approx(43 / FULL_FRAME_DIAGONAL_MM * math.hypot(648, 968))
    assert cam.params[1:3].tolist() == [324.0, 484.0]
    # within 5 % of the ground truth's calibrated focal length
    assert abs(cam.params[0] / gt_camera().params[0] - 1) < 0.06
    # focal length + focal-plane resolution (pixels per cm), image downscaled from 4000 px wide
    exif = Image.Exif()
    sub = exif.get_ifd(0x8769)
    sub[0x920A], sub[0xA20E], sub[0xA210], sub[0xA002] = 5.0, 4000 / 0.6, 3, 4000
    buf = io.BytesIO()
    Image.new("RGB", (800, 600)).save(buf, "JPEG", exif=exif)
    cam, rule = exif_camera(read_exif(buf.getvalue()), 800, 600)
    assert rule == "focal-length+sensor"
    assert cam.params[0] == pytest.approx(5.0 * (4000 / 6.0) * 800 / 4000)  # 5 mm on a 6 mm wide sensor
    buf = io.BytesIO()
    Image.new("RGB", (800, 600)).save(buf, "JPEG")
    assert exif_camera(read_exif(buf.getvalue()), 800, 600) is None
    assert default_camera(800, 600).params[0] == pytest.approx(960.0)


def test_undecodable_bytes_give_one_line_errors():
    jpeg = (LUND_IMAGES / NAMES[0]).read_bytes()
    for data in (b"", b"hello, not an image", jpeg[: len(jpeg) // 3]):
        with pytest.raises(ImageDecodeError) as err:
            decode_image(data)
        assert "\n" not in str(err.value)


# -- readers ---------------------------------------------------------------------------------------


def test_colmap_reader_text_and_binary(tmp_path):
    import pycolmap

    ds = load_colmap(LUND_IMAGES, LUND_MODEL)
    assert [r.name for r in ds.references] == NAMES and ds.queries == []
    cam = ds.references[0].camera
    assert (cam.model, cam.width, cam.height) == ("SIMPLE_RADIAL", 648, 968)
    assert cam.params.tolist() == pytest.approx([1217.69, 324, 484, -0.0336422])
    first = ds.references[0].pose
    assert first.qvec == pytest.approx([0.983789, 0.00113517, 0.176825, -0.0298644], abs=1e-6)
    assert first.t == pytest.approx([-7.60712, 0.428157, 2.75243])
    binary = tmp_path / "bin"
    binary.mkdir()
    pycolmap.Reconstruction(str(LUND_MODEL)).write_binary(str(binary))
    ds_bin = load_colmap(LUND_IMAGES, binary)
    for a, b in zip(ds.references, ds_bin.references, strict=True):
        assert a.name == b.name and np.allclose(a.pose.matrix(), b.pose.matrix())


def _bad_model(tmp_path: Path, edit) -> Path:
    model = write_fold_model(tmp_path / "model", exclude="")
    lines = (model / "images.txt").read_text().splitlines()
    (model / "images.txt").write_text("\n".join(edit(lines)) + "\n")
    return model


def test_colmap_reader_bad_inputs(tmp_path):
    with pytest.raises(DatasetFormatError, match="COLMAP model folder not found"):
        load_colmap(LUND_IMAGES, tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetFormatError, match="no COLMAP model here"):
        load_colmap(LUND_IMAGES, tmp_path / "empty")

    def nan_pose(lines):
        f = lines[2].split()
        f[5] = "nan"
        lines[2] = " ".join(f)
        return lines

    with pytest.raises(DatasetFormatError) as err:
        load_colmap(LUND_IMAGES, _bad_model(tmp_path / "a", nan_pose))
    assert "images.txt:3: non-finite" in str(err.value) and "\n" not in str(err.value)

    def zero_q(lines):
        f = lines[0].split()
        f[1:5] = ["0", "0", "0", "0"]
        lines[0] = " ".join(f)
        return lines

    with pytest.raises(DatasetFormatError, match=r"images.txt:1: zero quaternion"):
        load_colmap(LUND_IMAGES, _bad_model(tmp_path / "b", zero_q))
    images = tmp_path / "imgs"
    shutil.copytree(LUND_IMAGES, images)
    (images / NAMES[3]).unlink()
    with pytest.raises(DatasetFormatError, match=f"image '{NAMES[3]}' is not in the image folder"):
        load_colmap(images, LUND_MODEL)


def test_images_reader_poses_csv_cameras_exif_and_default(tmp_path, caplog):
    poses = gt_poses()
    sub = write_submission(tmp_path / "poses.txt", poses)
    csv = tmp_path / "poses.csv"
    csv.write_text(
        "name,qw,qx,qy,qz,tx,ty,tz\n"
        + "".join(
            f"{n},{','.join(map(repr, p.qvec.tolist()))},{','.join(map(repr, p.t.tolist()))}\n"
            for n, p in poses.items()
        )
    )
    for path in (sub, csv):
        read = read_pose_file(path)
        assert sorted(read) == NAMES
        assert all(np.allclose(read[n].matrix(), poses[n].matrix(), atol=1e-9) for n in NAMES)
    # intrinsics: a COLMAP cameras.txt (one camera → every photo)
    ds = load_images(LUND_IMAGES, csv, LUND_MODEL / "cameras.txt")
    assert all(r.camera.params.tolist() == pytest.approx(gt_camera().params.tolist()) for r in ds.references)
    assert set(ds.meta["camera_sources"].values()) == {"given"}
    # EXIF
    ds = load_images(LUND_IMAGES, sub)
    assert set(ds.meta["camera_sources"].values()) == {"exif"}
    # no EXIF: the default field of view, with a warning naming the photo
    bare = tmp_path / "bare"
    bare.mkdir()
    strip_exif(LUND_IMAGES / NAMES[0], bare / NAMES[0])
    strip_exif(LUND_IMAGES / NAMES[1], bare / NAMES[1])
    with caplog.at_level(logging.WARNING):
        ds = load_images(bare)
    assert [r.pose for r in ds.references] == [None, None]
    assert set(ds.meta["camera_sources"].values()) == {"default-fov"}
    assert NAMES[0] in caplog.text and "default field of view" in caplog.text


def test_images_reader_bad_inputs(tmp_path):
    poses = gt_poses()
    path = write_submission(tmp_path / "poses.txt", poses)
    lines = path.read_text().splitlines()
    f = lines[4].split()
    f[6] = "NaN"
    lines[4] = " ".join(f)
    (tmp_path / "nan.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(PoseFileError) as err:
        load_images(LUND_IMAGES, tmp_path / "nan.txt")
    assert "nan.txt:5: pose: non-finite value" in str(err.value) and "\n" not in str(err.value)
    (tmp_path / "zero.csv").write_text("DSC_0001.JPG,0,0,0,0,1,2,3\n")
    with pytest.raises(PoseFileError, match=r"zero.csv:1: zero quaternion"):
        load_images(LUND_IMAGES, tmp_path / "zero.csv")
    (tmp_path / "ghost.txt").write_text(lines[0] + "\nghost.jpg 1 0 0 0 0 0 0\n")
    with pytest.raises(DatasetFormatError, match=r"ghost.txt:2: image 'ghost.jpg' is not in the image folder"):
        load_images(LUND_IMAGES, tmp_path / "ghost.txt")
    (tmp_path / "cams.txt").write_text("1 PINHOLE 640 480 500 500 320 240\n")
    with pytest.raises(DatasetFormatError, match=r"is 640x480 but the image is 648x968"):
        load_images(LUND_IMAGES, path, tmp_path / "cams.txt")


# -- maps ----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def lund_cache(tmp_path_factory) -> Path:
    """Features and matches of all 12 photos, shared by every map built in this module."""
    return tmp_path_factory.mktemp("lund-cache")


@pytest.fixture(scope="module")
def fast_map(tmp_path_factory, lund_cache) -> Path:
    """A SIFT map of 11 Lund photos (DSC_0005 left out) built with ``semloc map build --colmap``."""
    root = tmp_path_factory.mktemp("fast-map")
    model = write_fold_model(root / "model", exclude="DSC_0005.JPG")
    out = root / "map"
    assert (
        cli(
            "map",
            "build",
            "--images",
            LUND_IMAGES,
            "--colmap",
            model,
            "--output",
            out,
            "--cache",
            lund_cache,
            *SET_FAST,
        )
        == 0
    )
    return out


@pytest.mark.slow  # the shared SIFT map takes ~15 s to build (~60 s on a loaded machine)
def test_map_manifest_and_info(fast_map, capsys):
    from semloc.map import Map, content_hash

    manifest = json.loads((fast_map / "manifest.json").read_text())
    assert manifest["num_images"] == 11 and manifest["num_registered_images"] == 11
    assert manifest["num_points3D"] > 1000
    assert manifest["features"]["model"] == "sift" and manifest["matcher"]["model"] == "nn"
    assert manifest["retrieval"]["method"] == "vlad" and manifest["gauge"] == "given"
    assert manifest["content_hash"] == content_hash(fast_map)
    assert manifest["source"]["kind"] == "colmap" and manifest["camera_sources"] == {"colmap": 11}
    # one identity rule: the manifest records the plug-in keys its stores' producers hold
    from semloc.io.h5 import PRODUCER_ATTR, read_attrs
    from semloc.map.build import MAP_STAGES

    producer = read_attrs(fast_map / "features.h5")[PRODUCER_ATTR]
    assert producer == {"stage": "features", **manifest["keys"]["features"]}
    assert sorted(manifest["keys"]["stages"]) == sorted(
        s.name for s in MAP_STAGES if s.name not in ("segmentation", "filter")
    )
    for rel in ("model/points3D.bin", "features.h5", "config.yaml", "global/retrieval.json", "references.txt"):
        assert (fast_map / rel).is_file(), rel
    assert sorted(p.name for p in (fast_map / "thumbnails").iterdir()) == [
        n.replace(".JPG", ".jpg") for n in NAMES if n != "DSC_0005.JPG"
    ]
    m = Map.load(fast_map)
    cams = m.reference_cameras()
    assert [c[0] for c in cams] == [n for n in NAMES if n != "DSC_0005.JPG"]
    gt = gt_poses()
    assert all(np.allclose(c, gt[n].center, atol=1e-6) and np.allclose(R, gt[n].R, atol=1e-6) for n, c, R in cams)
    assert m.points_xyz().shape == (manifest["num_points3D"], 3)
    assert cli("map", "info", fast_map) == 0
    out = capsys.readouterr().out
    assert "intact" in out and "sift" in out and "11 in the model" in out


@pytest.mark.slow  # the shared SIFT map takes ~15 s to build (~60 s on a loaded machine)
def test_rebuild_refused_without_overwrite(fast_map, lund_cache, tmp_path):
    from semloc.map import MapError, MapSource, build_map

    before = (fast_map / "manifest.json").read_text()
    with pytest.raises(MapError, match="exists; pass --overwrite") as err:
        build_map(LUND_IMAGES, MapSource("colmap", model=LUND_MODEL), fast_map, overrides=FAST, cache_dir=lund_cache)
    assert "\n" not in str(err.value)
    assert (fast_map / "manifest.json").read_text() == before
    proc = cli_subprocess("map", "build", "--images", LUND_IMAGES, "--colmap", LUND_MODEL, "--output", fast_map)
    assert proc.returncode == 2
    assert (
        proc.stderr.strip().splitlines()[-1].split(" ", 1)[1].startswith("ERROR semloc:")
        and "--overwrite" in proc.stderr
    )
    # --overwrite replaces it, in the same place, with the 12-photo map
    copy = tmp_path / "copy"
    shutil.copytree(fast_map, copy)
    build_map(
        LUND_IMAGES, MapSource("colmap", model=LUND_MODEL), copy, overwrite=True, overrides=FAST, cache_dir=lund_cache
    )
    assert json.loads((copy / "manifest.json").read_text())["num_images"] == 12
    assert not list(tmp_path.glob(".copy*"))


@pytest.mark.slow  # the shared SIFT map takes ~15 s to build (~60 s on a loaded machine)
def test_map_build_gives_a_pose_guided_matcher_the_reference_poses(fast_map, lund_cache, tmp_path):
    """``matching.model=guided`` in a map build matches reference pairs within the epipolar band of
    their known poses (as the pipeline's reference_matches stage does), and its matches are cached
    apart from the plain matcher's."""
    from semloc.io.h5 import iter_entries
    from semloc.map import MapSource, build_map
    from semloc.matching.guided import epipolar_distances, fundamental_matrix

    guided = [*FAST, "matching.model=guided", "matching.options.inner=nn", "matching.options.band=2.0"]
    before = set(lund_cache.glob("reference_matches/*/matches.h5"))
    build_map(
        LUND_IMAGES, MapSource("colmap", model=LUND_MODEL), tmp_path / "map", overrides=guided, cache_dir=lund_cache
    )
    new = set(lund_cache.glob("reference_matches/*/matches.h5")) - before
    assert len(new) == 1 and before, (before, new)  # keyed apart from the plain NN matches of fast_map
    ds = load_colmap(LUND_IMAGES, LUND_MODEL)
    recs = {r.name: r for r in ds.references}
    feats = tmp_path / "map" / "features.h5"  # the map's (every photo's): the same as each stage's
    kps = {name: arrays["keypoints"].astype(np.float64) for name, arrays in iter_entries(feats)}

    def worst_distance(path: Path) -> float:
        worst = 0.0
        for key, arrays in iter_entries(path):
            n0, n1 = key.split("/", 1)
            m = arrays["matches0"]
            ok = np.flatnonzero(m >= 0)
            F = fundamental_matrix(recs[n0].camera, recs[n0].pose, recs[n1].camera, recs[n1].pose)
            d = epipolar_distances(kps[n0][ok], kps[n1][m[ok]], F)
            worst = max(worst, float(np.diag(d).max()) if len(ok) else 0.0)
        return worst

    assert worst_distance(next(iter(new))) <= 2.0 + 1e-6
    assert max(worst_distance(p) for p in before) > 2.0  # plain NN matches do leave the band


@pytest.mark.slow  # the shared SIFT map takes ~15 s to build (~60 s on a loaded machine)
def test_progressive_map_matches_only_the_images_it_needs(lund_cache, tmp_path):
    """With ``localization.progressive`` (the default preset's) a map localizes a photo matching its
    retrieved images in rank order and stops once the rule passes: fewer images matched, the same
    pose as a map that matches all of them (``progressive=false``)."""
    from semloc.map import Map, MapSource, build_map

    prog = [*FAST, "localization.early_stop_inliers=30", "localization.early_stop_inlier_ratio=0.4"]
    model = write_fold_model(tmp_path / "model", exclude="DSC_0005.JPG")
    source = MapSource("colmap", model=model)
    build_map(LUND_IMAGES, source, tmp_path / "map", overrides=prog, cache_dir=lund_cache)
    all_ = [*FAST, "localization.progressive=false"]
    build_map(LUND_IMAGES, source, tmp_path / "every", overrides=all_, cache_dir=lund_cache)
    photo = LUND_IMAGES / "DSC_0005.JPG"
    every = Map.load(tmp_path / "every").localize(photo)
    early = Map.load(tmp_path / "map").localize(photo)
    assert every.success and early.success
    assert every.matched == every.retrieved and len(every.retrieved) == 4
    assert early.retrieved == every.retrieved and early.matched == early.retrieved[: len(early.matched)]
    assert 1 <= len(early.matched) < len(early.retrieved) and early.num_inliers >= 30
    dt, dr = pose_error(Pose.from_qt(early.qvec, early.tvec), Pose.from_qt(every.qvec, every.tvec))
    assert dt < 0.05 * median_spacing(gt_poses()) and dr < 0.5, (dt, dr)
    assert {"matching", "pose", "total"} <= set(early.timings)


class _CountingMatcher:
    """A map's matcher that counts its calls."""

    def __init__(self, matcher):
        self.matcher, self.name, self.calls = matcher, matcher.name, 0

    def __call__(self, f0, f1):
        self.calls += 1
        return self.matcher(f0, f1)


@pytest.mark.slow  # the shared SIFT map takes ~15 s to build (~60 s on a loaded machine)
def test_map_cascade_takes_the_cheap_pose_only_under_the_rule(fast_map):
    """``Map.localize`` runs the same cascade as the pipeline (``localization.cascade``): with the map's
    photos matched by Sinkhorn and mutual nearest neighbours as the cheap matcher, a photo whose NN pose
    passes the early-stop rule is localized without a Sinkhorn call and says so; with a threshold nobody
    meets it is localized exactly as without the cascade."""
    from semloc.config import replace
    from semloc.map import Map

    base = Map.load(fast_map)
    rule = {"early_stop_inliers": 30, "early_stop_inlier_ratio": 0.4}
    sinkhorn = {"model": "sinkhorn", "sinkhorn_iterations": 50, "temperature": 0.01, "match_threshold": 0.3}

    def variant(**loc) -> Map:
        conf = replace(base.conf, {"matching": sinkhorn, "localization": {**rule, **loc}})
        m = Map(base.path, base.manifest, conf)
        m.matcher = _CountingMatcher(m.matcher)  # type: ignore[assignment]
        return m

    plain, cascade = variant(), variant(cascade="nn", cascade_options={"ratio_threshold": 0.9})
    never = variant(cascade="nn", cascade_options={"ratio_threshold": 0.9}, cascade_min_inliers=10**6)
    photo = LUND_IMAGES / "DSC_0005.JPG"
    p, c, n = (m.localize(photo) for m in (plain, cascade, never))
    assert p.success and p.matcher == "sinkhorn" and p.cascade == "" and plain.matcher.calls == len(p.matched) >= 1
    assert c.success and c.cascade == "accepted" and c.matcher == "nn" and cascade.matcher.calls == 0
    assert c.matched == c.cascade_matched == c.retrieved[: len(c.matched)] and c.num_inliers >= 30
    dt, dr = pose_error(Pose.from_qt(c.qvec, c.tvec), Pose.from_qt(p.qvec, p.tvec))
    assert dt < 0.05 * median_spacing(gt_poses()) and dr < 0.5, (dt, dr)
    assert n.cascade == "escalated" and n.matcher == "sinkhorn" and never.matcher.calls == plain.matcher.calls
    keep = ("qvec", "tvec", "num_inliers", "num_matches", "matched", "success", "inliers", "confidence")
    assert {k: getattr(n, k) for k in keep} == {k: getattr(p, k) for k in keep}
    assert n.cascade_matched == n.retrieved and "cascade" in n.to_dict()


@pytest.mark.slow  # XFeat + LighterGlue on the Lund photos: about a minute on a loaded 2-core machine
def test_realtime_map_localizes_a_held_out_lund_photo(lund_cache, tmp_path):
    """``semloc map build --preset realtime`` (XFeat + LighterGlue) builds a map of eleven photos that
    localizes the twelfth within a few percent of the camera spacing, and ``Map.load`` (what
    ``semloc serve`` and ``semloc localize`` open) takes it."""
    from semloc.map import Map

    held = "DSC_0005.JPG"
    model = write_fold_model(tmp_path / "model", exclude=held)
    sets = ["retrieval.num_loc=4", "retrieval.num_clusters=32", "mapping.num_threads=1"]
    args = ["--images", LUND_IMAGES, "--colmap", model, "--output", tmp_path / "map", "--cache", lund_cache]
    assert cli("map", "build", *args, "--preset", "realtime", *[a for kv in sets for a in ("--set", kv)]) == 0
    m = Map.load(tmp_path / "map")
    assert (m.conf.features.model, m.conf.matching.model) == ("xfeat", "lighterglue")
    res = m.localize(LUND_IMAGES / held)
    assert res.success and res.matcher == "lighterglue" and res.num_inliers >= 50, res.reason
    dt, dr = pose_error(Pose.from_qt(res.qvec, res.tvec), gt_poses()[held])
    assert dt < 0.05 * median_spacing(gt_poses()) and dr < 0.2, (dt, dr)  # measured: 2.6 %, 0.04°


def _tree_state(root: Path) -> dict[str, tuple[int, int]]:
    return {p.relative_to(root).as_posix(): (p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*")}


@pytest.mark.slow  # the shared SIFT map takes ~15 s to build (~60 s on a loaded machine)
def test_localize_never_modifies_the_map(fast_map, tmp_path):
    from semloc.map import content_hash

    before_hash, before_state = content_hash(fast_map), _tree_state(fast_map)
    out = tmp_path / "res.jsonl"
    assert (
        cli("localize", "--map", fast_map, LUND_IMAGES / "DSC_0005.JPG", LUND_IMAGES / "DSC_0001.JPG", "--output", out)
        == 0
    )
    assert content_hash(fast_map) == before_hash == json.loads((fast_map / "manifest.json").read_text())["content_hash"]
    assert _tree_state(fast_map) == before_state
    recs = read_results(out)
    assert [r["name"] for r in recs] == ["DSC_0005.JPG", "DSC_0001.JPG"]
    # the default camera_mode (estimate) refines the EXIF focal length with the pose
    assert all(r["success"] and r["camera_source"] == "refined" and r["camera_mode"] == "estimate" for r in recs)


@pytest.mark.slow  # the shared SIFT map takes ~15 s to build (~60 s on a loaded machine)
def test_map_localizes_in_memory_from_several_threads_and_writes_no_file(fast_map, tmp_path, monkeypatch):
    """One photo goes through no temporary file, and concurrent localizations give the serial answers."""
    import tempfile
    from concurrent.futures import ThreadPoolExecutor

    from semloc.map import Map

    temp = tmp_path / "tmp"
    temp.mkdir()
    monkeypatch.setenv("TMPDIR", str(temp))
    monkeypatch.setattr(tempfile, "tempdir", str(temp))
    before = _tree_state(fast_map)
    the_map = Map.load(fast_map)
    photos = [LUND_IMAGES / n for n in ("DSC_0005.JPG", "DSC_0001.JPG", "DSC_0009.JPG")]

    def record(photo: Path) -> dict:
        rec = the_map.localize(photo).to_dict()
        del rec["timings"]
        return rec

    serial = [record(p) for p in photos]
    with ThreadPoolExecutor(3) as pool:
        concurrent = list(pool.map(record, photos * 2))
    assert concurrent == serial * 2
    assert all(r["success"] and 0 < len(r["inliers"]) <= r["num_inliers"] for r in serial)
    assert sorted(p.name for p in temp.rglob("*")) == []
    assert _tree_state(fast_map) == before


@pytest.mark.slow  # the shared SIFT map takes ~15 s to build (~60 s on a loaded machine)
def test_api_in_memory_example_localizes_a_held_out_photo(fast_map, tmp_path):
    """docs/api.md opens with the in-memory example (image array → pose, under 15 lines); it runs as written."""
    import re

    doc = Path(__file__).resolve().parents[1] / "docs" / "api.md"
    blocks = re.findall(r"```python\n(.*?)```", doc.read_text(), flags=re.S)
    example = next(b for b in blocks if "localize_query(" in b)
    assert len([line for line in example.splitlines() if line.strip()]) <= 15
    script = tmp_path / "example.py"
    script.write_text(example)
    proc = subprocess.run(
        [sys.executable, str(script), str(fast_map), str(LUND_IMAGES / "DSC_0005.JPG")],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    inliers = int(proc.stdout.split()[0])
    assert inliers >= 30, proc.stdout
    centre = np.array([float(v) for v in re.search(r"\[([^\]]+)\]", proc.stdout).group(1).split()])
    truth = gt_poses()["DSC_0005.JPG"].center
    assert np.linalg.norm(centre - truth) < 0.05 * median_spacing(gt_poses()), proc.stdout


@pytest.mark.slow  # the shared SIFT map takes ~15 s to build (~60 s on a loaded machine)
def test_map_from_another_version_or_feature_model(fast_map, tmp_path):
    import yaml

    from semloc.map import Map, MapError

    other = tmp_path / "other-version"
    shutil.copytree(fast_map, other)
    manifest = json.loads((other / "manifest.json").read_text())
    # a map of the same format from an earlier semloc (0.1.0 maps in 0.2.0) loads as it is
    (other / "manifest.json").write_text(json.dumps({**manifest, "semloc_version": "0.1.0"}))
    assert Map.load(other).manifest["semloc_version"] == "0.1.0"
    (other / "manifest.json").write_text(json.dumps({**manifest, "semloc_version": "9.0.0"}))
    with pytest.raises(MapError, match=r"map made by semloc 9.0.0, newer than this semloc") as err:
        Map.load(other)
    assert "\n" not in str(err.value)
    proc = cli_subprocess("localize", "--map", other, LUND_IMAGES / NAMES[0], "--output", tmp_path / "x.jsonl")
    assert proc.returncode == 2 and proc.stderr.strip().splitlines()[-1].split(" ", 1)[1].startswith("ERROR semloc:")
    assert not (tmp_path / "x.jsonl").exists()
    feats = tmp_path / "other-features"
    shutil.copytree(fast_map, feats)
    conf = yaml.safe_load((feats / "config.yaml").read_text())
    conf["features"]["max_keypoints"] = 1024
    (feats / "config.yaml").write_text(yaml.safe_dump(conf))
    with pytest.raises(MapError, match=r"features.h5 was made with another feature model"):
        Map.load(feats)
    (feats / "config.yaml").write_text(yaml.safe_dump({**conf, "features": {**conf["features"], "model": "aliked"}}))
    with pytest.raises(MapError, match=r"manifest feature model sift"):
        Map.load(feats)
    with pytest.raises(MapError, match=r"is not a semloc map"):
        Map.load(LUND_IMAGES)


@pytest.mark.slow  # the shared SIFT map takes ~15 s to build (~60 s on a loaded machine)
def test_localize_bad_inputs(fast_map, tmp_path):
    from semloc.map import IntrinsicsError, Map

    m = Map.load(fast_map)
    with pytest.raises(IntrinsicsError, match=r"camera is 640x480 but the photo is 648x968"):
        m.localize(
            LUND_IMAGES / NAMES[0], intrinsics={"model": "PINHOLE", "width": 640, "height": 480, "params": [1, 1, 1, 1]}
        )
    with pytest.raises(IntrinsicsError, match=r"intrinsics.params: SIMPLE_RADIAL takes 4 numbers"):
        m.localize(LUND_IMAGES / NAMES[0], intrinsics={"model": "SIMPLE_RADIAL", "params": [1, 2]})
    with pytest.raises(ImageDecodeError):
        m.localize(b"not an image")
    proc = cli_subprocess("localize", "--map", fast_map, tmp_path / "missing.jpg", "--output", tmp_path / "r.jsonl")
    assert proc.returncode == 2 and "ERROR semloc: photo not found" in proc.stderr
    proc = cli_subprocess(
        "localize",
        "--map",
        fast_map,
        LUND_IMAGES / NAMES[0],
        "--intrinsics",
        "{bad json",
        "--output",
        tmp_path / "r.jsonl",
    )
    assert proc.returncode == 2 and "ERROR semloc: --intrinsics: not valid JSON" in proc.stderr


@pytest.mark.slow  # a fresh interpreter imports torch: 5-90 s on the loaded shared machine
def test_map_build_error_is_one_stderr_line(tmp_path):
    proc = cli_subprocess(
        "map", "build", "--images", LUND_IMAGES, "--colmap", tmp_path / "nope", "--output", tmp_path / "m"
    )
    assert proc.returncode == 2
    last = proc.stderr.strip().splitlines()[-1]
    assert last.split(" ", 1)[1].startswith("ERROR semloc:") and "COLMAP model folder not found" in last


def test_map_build_bad_inputs_cli(tmp_path, caplog):
    with caplog.at_level(logging.ERROR, logger="semloc"):
        assert (
            cli("map", "build", "--images", LUND_IMAGES, "--colmap", tmp_path / "nope", "--output", tmp_path / "m") == 2
        )
    errors = [r.getMessage() for r in caplog.records if r.levelno == logging.ERROR]
    assert errors == [f"COLMAP model folder not found: {tmp_path / 'nope'}"]
    caplog.clear()
    poses = write_submission(tmp_path / "p.txt", gt_poses())
    lines = poses.read_text().splitlines()
    lines[2] = lines[2].rsplit(" ", 1)[0] + " nan"
    poses.write_text("\n".join(lines) + "\n")
    with caplog.at_level(logging.ERROR, logger="semloc"):
        assert cli("map", "build", "--images", LUND_IMAGES, "--poses", poses, "--output", tmp_path / "m") == 2
    errors = [r.getMessage() for r in caplog.records if r.levelno == logging.ERROR]
    assert len(errors) == 1 and errors[0].startswith(f"{poses}:3: pose: non-finite value") and "\n" not in errors[0]
    assert not (tmp_path / "m").exists() and not list(tmp_path.glob(".m.*"))


# -- leave-one-out accuracy on the Lund door --------------------------------------------------------


def _leave_one_out(
    tmp_path: Path, cache: Path, source_args, images: Path = LUND_IMAGES
) -> dict[str, tuple[float, float]]:
    """For each photo: map of the other 11 (``source_args(dir, held_out)`` → build arguments), then
    ``semloc localize`` with the ground-truth intrinsics. Returns {name: (metres, degrees)}."""
    gt = gt_poses()
    cam = gt_camera()
    errors = {}
    for name in NAMES:
        fold = tmp_path / name.split(".")[0]
        map_dir = fold / "map"
        args = source_args(fold, name)
        assert cli("map", "build", "--images", images, *args, "--output", map_dir, "--cache", cache, *SET_FAST) == 0
        out = fold / "result.txt"
        rc = cli(
            "localize",
            "--map",
            map_dir,
            images / name,
            "--intrinsics",
            intrinsics_json(cam),
            "--output",
            out,
            "--format",
            "txt",
        )
        assert rc == 0
        rec = read_results(out.with_name(out.name + ".jsonl"))[0]
        assert rec["success"], rec["reason"]
        assert rec["camera_source"] == "given" and rec["name"] == name
        assert name not in rec["retrieved"]
        line = out.read_text().split()
        assert line[0] == name
        est = Pose.from_qt(np.array(line[1:5], float), np.array(line[5:8], float))
        assert np.allclose(est.center, rec["center"])
        errors[name] = pose_error(est, gt[name])
    return errors


def _report(errors: dict[str, tuple[float, float]], spacing: float) -> str:
    rows = [f"{n}: {dt / spacing * 100:.3f} % of spacing, {dr:.4f} deg" for n, (dt, dr) in errors.items()]
    return "\n".join(rows)


@pytest.mark.slow
def test_lund_leave_one_out_colmap(tmp_path, lund_cache):
    spacing = median_spacing(gt_poses())
    errors = _leave_one_out(
        tmp_path, lund_cache, lambda fold, name: ["--colmap", write_fold_model(fold / "model", name)]
    )
    logging.getLogger(__name__).info(
        "leave-one-out (--colmap), median spacing %.4f:\n%s", spacing, _report(errors, spacing)
    )
    (Path(tmp_path) / "errors.json").write_text(json.dumps(errors))
    for name, (dt, dr) in errors.items():
        assert dr < 0.1 and dt < 0.01 * spacing, f"{name}: {dt:.4f} ({dt / spacing:.2%} of spacing), {dr:.4f} deg"


@pytest.mark.slow
def test_lund_leave_one_out_poses_and_exif_free_cameras(tmp_path, lund_cache):
    """``--poses`` (CSV) + ``--cameras`` on photos whose EXIF was stripped: intrinsics only from the file."""
    bare = tmp_path / "bare"
    bare.mkdir()
    for name in NAMES:
        strip_exif(LUND_IMAGES / name, bare / name)
        assert read_exif(bare / name).focal_35mm is None
    gt = gt_poses()
    spacing = median_spacing(gt)

    def source(fold: Path, held_out: str) -> list:
        fold.mkdir(parents=True, exist_ok=True)
        csv = fold / "poses.csv"
        rows = [
            f"{n},{','.join(map(repr, p.qvec.tolist()))},{','.join(map(repr, p.t.tolist()))}"
            for n, p in gt.items()
            if n != held_out
        ]
        csv.write_text("name,qw,qx,qy,qz,tx,ty,tz\n" + "\n".join(rows) + "\n")
        return ["--poses", csv, "--cameras", LUND_MODEL / "cameras.txt"]

    # the held-out photo is an EXIF-free copy too
    errors = _leave_one_out(tmp_path, tmp_path / "cache", source, images=bare)
    logging.getLogger(__name__).info(
        "leave-one-out (--poses), median spacing %.4f:\n%s", spacing, _report(errors, spacing)
    )
    for name, (dt, dr) in errors.items():
        assert dr < 0.1 and dt < 0.01 * spacing, f"{name}: {dt:.4f} ({dt / spacing:.2%} of spacing), {dr:.4f} deg"


@pytest.mark.slow  # the shared SIFT map takes ~15 s to build (~60 s on a loaded machine)
def test_exif_rotated_photo_localizes_like_the_upright_one(fast_map, tmp_path):
    """A copy stored turned by 90° with EXIF orientation 6 (as phones write) gives the same pose."""
    from semloc.map import Map

    upright = np.asarray(Image.open(LUND_IMAGES / "DSC_0005.JPG").convert("RGB"))
    src_exif = Image.open(LUND_IMAGES / "DSC_0005.JPG").getexif()
    for orientation in (6, 8, 3):
        exif = Image.Exif()
        exif[0x0112] = orientation
        sub = exif.get_ifd(0x8769)
        for tag, value in src_exif.get_ifd(0x8769).items():
            sub[tag] = value
        Image.fromarray(np.ascontiguousarray(_STORED[orientation](upright))).save(
            tmp_path / f"rot{orientation}.png", exif=exif
        )
    Image.fromarray(upright).save(tmp_path / "upright.png", exif=src_exif)
    m = Map.load(fast_map)
    ref = m.localize(tmp_path / "upright.png", name="DSC_0005.JPG")
    assert ref.success and ref.camera_source == "refined"
    for orientation in (6, 8, 3):
        res = m.localize(tmp_path / f"rot{orientation}.png", name="DSC_0005.JPG")
        assert res.success and res.image_size == [648, 968] and res.camera == ref.camera
        dt, dr = pose_error(res.pose, ref.pose)
        assert dt < 1e-6 and dr < 1e-6 and res.num_inliers == ref.num_inliers
    # the same photo given as bytes (as the service receives it) and as an array
    res = m.localize((tmp_path / "rot6.png").read_bytes(), name="DSC_0005.JPG")
    assert res.camera_source == "refined" and pose_error(res.pose, ref.pose)[1] < 1e-6
    # the EXIF camera given as intrinsics: the pose of the EXIF camera kept fixed
    fixed = m.localize(tmp_path / "upright.png", name="DSC_0005.JPG", camera_mode="fixed")
    assert fixed.success and fixed.camera_source == "exif" and fixed.camera_mode == "fixed"
    res = m.localize(upright, intrinsics=fixed.camera, name="DSC_0005.JPG")
    assert res.camera_source == "given" and pose_error(res.pose, fixed.pose)[1] < 1e-6
    # inlier keypoints lie inside the upright image
    pts = np.array(ref.inliers)
    assert len(pts) >= ref.num_inliers * 0.9 and pts.min() >= 0 and (pts.max(0) < [648, 968]).all()


# -- the small benchmark: a map + semloc localize reproduces semloc run ---------------------------


@pytest.mark.slow
def test_tiny_benchmark_map_matches_semloc_run(tiny_pipeline_run, tmp_path):
    """References → ``semloc map build --poses --cameras`` with the run's preset, queries →
    ``semloc localize``: the same recall as ``semloc run`` (the shared tiny run fixture)."""
    from semloc.evaluation.evaluate import evaluate
    from semloc.io.poses import read_submission

    ds, result = tiny_pipeline_run["dataset"], tiny_pipeline_run["result"]
    overrides = [a for kv in tiny_pipeline_run["overrides"] for a in ("--set", kv)]
    refs = write_submission(tmp_path / "refs.txt", {r.name: r.pose for r in ds.references})
    cams = tmp_path / "cameras.txt"
    cams.write_text(
        "".join(
            f"{r.name} {r.camera.model} {r.camera.width} {r.camera.height} {' '.join(map(repr, r.camera.params.tolist()))}\n"
            for r in ds.references + ds.queries
        )
    )
    map_dir = tmp_path / "map"
    assert (
        cli(
            "map",
            "build",
            "--images",
            ds.image_dir,
            "--poses",
            refs,
            "--cameras",
            cams,
            "--output",
            map_dir,
            "--preset",
            "synth-tiny",
            *overrides,
        )
        == 0
    )
    out = tmp_path / "queries.txt"
    photos = [Path(ds.image_dir) / q.name for q in ds.queries]
    assert (
        cli(
            "localize",
            "--map",
            map_dir,
            *photos,
            "--relative-to",
            ds.image_dir,
            "--intrinsics",
            cams,
            "--output",
            out,
            "--format",
            "txt",
        )
        == 0
    )
    ours = read_submission(out)
    gt = {q.name: q.pose for q in ds.queries}
    conditions = {q.name: q.condition for q in ds.queries}
    metrics = evaluate(ours, gt, conditions)
    run_log = {json.loads(line)["name"]: json.loads(line) for line in Path(result.log).read_text().splitlines()}
    theirs = {n: Pose.from_qt(e["qvec"], e["tvec"]) for n, e in run_log.items() if not e["fallback"]}
    assert sorted(ours) == sorted(theirs)
    run_metrics = evaluate(theirs, gt, conditions)
    assert metrics["recall"] == run_metrics["recall"]
    # semloc run counts its fallback poses too: they are (here) never within a threshold
    assert metrics["recall"] == result.metrics["recall"]
    for n in ours:
        dt, dr = pose_error(ours[n], theirs[n])
        assert dt < 1e-6 and dr < 1e-4, n  # measured: 2e-13 m, 0 deg (the same computation)


def _similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) minimising |s R src + t - dst| (Umeyama)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    u, sig, vt = np.linalg.svd(b.T @ a / len(src))
    d = np.eye(3)
    d[2, 2] = np.sign(np.linalg.det(u @ vt))
    rot = u @ d @ vt
    scale = float(np.trace(np.diag(sig) @ d) / (a**2).sum(1).mean())
    return scale, rot, mu_d - scale * rot @ mu_s


@pytest.mark.slow
def test_sfm_map_without_poses(tmp_path, lund_cache, capsys):
    """``--sfm`` on 11 photos without poses: a gauge-free map that localizes the twelfth; after a
    similarity alignment to the ground truth its cameras and the new photo's centre are close."""
    from semloc.map import Map

    photos = tmp_path / "photos"
    photos.mkdir()
    for name in NAMES:
        if name != "DSC_0005.JPG":
            shutil.copy(LUND_IMAGES / name, photos / name)
    out = tmp_path / "map"
    assert (
        cli(
            "map",
            "build",
            "--images",
            photos,
            "--sfm",
            "--cameras",
            LUND_MODEL / "cameras.txt",
            "--output",
            out,
            *SET_FAST,
        )
        == 0
    )
    assert "gauge:          free" in capsys.readouterr().out
    m = Map.load(out)
    assert m.manifest["gauge"] == "free" and m.manifest["mapping"]["method"] == "sfm"
    assert m.manifest["num_registered_images"] == 11
    gt = gt_poses()
    cams = m.reference_cameras()
    src = np.stack([c for _, c, _ in cams])
    dst = np.stack([gt[n].center for n, _, _ in cams])
    s, rot, t = _similarity(src, dst)
    spacing = median_spacing(gt)
    assert np.linalg.norm(s * src @ rot.T + t - dst, axis=1).max() < 0.05 * spacing
    res = m.localize(LUND_IMAGES / "DSC_0005.JPG", intrinsics=gt_camera())
    assert res.success
    centre = s * rot @ np.array(res.center) + t
    assert np.linalg.norm(centre - gt["DSC_0005.JPG"].center) < 0.05 * spacing


def test_build_cache_is_shared_across_subsets_and_dropped_when_a_photo_changes(tmp_path, caplog):
    """The map's features stage in a ``--cache`` folder: a build over another subset of the same photos
    extracts only the photos no finished stage made from the same file; the same subset again reuses the
    finished stage; a photo replaced under the same name is extracted again, with a warning."""
    import dataclasses

    from semloc.features.extract import read_features
    from semloc.io.h5 import list_entries
    from semloc.map.build import MAP_STAGES, map_config, plan_map, stage_config
    from semloc.pipeline.run import run_stages

    photos, work = tmp_path / "photos", tmp_path / "cache"
    photos.mkdir()
    for name in NAMES[:3]:
        shutil.copy(LUND_IMAGES / name, photos / name)
    conf = map_config("default", [*FAST[:5], "features.max_keypoints=256"])

    def features(names: list[str]):
        ds = load_images(photos)
        ds = dataclasses.replace(ds, references=[r for r in ds.references if r.name in names])
        stages = plan_map(ds, conf, work, tuple(s for s in MAP_STAGES if s.name == "features"))
        caplog.clear()
        with caplog.at_level(logging.INFO):
            run_stages(stages, ds, stage_config(conf), work)
        return stages["features"]

    first = features(NAMES[:2])
    kp0 = read_features(first.outputs["features"], NAMES[0]).keypoints
    assert "extracted 2 images" in caplog.text
    second = features(NAMES[1:3])
    assert second.hash != first.hash and "1 image(s) reused" in caplog.text and "extracted 1 images" in caplog.text
    assert sorted(list_entries(second.outputs["features"])) == NAMES[1:3]  # each photo extracted once
    assert np.array_equal(
        read_features(second.outputs["features"], NAMES[1]).keypoints,
        read_features(first.outputs["features"], NAMES[1]).keypoints,
    )
    assert features(NAMES[:2]).skipped and "extracted" not in caplog.text  # the same photos: a finished stage
    shutil.copy(LUND_IMAGES / NAMES[5], photos / NAMES[0])  # another photo under the same name
    third = features(NAMES[:2])
    assert third.hash not in (first.hash, second.hash)  # the photo's stamp is in the stage key
    assert "changed since their features were cached" in caplog.text and NAMES[0] in caplog.text
    assert "extracted 1 images" in caplog.text  # the changed one; NAMES[1] reused
    assert sorted(list_entries(third.outputs["features"])) == NAMES[:2]
    assert not np.array_equal(read_features(third.outputs["features"], NAMES[0]).keypoints, kp0)


@pytest.mark.slow  # the shared SIFT map takes ~15 s to build (~60 s on a loaded machine)
def test_localize_normalizes_a_dark_photo_on_request(fast_map, tmp_path):
    """``normalize``: ``auto`` leaves a daylight photo exactly as it is and raises the contrast of an
    under-exposed copy (the record says so), from Map.localize and from ``semloc localize``."""
    from semloc.errors import SemlocError
    from semloc.map import Map

    src = Image.open(LUND_IMAGES / "DSC_0005.JPG")
    photo = np.asarray(src.convert("RGB")).astype(np.float32)
    dark = tmp_path / "dark.png"  # about 10x under-exposed, 8 bits, the EXIF kept
    Image.fromarray(np.round(photo * 0.1).astype(np.uint8)).save(dark, exif=src.getexif())
    m = Map.load(fast_map)
    plain = m.localize(LUND_IMAGES / "DSC_0005.JPG", name="DSC_0005.JPG")
    auto = m.localize(LUND_IMAGES / "DSC_0005.JPG", name="DSC_0005.JPG", normalize="auto")
    assert plain.success and plain.normalized == "" and auto.normalized == ""
    assert auto.qvec == plain.qvec and auto.tvec == plain.tvec and auto.num_inliers == plain.num_inliers
    as_is = m.localize(dark, name="DSC_0005.JPG", normalize="none")
    lifted = m.localize(dark, name="DSC_0005.JPG", normalize="auto")
    assert as_is.normalized == "" and lifted.normalized == "clahe"
    # SIFT finds nothing in the dark copy as it is; normalized, it gives the daylight pose
    # (measured: 2038 keypoints, 823 inliers, 1.4 cm and 0.004 deg from the daylight photo's pose)
    assert not as_is.success and as_is.reason == "no keypoints detected in the photo"
    assert lifted.success and lifted.num_keypoints > 1500 and lifted.num_inliers > 400
    dt, dr = pose_error(lifted.pose, plain.pose)
    assert dt < 0.1 and dr < 0.5, (dt, dr)
    with pytest.raises(SemlocError, match="normalize: 'histeq' is not one of none, clahe, gamma, auto"):
        m.localize(dark, normalize="histeq")
    out = tmp_path / "res.jsonl"
    assert cli("localize", "--map", fast_map, dark, "--normalize", "auto", "--output", out) == 0
    (rec,) = read_results(out)
    assert rec["normalized"] == "clahe" and rec["success"]  # named dark.png: its own RANSAC seed


@pytest.mark.slow  # the SIFT map (~15 s) and an XFeat map of the same fold
def test_fused_map_localizes_with_both_families_in_one_pnp(fast_map, lund_cache, tmp_path):
    """``FusedMap`` (``semloc localize --fuse``): a SIFT map and an XFeat + LighterGlue map of the same
    eleven photos and poses localize the twelfth from both families' correspondences in one PnP, as
    accurately as either alone; a map of other references is refused in one line."""
    from semloc.map import FusedMap, Map, MapError

    held = "DSC_0005.JPG"
    model = write_fold_model(tmp_path / "model", exclude=held)
    sets = ["retrieval.num_loc=4", "retrieval.num_clusters=32", "mapping.num_threads=1"]
    args = ["--images", LUND_IMAGES, "--colmap", model, "--cache", lund_cache]
    sets_args = [a for kv in sets for a in ("--set", kv)]
    assert cli("map", "build", *args, "--output", tmp_path / "xfeat", "--preset", "realtime", *sets_args) == 0
    sift, xfeat = Map.load(fast_map), Map.load(tmp_path / "xfeat")
    fused = FusedMap([sift, xfeat])
    assert fused.families == ["sift", "xfeat"]
    res = fused.localize(LUND_IMAGES / held)
    alone = [m.localize(LUND_IMAGES / held) for m in (sift, xfeat)]
    assert res.success and all(a.success for a in alone), res.reason
    assert set(res.fused) == {"sift", "xfeat"} and min(res.fused.values()) >= 30, res.fused
    assert sum(res.fused.values()) == res.num_inliers and res.matcher == f"{sift.matcher.name}+lighterglue"
    assert res.retrieved == alone[0].retrieved and res.num_keypoints == sum(a.num_keypoints for a in alone)
    truth = gt_poses()[held]
    dt, dr = pose_error(res.pose, truth)
    assert dt < 0.05 * median_spacing(gt_poses()) and dr < 0.2, (dt, dr)
    assert 0 < len(res.inliers) <= res.num_inliers  # the inlier keypoints of both families, each once
    # the CLI: --fuse, the record's fused field
    out = tmp_path / "res.jsonl"
    assert cli("localize", "--map", fast_map, "--fuse", tmp_path / "xfeat", LUND_IMAGES / held, "--output", out) == 0
    (rec,) = read_results(out)
    assert rec["success"] and rec["fused"] == res.fused and rec["qvec"] == res.qvec
    # the service: semloc serve --fuse, a real uvicorn; the record over HTTP is the CLI's
    from test_service import _upload, start_server

    srv = start_server(fast_map, tmp_path / "srv", "--fuse", str(tmp_path / "xfeat"))
    try:
        got = srv.post("/localize", **_upload(LUND_IMAGES / held))
        assert got.status_code == 200, got.text
        over_http = got.json()  # one torch thread in the server: the same families, the same pose within noise
        assert over_http["success"] and set(over_http["fused"]) == {"sift", "xfeat"}
        dt, dr = pose_error(Pose.from_qt(over_http["qvec"], over_http["tvec"]), truth)
        assert dt < 0.05 * median_spacing(gt_poses()) and dr < 0.2, (dt, dr)
        assert srv.get("/map/topdown.png").status_code == 200
    finally:
        assert srv.stop() == 0, srv.log_text()[-3000:]
    # a 10x under-exposed copy: SIFT finds no keypoint in it, XFeat (leading) localizes it alone
    src = Image.open(LUND_IMAGES / held)
    dark = tmp_path / "dark.png"
    Image.fromarray(np.round(np.asarray(src.convert("RGB"), np.float32) * 0.1).astype(np.uint8)).save(
        dark, exif=src.getexif()
    )
    assert sift.localize(dark).reason == "no keypoints detected in the photo"
    in_the_dark = FusedMap([xfeat, sift]).localize(dark, name=held)
    assert in_the_dark.matcher == "lighterglue" and in_the_dark.num_keypoints > 0
    if in_the_dark.success:
        assert in_the_dark.fused["sift"] == 0 and in_the_dark.fused["xfeat"] == in_the_dark.num_inliers
    # a map of another fold (DSC_0006 left out instead) is not the same references
    other = write_fold_model(tmp_path / "model6", exclude="DSC_0006.JPG")
    o_args = ["--images", LUND_IMAGES, "--colmap", other, "--cache", lund_cache, "--output", tmp_path / "other"]
    assert cli("map", "build", *o_args, *SET_FAST) == 0
    with pytest.raises(MapError, match=r"other: not the reference images of .* \(2 differ, e\.g\. DSC_0005\.JPG\)"):
        FusedMap.load([fast_map, tmp_path / "other"])
    with pytest.raises(MapError, match="needs two maps or more"):
        FusedMap([sift])
    # the same photos with one reference moved by 0.3 map units: not the same poses
    shifted = write_fold_model(tmp_path / "shifted", exclude=held)
    lines = (shifted / "images.txt").read_text().splitlines()
    first = lines[0].split()
    first[5] = repr(float(first[5]) + 0.3)
    (shifted / "images.txt").write_text("\n".join([" ".join(first), *lines[1:]]) + "\n")
    s_args = ["--images", LUND_IMAGES, "--colmap", shifted, "--cache", lund_cache, "--output", tmp_path / "moved"]
    assert cli("map", "build", *s_args, *SET_FAST) == 0
    with pytest.raises(MapError, match=rf"moved: reference {first[-1]} has another pose than in .*fast-map"):
        FusedMap.load([fast_map, tmp_path / "moved"])


@pytest.mark.slow  # a SIFT map of 11 Lund photos, its stages shared with fast_map (~10 s)
def test_map_keeps_its_retrieval_checkpoint(lund_cache, tmp_path):
    """A map built with ``retrieval.method=checkpoint`` keeps a copy of the checkpoint named by its hash
    and describes new photos with it: replacing the original file or moving the map changes nothing;
    a tampered copy, or in a map from before copies were kept a changed original, is refused in one line."""
    import shutil

    import torch

    from semloc.map import Map, MapError, MapSource, build_map
    from semloc.retrieval.checkpoint import save_checkpoint
    from semloc.retrieval.netvlad import NetVLAD

    def layer(seed: int) -> NetVLAD:
        g = torch.Generator().manual_seed(seed)
        centroids = torch.nn.functional.normalize(torch.randn(8, 128, generator=g), dim=1).numpy()
        return NetVLAD.from_vocabulary(centroids, 30.0)

    ckpt = tmp_path / "netvlad.pth"
    save_checkpoint(ckpt, layer(0), "netvlad", num_clusters=8, dim=128)
    model = write_fold_model(tmp_path / "model", exclude="DSC_0005.JPG")
    sets = [*FAST, "retrieval.method=checkpoint", f"retrieval.checkpoint={ckpt}", "retrieval.num_loc=3"]
    build_map(LUND_IMAGES, MapSource("colmap", model=model), tmp_path / "map", overrides=sets, cache_dir=lund_cache)
    meta = json.loads((tmp_path / "map" / "global" / "retrieval.json").read_text())
    kept = tmp_path / "map" / "global" / meta["checkpoint_file"]
    assert kept.read_bytes() == ckpt.read_bytes() and meta["checkpoint_file"].startswith("checkpoint-")
    photo = read_image(LUND_IMAGES / "DSC_0005.JPG")
    first = Map.load(tmp_path / "map").localize(photo, name="DSC_0005.JPG")
    assert first.success and len(first.retrieved) == 3
    save_checkpoint(ckpt, layer(1), "netvlad", num_clusters=8, dim=128)  # the original file changes
    shutil.move(tmp_path / "map", tmp_path / "moved")
    again = Map.load(tmp_path / "moved")
    assert again.conf.retrieval.checkpoint == str(tmp_path / "moved" / "global" / meta["checkpoint_file"])
    assert again.localize(photo, name="DSC_0005.JPG").retrieved == first.retrieved
    moved_copy = tmp_path / "moved" / "global" / meta["checkpoint_file"]
    moved_copy.write_bytes(ckpt.read_bytes())
    with pytest.raises(MapError, match=r"checkpoint-.*differs from the one the map was built with"):
        Map.load(tmp_path / "moved")
    # a map written before maps kept a copy names the file it was built with: a changed file is refused
    legacy = {k: v for k, v in meta.items() if k not in ("checkpoint_file", "checkpoint_sha256")}
    (tmp_path / "moved" / "global" / "retrieval.json").write_text(json.dumps(legacy))
    os.utime(ckpt, (meta["checkpoint"]["mtime"] + 5, meta["checkpoint"]["mtime"] + 5))
    with pytest.raises(MapError, match=r"retrieval checkpoint .*netvlad.pth changed since the map was built"):
        Map.load(tmp_path / "moved")
