"""Features store: hloc-compatible layout, resume, --overwrite, and kill -9 during a real run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from semloc.features.base import ExtractorConfig, build_extractor
from semloc.features.extract import extract, features_info, read_features
from semloc.features.presets import extractor_preset
from semloc.io.h5 import H5Store, StoreError, list_entries, read_entry, read_staged_attrs
from semloc.testing import save_png, skimage_photo

SIFT = ExtractorConfig(model="sift", max_keypoints=300, resize_max=0, grayscale=True, remove_borders=0)


def _make_images(root: Path, count: int, size: tuple[int, int]) -> list[str]:
    """``count`` distinct real-photo crops (some in a subfolder), saved as PNG."""
    photos = [skimage_photo(n) for n in ("astronaut", "coffee", "chelsea", "rocket")]
    names = []
    for i in range(count):
        img = photos[i % len(photos)]
        h, w = img.shape[:2]
        scale = max(size[0] / w, size[1] / h) * (1.0 + 0.1 * (i // len(photos)))
        img = cv2.resize(img, (int(np.ceil(w * scale)), int(np.ceil(h * scale))), interpolation=cv2.INTER_AREA)
        img = img[: size[1], : size[0]]
        name = f"{'sub/' if i % 3 == 0 else ''}img{i:02d}.png"
        save_png(root / name, np.ascontiguousarray(img))
        names.append(name)
    return sorted(names)


@pytest.fixture(scope="module")
def images(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("store_images")
    _make_images(root, 6, (200, 150))
    return root


class Counting:
    """Wraps an extractor and counts the images it is run on."""

    def __init__(self, conf: ExtractorConfig):
        self.inner = build_extractor(conf)
        self.conf = self.inner.conf
        self.calls = 0

    def info(self):
        return self.inner.info()

    def too_small(self, width, height):
        return self.inner.too_small(width, height)

    def __call__(self, image):
        self.calls += 1
        return self.inner(image)


# -- layout -------------------------------------------------------------------------------------
@pytest.mark.parametrize("as_half", [True, False])
def test_hloc_layout(images, tmp_path, as_half):
    conf = ExtractorConfig(**{**SIFT.__dict__, "as_half": as_half})
    out = extract(images, conf, tmp_path / "feats.h5")
    with h5py.File(out, "r") as fh:
        assert "sub" in fh and isinstance(fh["sub"], h5py.Group)  # slashes in names nest groups
        assert "img00.png" in fh["sub"]
        for name in list_entries(out):
            grp = fh[name]
            assert set(grp.keys()) == {"keypoints", "descriptors", "scores", "image_size"}
            n = grp["keypoints"].shape[0]
            assert grp["keypoints"].shape == (n, 2) and grp["keypoints"].dtype == np.float32
            assert grp["descriptors"].shape == (128, n)  # descriptor-major, as hloc
            assert grp["descriptors"].dtype == (np.float16 if as_half else np.float32)
            assert grp["scores"].shape == (n,) and grp["scores"].dtype == np.float32
            np.testing.assert_array_equal(grp["image_size"][()], [200, 150])  # (w, h)
        attrs_info = features_info(out)
        assert attrs_info["family"] == "sift" and attrs_info["descriptor_dim"] == 128
    # round trip: what read_features returns is what the extractor produced
    from semloc.io.images import read_image

    direct = build_extractor(conf)(read_image(images / "img01.png"))
    stored = read_features(out, "img01.png")
    np.testing.assert_array_equal(stored.keypoints, direct.keypoints)
    np.testing.assert_allclose(stored.descriptors, direct.descriptors, atol=2e-3 if as_half else 0)
    assert stored.image_size == (200, 150)
    with pytest.raises(KeyError, match="nope.png"):
        read_features(out, "nope.png")


# -- resume and overwrite ---------------------------------------------------------------------------
def test_resume_skips_done_images(images, tmp_path):
    out = tmp_path / "feats.h5"
    first = sorted(p.relative_to(images).as_posix() for p in images.rglob("*.png"))[:4]
    counting = Counting(SIFT)
    extract(images, SIFT, out, names=first, extractor=counting)
    assert counting.calls == 4
    before = {name: read_entry(out, name) for name in first}
    counting = Counting(SIFT)
    extract(images, SIFT, out, extractor=counting)  # now all 6
    assert counting.calls == 2
    assert len(list_entries(out)) == 6
    for name in first:  # untouched
        for key, value in read_entry(out, name).items():
            np.testing.assert_array_equal(value, before[name][key])
    counting = Counting(SIFT)
    extract(images, SIFT, out, extractor=counting)
    assert counting.calls == 0


def test_overwrite_and_config_mismatch(images, tmp_path):
    out = tmp_path / "feats.h5"
    extract(images, SIFT, out)
    fewer = ExtractorConfig(**{**SIFT.__dict__, "max_keypoints": 20})
    with pytest.raises(StoreError, match="another config"):
        extract(images, fewer, out)
    counting = Counting(fewer)
    extract(images, fewer, out, overwrite=True, extractor=counting)
    assert counting.calls == 6
    assert all(len(read_features(out, n)) <= 20 for n in list_entries(out))
    assert features_info(out)["conf"]["max_keypoints"] == 20


def test_interrupted_staging_leftovers_are_handled(images, tmp_path):
    """A leftover temp file and an unreadable staged entry are dropped; the job finishes."""
    out = tmp_path / "feats.h5"
    staging = out.with_name(out.name + ".staging")
    staging.mkdir()
    (staging / ".abc.npz.tmp").write_bytes(b"half written")
    (staging / "0123.npz").write_bytes(b"not an npz")
    extract(images, SIFT, out)
    assert len(list_entries(out)) == 6 and not staging.exists()


def _die_after(count: int):
    """An image_transform that ends the process abruptly (like kill -9) after ``count`` images."""
    seen = []

    def transform(name, image):
        seen.append(name)
        if len(seen) > count:
            os._exit(0)
        return image

    return transform


def _interrupted_extract(images: Path, conf: ExtractorConfig, out: Path, count: int) -> None:
    pid = os.fork()
    if pid == 0:  # child: no cleanup handlers run on os._exit
        try:
            extract(images, conf, out, image_transform=_die_after(count))
        finally:
            os._exit(1)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0


def test_staged_entries_from_another_config(images, tmp_path):
    out = tmp_path / "feats.h5"
    _interrupted_extract(images, SIFT, out, count=2)
    assert not out.exists() and read_staged_attrs(out)["semloc_features"]["conf"]["max_keypoints"] == 300
    other = ExtractorConfig(**{**SIFT.__dict__, "max_keypoints": 20})
    with pytest.raises(StoreError, match="interrupted run with another config"):
        extract(images, other, out)
    assert not out.exists()  # the refused run merged nothing
    counting = Counting(other)
    extract(images, other, out, overwrite=True, extractor=counting)
    assert counting.calls == 6  # the staged entries were discarded, not merged
    assert all(len(read_features(out, n)) <= 20 for n in list_entries(out))
    # same config: the staged entries are reused
    out2 = tmp_path / "feats2.h5"
    _interrupted_extract(images, SIFT, out2, count=2)
    counting = Counting(SIFT)
    extract(images, SIFT, out2, extractor=counting)
    assert counting.calls == 4 and len(list_entries(out2)) == 6


def test_output_permissions(images, tmp_path):
    out = extract(images, SIFT, tmp_path / "feats.h5")
    umask = os.umask(0o022)
    os.umask(umask)
    assert out.stat().st_mode & 0o777 == 0o666 & ~umask


def test_store_refuses_second_writer(tmp_path):
    with H5Store(tmp_path / "x.h5"):
        with pytest.raises(StoreError, match="another process"):
            H5Store(tmp_path / "x.h5").open()


def test_unreadable_store_is_reported(tmp_path):
    (tmp_path / "x.h5").write_bytes(b"garbage")
    with pytest.raises(StoreError, match="x.h5"):
        H5Store(tmp_path / "x.h5").open()


def test_entry_reader_reads_what_the_store_wrote_and_names_what_is_missing(tmp_path):
    """EntryReader (many reads through one handle) gives back the arrays and attributes H5Store
    wrote, nested names included, and names the file, the entry and the array that are missing."""
    from semloc.errors import MissingEntryError
    from semloc.io.h5 import EntryReader

    kp = np.arange(12, dtype=np.float32).reshape(6, 2)
    with H5Store(tmp_path / "f.h5") as store:
        store.put("sub/a.png", {"keypoints": kp, "image_size": np.array([64, 48])}, {"source": "test"})
        store.put("b.png", {"keypoints": kp[:2]})
    with pytest.raises(FileNotFoundError, match=r"features file not found: .*nope.h5 \(run it\)"):
        EntryReader(tmp_path / "nope.h5", "features file", " (run it)")
    with EntryReader(tmp_path / "f.h5", "features file") as entries:
        assert "sub/a.png" in entries and "b.png" in entries and "c.png" not in entries
        assert entries.array_names("sub/a.png") == ["image_size", "keypoints"]
        assert np.array_equal(entries.array("sub/a.png", "keypoints"), kp)
        assert entries.shape("b.png", "keypoints") == (2, 2)
        assert entries.has("sub/a.png", "image_size") and not entries.has("b.png", "image_size")
        assert not entries.has("c.png", "keypoints")
        assert entries.attrs("sub/a.png")["source"] == "test"
        assert set(entries.arrays("sub/a.png")) == {"keypoints", "image_size"}
        with pytest.raises(MissingEntryError, match=r"'c.png' not found in features file .*f.h5"):
            entries.array("c.png", "keypoints")
        with pytest.raises(MissingEntryError, match=r"'b.png' has no 'image_size' in features file"):
            entries.array("b.png", "image_size")


# -- kill -9 during a real `semloc extract` run -------------------------------------------------------
KILL_OVERRIDES = {"max_keypoints": 512, "resize_max": 0}
KILL_CONF = [arg for key, value in KILL_OVERRIDES.items() for arg in ("--set", f"{key}={value}")]


def _semloc_command() -> list[str]:
    script = Path(sys.executable).with_name("semloc")
    return [str(script)] if script.exists() else [sys.executable, "-m", "semloc.cli"]


def _committed_files(out: Path) -> list[Path]:
    """The store's committed files: the .h5 and its shards (each written whole, then renamed)."""
    shards = out.with_name(out.name + ".shards")
    return ([out] if out.exists() else []) + (sorted(shards.glob("*.h5")) if shards.exists() else [])


def _check_store_consistent(out: Path) -> int:
    """The .h5 and every shard (if any) open and every entry in them is complete; returns the
    number of distinct entries they hold."""
    seen: set[str] = set()
    for path in _committed_files(out):
        names = list_entries(path)
        with h5py.File(path, "r") as fh:
            for name in names:
                grp = fh[name]
                assert set(grp.keys()) == {"keypoints", "descriptors", "scores", "image_size"}, name
                n = grp["keypoints"].shape[0]
                assert grp["descriptors"].shape == (128, n) and grp["scores"].shape == (n,), name
                grp["descriptors"][()]  # readable to the end
        seen |= set(names)
    return len(seen)


def _run_and_kill(cmd: list[str], out: Path, trigger) -> bool:
    """Start ``cmd``; SIGKILL it once ``trigger(out)`` is true. True if it was killed mid-run."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while proc.poll() is None and time.monotonic() < deadline:
            if trigger(out):
                proc.send_signal(signal.SIGKILL)
                break
            time.sleep(0.002)
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    return rc == -signal.SIGKILL


def _check_staging(out: Path) -> int:
    """Every staged entry is complete (atomic rename); returns how many there are."""
    staging = out.with_name(out.name + ".staging")
    files = sorted(staging.glob("*.npz")) if staging.exists() else []
    for f in files:
        with np.load(f, allow_pickle=False) as data:
            assert {"keypoints", "descriptors", "scores", "image_size", "__key__"} <= set(data.files), f
            assert data["descriptors"].shape == (128, data["keypoints"].shape[0]), f
    return len(files)


def _staged(out: Path) -> int:
    staging = out.with_name(out.name + ".staging")
    return len(list(staging.glob("*.npz"))) if staging.exists() else 0


def _temp_files(out: Path) -> set[Path]:
    """Temporary files that a commit (a new shard) or the final merge write before their rename."""
    shards = out.with_name(out.name + ".shards")
    return set(out.parent.glob(f".{out.name}.*.tmp")) | (set(shards.glob(".*.tmp")) if shards.exists() else set())


def _shards(out: Path) -> int:
    shards = out.with_name(out.name + ".shards")
    return len(list(shards.glob("*.h5"))) if shards.exists() else 0


def test_kill9_mid_run_then_rerun_finishes(tmp_path):
    images = tmp_path / "images"
    names = _make_images(images, 20, (320, 240))
    out = tmp_path / "feats.h5"
    cmd = _semloc_command() + [
        "-q",
        "extract",
        "--images",
        str(images),
        "--output",
        str(out),
        "--preset",
        "sift",
        "--commit-every",
        "3",
        *KILL_CONF,
    ]

    def during_commit():
        leftovers = _temp_files(out)  # of an earlier killed commit; the new run removes them
        return lambda o: _shards(o) >= 1 and bool(_temp_files(o) - leftovers)

    triggers = [
        lambda: lambda o: not _shards(o) and _staged(o) >= 2,  # before the first commit
        lambda: lambda o: _shards(o) >= 1 and _staged(o) >= 1,  # between commits
        during_commit,  # while a commit writes a new shard
        # while the final merge writes the new .h5 (the shards it reads stay until it is renamed)
        lambda: lambda o: bool(set(o.parent.glob(f".{o.name}.*.tmp"))),
    ]
    for i, make_trigger in enumerate(triggers):
        done_before = _check_store_consistent(out) + _check_staging(out)
        assert _run_and_kill(cmd, out, make_trigger()), f"run {i} finished before it could be killed"
        # the .h5 opens, its entries are complete, staged entries are complete, nothing was lost
        assert _check_store_consistent(out) + _check_staging(out) >= done_before
    assert _temp_files(out), "the last kill did not hit a commit"
    # the rerun (same settings; extract() is what the CLI runs) completes the job
    conf = extractor_preset("sift", KILL_OVERRIDES)
    extract(images, conf, out, commit_every=3)
    assert sorted(list_entries(out)) == names
    assert not out.with_name(out.name + ".staging").exists()
    assert not out.with_name(out.name + ".shards").exists()
    assert not _temp_files(out)  # the killed commit's copy was removed
    # ... with the same features as an uninterrupted run
    reference = extract(images, conf, tmp_path / "ref.h5")
    for name in names:
        got, want = read_entry(out, name), read_entry(reference, name)
        assert set(got) == set(want)
        for key in want:
            np.testing.assert_array_equal(got[key], want[key], err_msg=f"{name}/{key}")
