"""The rendered benchmark: determinism, exact geometry, exact labels, reader, CLI, preview."""

from __future__ import annotations

import filecmp
import shutil
from pathlib import Path

import numpy as np
import pytest

from semloc.config import ConfigError, load_config
from semloc.datasets.synth import backproject, image_stats, load_synth_dataset, read_depth, read_instances, read_labels
from semloc.geometry import Pose, project
from semloc.semantics.cityscapes import LABELS, group_label_ids, label_by_name
from semloc.synth.config import SynthConfig

VALID_IDS = {lab.id for lab in LABELS if lab.id >= 0}
DYNAMIC_IDS = set(group_label_ids("human") + group_label_ids("vehicle"))

MICRO = {
    "name": "micro",
    "world": {"blocks_x": 1, "blocks_y": 1, "block_size": [20.0, 16.0], "texture_density": 10.0, "tree_spacing": 9.0},
    "dynamic": {"car_models": 1, "person_models": 1, "parked_cars": 12, "pedestrians": 12},
    "camera": {"width": 96, "height": 72},
    "sequences": [
        {"name": "ref", "role": "reference", "path": "car", "condition": "day", "frames": 2},
        {"name": "q", "role": "query", "path": "walk", "condition": "night", "frames": 1, "yaw_jitter": 30.0},
    ],
}


def _files(root: Path) -> list[str]:
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())


def _generate(tmp: Path, overrides: list[str]) -> Path:
    from semloc.synth.generate import generate

    generate(load_config(SynthConfig, MICRO, overrides), tmp)
    return tmp


@pytest.mark.slow  # renders three small cities (~25 s)
def test_same_seed_same_bytes_other_seed_other_city(tmp_path):
    a = _generate(tmp_path / "a", ["seed=3"])
    b = _generate(tmp_path / "b", ["seed=3"])
    c = _generate(tmp_path / "c", ["seed=4"])
    files = _files(a)
    assert files == _files(b) and len(files) > 20
    mismatch = [f for f in files if not filecmp.cmp(a / f, b / f, shallow=False)]
    assert not mismatch, f"not byte-identical: {mismatch}"
    # another seed: another city and other images
    assert (a / "poses.txt").read_text() != (c / "poses.txt").read_text()
    differ = [f for f in files if f.startswith(("images/", "labels/")) and not filecmp.cmp(a / f, c / f, shallow=False)]
    assert len(differ) == len([f for f in files if f.startswith(("images/", "labels/"))])
    from semloc.synth.world import build_world

    wa, wc = (build_world(load_config(SynthConfig, MICRO, [f"seed={s}"]).world, s) for s in (3, 4))

    def heights(w):
        return sorted(
            round(float(p.positions[:, 2].max()), 3)
            for o in w.objects
            if o.label == "building"  # noqa: E731
            for p in o.parts[:1]
        )

    assert heights(wa) != heights(wc)


def test_resume_rerenders_missing_frames_identically(tiny_benchmark, tmp_path):
    from semloc.synth import generate_benchmark

    copy = tmp_path / "copy"
    shutil.copytree(tiny_benchmark, copy)
    victims = ["q_night_car/00001", "ref_walk/00004"]
    for v in victims:
        for sub, ext in (
            ("meta", "json"),
            ("images", "png"),
            ("labels", "png"),
            ("depth", "png"),
            ("instances", "png"),
        ):
            (copy / sub / f"{v}.{ext}").unlink()
    (copy / "poses.txt").unlink()
    report = generate_benchmark("tiny", copy, seed=0)
    assert report.frames_rendered == len(victims)
    files = _files(tiny_benchmark)
    assert files == _files(copy)
    mismatch = [f for f in files if not filecmp.cmp(tiny_benchmark / f, copy / f, shallow=False)]
    assert not mismatch, f"resumed frames differ: {mismatch}"


def test_config_mismatch_and_bad_values_are_clear_errors(tiny_benchmark):
    from semloc.synth import generate_benchmark

    with pytest.raises(ConfigError, match="different config"):
        generate_benchmark("tiny", tiny_benchmark, seed=1)
    with pytest.raises(ConfigError, match="unknown condition 'foggy'"):
        load_config(SynthConfig, MICRO, ["sequences=[{name: x, condition: foggy}]"])
    with pytest.raises(ConfigError, match="world.blocks_x"):
        load_config(SynthConfig, MICRO, ["world.blocks_x=0"])


def test_tiny_reader_layout_and_sizes(tiny_benchmark):
    ds = load_synth_dataset(tiny_benchmark)
    assert len(ds.references) == 30 and len(ds.queries) == 20
    assert set(ds.conditions()) == {"day", "night", "autumn", "winter"}
    assert {r.sequence for r in ds.references} == {"ref_car", "ref_walk"}
    assert all(r.condition == "day" for r in ds.references)
    stats = image_stats(ds)
    for rec in ds.references + ds.queries:
        assert (ds.image_dir / rec.name).is_file()
        assert rec.camera.model == "PINHOLE" and (rec.camera.width, rec.camera.height) == (320, 240)
        assert np.allclose(rec.camera.params[2:], [160.0, 120.0])  # COLMAP principal point: image centre
        assert np.allclose(rec.pose.R @ rec.pose.R.T, np.eye(3), atol=1e-9)
        assert 0.0 <= stats[rec.name]["dynamic"] < 0.9
        assert read_labels(ds, rec.name).shape == (240, 320)
    # queries are offset from the reference path (other lane / sidewalk), never on top of a reference
    ref_c = np.array([r.pose.center for r in ds.references])
    q_c = np.array([q.pose.center for q in ds.queries])
    nearest = np.min(np.linalg.norm(q_c[:, None] - ref_c[None], axis=2), axis=1)
    assert np.all(nearest > 0.3) and np.median(nearest) < 15.0
    shares = [stats[r.name]["dynamic"] for r in ds.references + ds.queries]
    assert 0.01 < float(np.mean(shares)) < 0.3


def test_labels_are_valid_and_each_object_carries_its_class(tiny_benchmark):
    ds = load_synth_dataset(tiny_benchmark)
    seen: set[int] = set()
    for rec in ds.references + ds.queries:
        lab, inst = read_labels(ds, rec.name), read_instances(ds, rec.name)
        values = set(np.unique(lab).tolist())
        assert values <= VALID_IDS, f"{rec.name}: invalid labelIds {values - VALID_IDS}"
        seen |= values
        # every instance (a dynamic object) is one class, and a dynamic one; static scene has id 0
        ids = inst.reshape(-1)
        labs = lab.reshape(-1)
        dyn = ids > 0
        assert set(np.unique(labs[dyn]).tolist()) <= DYNAMIC_IDS
        assert not np.isin(labs[~dyn], list(DYNAMIC_IDS)).any()
        order = np.argsort(ids[dyn], kind="stable")
        pairs = np.unique(np.stack([ids[dyn][order], labs[dyn][order]], 1), axis=0)
        assert len(pairs) == len(np.unique(ids[dyn])), f"{rec.name}: an instance has several classes"
    names = {"road", "sidewalk", "building", "pole", "vegetation", "sky", "car", "person", "traffic sign"}
    assert {label_by_name(n).id for n in names} <= seen


def test_rendered_object_pixels_carry_its_class():
    """A car and a pedestrian rendered at known poses: their projected centres carry car/person + instance."""
    from semloc.geometry import Camera
    from semloc.synth.config import DynamicConfig, default_conditions
    from semloc.synth.dynamic import ModelLibrary, _pose
    from semloc.synth.geometry import SceneObject
    from semloc.synth.paths import rotation_from_angles
    from semloc.synth.render import SceneRenderer
    from semloc.synth.textures import TextureBank

    bank = TextureBank(0)
    lib = ModelLibrary(DynamicConfig(car_models=1, person_models=1), bank, 0)
    car, person = lib.cars[0], lib.people[0]
    objs = [
        SceneObject(car.label, car.parts, _pose(np.array([10.0, 2.0]), 0.3), instance=7, model=car.key),
        SceneObject(person.label, person.parts, _pose(np.array([8.0, -2.0]), 1.0), instance=300, model=person.key),
    ]
    cam = Camera.pinhole(100.0, 100.0, 80.0, 60.0, 160, 120)
    pose = Pose.from_center(rotation_from_angles(0.0, 0.0, 0.0), np.array([0.0, 0.0, 1.0]))
    r = SceneRenderer(160, 120)
    try:
        r.build(objs, bank, default_conditions()["day"], "day", 0, [])
        frame = r.render(cam, pose)
    finally:
        r.close()
    for world_pt, label, inst in (((10.0, 2.0, 0.7), "car", 7), ((8.0, -2.0, 1.1), "person", 300)):
        uv, _ = project(cam, pose, np.array([world_pt]))
        u, v = (int(round(c)) for c in uv[0])
        assert frame.labels[v, u] == label_by_name(label).id
        assert frame.instances[v, u] == inst
    assert set(np.unique(frame.labels).tolist()) == {label_by_name(n).id for n in ("car", "person", "sky")}


def test_ground_plane_depth_matches_intrinsics_exactly(tiny_benchmark):
    """Road pixels: the rendered depth equals the analytic ray/plane (z = 0) depth of the stated K."""
    ds = load_synth_dataset(tiny_benchmark)
    road = label_by_name("road").id
    for rec in ds.references[:20:4]:
        depth, lab = read_depth(ds, rec.name), read_labels(ds, rec.name)
        v, u = np.nonzero((lab == road) & (depth > 0) & (depth < 40))
        K, pose = rec.camera.K(), rec.pose
        rays_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(len(u))], 1)
        rays_w = rays_c @ pose.R  # camera → world directions (R^T · d)
        C = pose.center
        lam = -C[2] / rays_w[:, 2]  # ray parameter where z = 0; equals the optical-axis depth
        rel = np.abs(lam - depth[v, u]) / lam
        assert len(u) > 500
        assert np.median(rel) < 2e-3 and np.percentile(rel, 95) < 1e-2, rec.name


@pytest.mark.parametrize("pair", [("ref_car/00003.png", "ref_car/00004.png"), ("q_day_car/00001.png", None)])
def test_reprojection_with_depth_is_exact(tiny_benchmark, pair):
    """Back-project view A with its depth, reproject into B: labels agree (apart from occlusions), < 1 px."""
    ds = load_synth_dataset(tiny_benchmark)
    a = ds.record(pair[0])
    if pair[1] is None:  # the reference nearest to the query
        b = min(
            ds.references,
            key=lambda r: np.linalg.norm(r.pose.center - a.pose.center) + 5 * (1 - float(r.pose.R[2] @ a.pose.R[2])),
        )
    else:
        b = ds.record(pair[1])
    da, db = read_depth(ds, a.name), read_depth(ds, b.name)
    la, lb = read_labels(ds, a.name), read_labels(ds, b.name)
    h, w = da.shape
    ys, xs = np.nonzero(da > 0)
    keep = (ys % 2 == 0) & (xs % 2 == 0)
    px = np.stack([xs[keep], ys[keep]], 1)
    X = backproject(a.camera, a.pose, da, px)
    uv, z = project(b.camera, b.pose, X)
    inside = (z > 0.2) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 2) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 2)
    uv, z, X, px = uv[inside], z[inside], X[inside], px[inside]
    # bilinear depth of B at the reprojected position, on smooth surfaces only (no depth edge in the 2×2 cell)
    x0, y0 = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    cell = np.stack([db[y0, x0], db[y0, x0 + 1], db[y0 + 1, x0], db[y0 + 1, x0 + 1]], 1)
    smooth = (cell.min(1) > 0) & (cell.max(1) - cell.min(1) < 0.05 * cell.min(1))
    fx, fy = uv[:, 0] - x0, uv[:, 1] - y0
    zb = (
        cell[:, 0] * (1 - fx) * (1 - fy)
        + cell[:, 1] * fx * (1 - fy)
        + cell[:, 2] * (1 - fx) * fy
        + cell[:, 3] * fx * fy
    )
    visible = smooth & (np.abs(zb - z) < 0.01 * z + 0.02)  # not occluded in B
    assert visible.sum() > 0.2 * len(z) and visible.sum() > 1000
    # labels agree where B's 3×3 neighbourhood is one class
    ui, vi = np.round(uv[visible]).astype(int).T
    lab_b = lb[vi, ui]
    lab_a = la[px[visible, 1], px[visible, 0]]
    agree = np.mean(lab_a == lab_b)
    assert agree > 0.97, f"labels agree on only {agree:.3f} of the visible points"
    # pixel error: back-project B's interpolated depth at the reprojection and project back into A
    Kb = b.camera.K()
    rays = np.stack(
        [(uv[visible, 0] - Kb[0, 2]) / Kb[0, 0], (uv[visible, 1] - Kb[1, 2]) / Kb[1, 1], np.ones(int(visible.sum()))], 1
    )
    Xb = b.pose.inverse().transform(rays * zb[visible, None])
    back, _ = project(a.camera, a.pose, Xb)
    err = np.linalg.norm(back - px[visible], axis=1)
    assert np.median(err) < 0.1 and np.percentile(err, 99) < 1.0, (np.median(err), np.percentile(err, 99))


def test_cli_generate_and_preview(tmp_path):
    import yaml

    from semloc.cli import main

    cfg = tmp_path / "micro.yaml"
    cfg.write_text(yaml.safe_dump(MICRO))
    out = tmp_path / "ds"
    assert (
        main(
            ["-q", "synth", "--preset", "tiny", "--config", str(cfg), "--set", "world.blocks_x=0", "--output", str(out)]
        )
        == 2
    )  # invalid value: a clear error, exit status 2
    assert main(["-q", "synth", "--preset", "tiny", "--config", str(cfg), "--seed", "5", "--output", str(out)]) == 0
    ds = load_synth_dataset(out)
    assert len(ds.references) == 2 and len(ds.queries) == 1 and ds.meta["seed"] == 5
    assert main(["-q", "synth", "preview", str(out)]) == 0
    import cv2

    sheet = cv2.imread(str(out / "preview.png"))
    assert sheet is not None and sheet.shape[0] > 100 and sheet.shape[1] >= 3 * 2 * 320
