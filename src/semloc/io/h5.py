"""Incremental, crash-safe HDF5 stores (hloc-compatible layouts).

Layouts (see docs/formats.md):

* features file: one group per image name (slashes nest groups), datasets ``keypoints`` (N×2 float32,
  original-image pixels, pixel centres at integer coordinates), ``descriptors`` (D×N, descriptor-major
  as in hloc), ``scores`` (N), ``image_size`` (w, h).
* matches file: one group per pair ``name0.replace('/', '-')`` / ``name1.replace('/', '-')`` with
  ``matches0`` (int32, index into image 1 or -1) and ``matching_scores0`` (float32).

Crash safety and cost. The ``.h5`` file itself is only ever replaced by an atomic rename of a complete
file, so it always opens and never holds a half-written entry. An entry goes through three places:

1. :meth:`H5Store.put` writes it as one file in ``<name>.h5.staging/`` (temp file + rename);
2. :meth:`H5Store.commit` (every ``commit_every`` entries) packs the staged entries into one new shard
   ``<name>.h5.shards/NNNNNN.h5`` (temp file + rename) and deletes them;
3. :meth:`H5Store.close` merges the previous ``.h5``, every shard and the last staged entries into the
   new ``.h5`` once (one shard and nothing else: the shard is renamed).

So each entry is written at most three times whatever the store's size (the old design copied the
whole file at every commit: quadratic). A run killed with ``kill -9`` loses at most the entry in
flight; the next run sees the shards and staged entries, skips them and merges them.

Identity: a store made with ``producer=`` (a JSON-able description of the code and config that make
its entries) records it in the file, its shards and its staging folder, and refuses to be extended by
a run with another producer (:class:`StoreError`, one line); ``overwrite=True`` starts a new store
instead (the old file is replaced at close, other runs' leftovers are discarded).
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import io
import json
import logging
import os
import shutil
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Self

import h5py
import numpy as np

from semloc.errors import MissingEntryError, SemlocError
from semloc.io.atomic import _fsync_dir, atomic_path, atomic_write_text
from semloc.io.matches import matches0_to_pairs

logger = logging.getLogger(__name__)


class StoreError(SemlocError, RuntimeError):
    pass


#: file in the staging folder holding the root attributes of the run that staged its entries
STAGED_ATTRS = "attrs.json"
#: root attribute holding the producer identity of a store
PRODUCER_ATTR = "semloc_producer"


def _staging_dir(path: Path) -> Path:
    return path.with_name(path.name + ".staging")


def _shards_dir(path: Path) -> Path:
    return path.with_name(path.name + ".shards")


def read_staged_attrs(path: str | Path) -> dict[str, Any] | None:
    """Root attributes of the (interrupted) run whose entries wait in ``path``'s staging folder or
    shards. None when nothing is waiting or the run did not record them."""
    path = Path(path)
    staging = _staging_dir(path)
    attrs_file = staging / STAGED_ATTRS
    if attrs_file.exists() and any(staging.glob("*.npz")):
        try:
            return dict(json.loads(attrs_file.read_text()))
        except (OSError, json.JSONDecodeError):
            return None
    shards = sorted(_shards_dir(path).glob("*.h5"))
    if shards:
        try:
            return read_attrs(shards[0])
        except OSError:
            return None
    return None


def names_to_pair(name0: str, name1: str) -> str:
    """hloc's key for a pair of images in a matches file."""
    return "/".join((name0.replace("/", "-"), name1.replace("/", "-")))


def list_entries(path: str | Path) -> list[str]:
    """Keys of all leaf groups (groups holding at least one dataset) in an HDF5 file."""
    keys: list[str] = []
    with h5py.File(path, "r") as fh:

        def visit(name: str, obj: Any) -> None:
            if isinstance(obj, h5py.Group) and any(isinstance(v, h5py.Dataset) for v in obj.values()):
                keys.append(name)

        fh.visititems(visit)
    return keys


def _encode_attr(value: Any) -> Any:
    if isinstance(value, (dict, list, tuple)):
        return json.dumps(value, sort_keys=True, default=str)
    return value


def _canonical(value: Any) -> Any:
    """A JSON round trip, so a producer compares equal however it was built."""
    return json.loads(json.dumps(value, sort_keys=True, default=str))


def _write_npz(dest: Path, payload: dict[str, np.ndarray]) -> int:
    """One staged entry as a deflated ``.npz`` (level 1: cheap, about the size of the final gzip)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for name, arr in payload.items():
            with zf.open(name + ".npy", "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(arr), allow_pickle=False)
    data = buf.getvalue()
    with atomic_path(dest) as tmp:
        tmp.write_bytes(data)
    return len(data)


def _no_space(err: OSError, path: Path) -> StoreError | None:
    if err.errno in (errno.ENOSPC, errno.EDQUOT) or "No space left" in str(err) or "file too large" in str(err).lower():
        return StoreError(f"no space left on device while writing {path}")
    return None


#: room kept free beyond a write's estimated size (HDF5 metadata, the filesystem's own blocks)
SPACE_MARGIN = 1 << 20


def _ensure_space(folder: Path, inputs: list[Path], path: Path) -> None:
    """Refuse (one-line :class:`StoreError`) to write an HDF5 file into ``folder`` when it visibly
    cannot hold it: about the size of ``inputs`` (staged entries, shards, the previous file).

    HDF5 that runs out of space in the middle of a write fails in its C library and h5py can crash
    the process when it cleans up (segfault after thousands of error lines, docs/reliability.md case
    2); plain Python writes (staged entries) fail cleanly. So the HDF5 writes are only started when
    the space is there; a disk that fills from elsewhere during the write is still caught as an
    OSError at the write points."""
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return
    needed = int(1.1 * sum(p.stat().st_size for p in inputs if p.exists())) + SPACE_MARGIN
    if needed > free:
        raise StoreError(
            f"no space left on device while writing {path} (needs about {needed >> 20} MiB, {free >> 20} MiB free)"
        )


class H5Store:
    """A store of named entries, each a dict of numpy arrays plus scalar attributes.

    Use as a context manager; entries already present (in the file, its shards or staged) are
    reported by ``key in store`` so callers can skip finished work. ``bytes_written`` counts every
    byte this store wrote (staged entries, shards, the final file).
    """

    def __init__(
        self,
        path: str | Path,
        overwrite: bool = False,
        attrs: dict[str, Any] | None = None,
        commit_every: int = 500,
        producer: dict[str, Any] | None = None,
    ):
        self.path = Path(path)
        self.staging = _staging_dir(self.path)
        self.shards = _shards_dir(self.path)
        self.overwrite = overwrite
        self.attrs = dict(attrs or {})
        self.producer = _canonical(producer) if producer is not None else None
        if self.producer is not None:
            self.attrs[PRODUCER_ATTR] = self.producer
        self.commit_every = max(1, int(commit_every))
        self.bytes_written = 0
        self._lock_fh: Any = None
        self._existing: set[str] = set()
        self._sharded: dict[str, Path] = {}
        self._staged: dict[str, Path] = {}
        self._written: set[str] = set()
        self._since_commit = 0
        self._drop_existing = False

    # -- lifecycle ---------------------------------------------------------------------------
    def open(self) -> H5Store:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        lock_path = self.path.with_name(self.path.name + ".lock")
        self._lock_fh = open(lock_path, "w")  # noqa: SIM115 -- held until close()
        try:
            fcntl.flock(self._lock_fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as err:
            self._lock_fh.close()
            self._lock_fh = None
            raise StoreError(f"{self.path} is being written by another process") from err
        try:
            self._load_state()
        except BaseException:
            self._release()
            raise
        return self

    def _load_state(self) -> None:
        if self.path.exists():
            try:
                self._existing = set(list_entries(self.path))
                stored = read_attrs(self.path).get(PRODUCER_ATTR)
            except OSError as err:
                raise StoreError(
                    f"{self.path} exists but is not a readable HDF5 file ({err}); move it away or choose another output"
                ) from err
            if self.overwrite:
                self._existing, self._drop_existing = set(), True
            elif self.producer is not None and stored is not None and stored != self.producer:
                raise StoreError(self._mismatch(self.path, stored))
        # leftovers of killed writes: never read (we hold the lock, so nothing is writing them)
        for pattern_dir in (self.staging, self.shards, self.path.parent):
            if pattern_dir.exists():
                for f in pattern_dir.glob(".*.tmp"):
                    if pattern_dir != self.path.parent or f.name.startswith(f".{self.path.name}."):
                        f.unlink()
        waiting = read_staged_attrs(self.path)
        waiting_producer = (waiting or {}).get(PRODUCER_ATTR)
        other = self.producer is not None and waiting_producer is not None and waiting_producer != self.producer
        if other and not self.overwrite:
            raise StoreError(
                f"{self.path}: an interrupted run with another config left entries in "
                f"{self.shards.name}/ or {self.staging.name}/; rerun it with the same config, or overwrite"
            )
        if self.overwrite:
            self._discard_waiting()
        for shard in sorted(self.shards.glob("*.h5")) if self.shards.exists() else []:
            try:
                keys = list_entries(shard)
            except OSError:
                logger.warning("dropping unreadable shard %s", shard)
                shard.unlink()
                continue
            for key in keys:
                self._sharded[key] = shard
        self.staging.mkdir(exist_ok=True)
        for f in sorted(self.staging.glob("*.npz")):
            try:
                with np.load(f, allow_pickle=False) as data:
                    key = str(data["__key__"])
            except Exception:  # a staged file is complete or absent (rename); anything else: drop it
                logger.warning("dropping unreadable staged entry %s", f)
                f.unlink()
                continue
            self._staged[key] = f
        if self._staged or self._sharded:
            logger.info(
                "%s: %d entries from an interrupted run", self.path.name, len(set(self._staged) | set(self._sharded))
            )
        else:
            (self.staging / STAGED_ATTRS).unlink(missing_ok=True)

    def _mismatch(self, where: Path, stored: Any) -> str:
        return (
            f"{where} holds entries made with another config ({_describe(stored)}; this run: "
            f"{_describe(self.producer)}); use another output or overwrite"
        )

    def _discard_waiting(self) -> None:
        if self.shards.exists():
            shutil.rmtree(self.shards)
        if self.staging.exists():
            for f in self.staging.iterdir():
                f.unlink()

    def close(self) -> None:
        try:
            if self._lock_fh is not None:
                self.finalize()
        finally:
            self._release()

    def _release(self) -> None:
        if self._lock_fh is None:
            return
        for folder in (self.staging, self.shards):
            if folder.exists() and not any(folder.iterdir()):
                folder.rmdir()
        self.path.with_name(self.path.name + ".lock").unlink(missing_ok=True)
        fcntl.flock(self._lock_fh, fcntl.LOCK_UN)
        self._lock_fh.close()
        self._lock_fh = None

    def __enter__(self) -> H5Store:
        return self.open()

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- queries -----------------------------------------------------------------------------
    def __contains__(self, key: str) -> bool:
        if self.overwrite:
            return key in self._written
        return key in self._existing or key in self._sharded or key in self._staged

    def keys(self) -> set[str]:
        return self._existing | set(self._sharded) | set(self._staged)

    def discard_staged(self) -> None:
        """Delete the entries of an interrupted run (staged and sharded), e.g. made with other settings."""
        for f in self._staged.values():
            f.unlink(missing_ok=True)
        (self.staging / STAGED_ATTRS).unlink(missing_ok=True)
        for shard in set(self._sharded.values()):
            shard.unlink(missing_ok=True)
        self._written -= set(self._staged) | set(self._sharded)
        self._staged.clear()
        self._sharded.clear()
        self._since_commit = 0

    # -- writes ------------------------------------------------------------------------------
    def put(self, key: str, arrays: dict[str, np.ndarray], attrs: dict[str, Any] | None = None) -> None:
        if self._lock_fh is None:
            raise StoreError("store is not open")
        digest = hashlib.sha1(key.encode()).hexdigest()
        dest = self.staging / f"{digest}.npz"
        payload = {k: np.asarray(v) for k, v in arrays.items()}
        payload["__key__"] = np.array(key)
        payload["__attrs__"] = np.array(json.dumps(attrs or {}, default=str))
        try:
            if not self._staged:  # first entry of a new batch: record the settings it is made with
                self.bytes_written += len(
                    atomic_write_text(self.staging / STAGED_ATTRS, json.dumps(self.attrs, default=str)).read_bytes()
                )
            self.bytes_written += _write_npz(dest, payload)
        except OSError as err:
            raise (_no_space(err, dest) or err) from err
        self._staged[key] = dest
        self._written.add(key)
        self._since_commit += 1
        if self._since_commit >= self.commit_every:
            self.commit()

    def commit(self) -> None:
        """Pack the staged entries into a new shard (written once, atomically)."""
        if not self._staged:
            return
        self.shards.mkdir(exist_ok=True)
        number = 1 + max((int(p.stem) for p in self.shards.glob("*.h5") if p.stem.isdigit()), default=0)
        shard = self.shards / f"{number:06d}.h5"
        _ensure_space(self.shards, list(self._staged.values()), shard)
        try:
            with atomic_path(shard, suffix=".h5.tmp") as tmp:
                with h5py.File(tmp, "w") as fh:
                    self._write_attrs(fh)
                    for key in sorted(self._staged):
                        _put_npz(fh, key, self._staged[key])
                self.bytes_written += tmp.stat().st_size
        except OSError as err:
            raise (_no_space(err, shard) or err) from err
        for key, f in self._staged.items():
            self._sharded[key] = shard
            f.unlink(missing_ok=True)
        (self.staging / STAGED_ATTRS).unlink(missing_ok=True)
        _fsync_dir(self.staging)
        self._staged.clear()
        self._since_commit = 0

    def finalize(self) -> None:
        """Merge the previous file, every shard and the staged entries into the ``.h5`` (once)."""
        if not self._staged and not self._sharded and not self._drop_existing:
            if not self.path.exists() or self._attrs_changed():
                self._merge()  # an empty store is still a file (e.g. no pairs to match)
            return
        shards = sorted(set(self._sharded.values()))
        only_shard = not self._staged and len(shards) == 1 and (self._drop_existing or not self.path.exists())
        if only_shard and not self._attrs_changed_in(shards[0]):
            os.replace(shards[0], self.path)
            _fsync_dir(self.path.parent)
        else:
            self._merge()
        self._existing |= set(self._sharded) | set(self._staged)
        for shard in shards:
            shard.unlink(missing_ok=True)
        for f in self._staged.values():
            f.unlink(missing_ok=True)
        (self.staging / STAGED_ATTRS).unlink(missing_ok=True)
        if self.shards.exists():  # every entry of every shard is in the .h5 now
            shutil.rmtree(self.shards)
        self._sharded.clear()
        self._staged.clear()
        self._drop_existing = False
        self._since_commit = 0

    def _merge(self) -> None:
        newer = set(self._sharded) | set(self._staged)
        inputs = [*set(self._sharded.values()), *self._staged.values()]
        if self.path.exists() and not self._drop_existing:
            inputs.append(self.path)
        _ensure_space(self.path.parent, inputs, self.path)
        try:
            with atomic_path(self.path, suffix=".h5.tmp") as tmp:
                with h5py.File(tmp, "w") as out:
                    self._write_attrs(out)
                    if self.path.exists() and not self._drop_existing:
                        with h5py.File(self.path, "r") as old:
                            for key in sorted(self._existing - newer):
                                _copy_group(old, out, key)
                    by_shard: dict[Path, list[str]] = {}
                    for key, shard in self._sharded.items():
                        if key not in self._staged:
                            by_shard.setdefault(shard, []).append(key)
                    for shard, keys in sorted(by_shard.items()):
                        with h5py.File(shard, "r") as src:
                            for key in sorted(keys):
                                _copy_group(src, out, key)
                    for key in sorted(self._staged):
                        _put_npz(out, key, self._staged[key])
                self.bytes_written += tmp.stat().st_size
        except OSError as err:
            raise (_no_space(err, self.path) or err) from err

    def _write_attrs(self, fh: h5py.File) -> None:
        for key, value in self.attrs.items():
            fh.attrs[key] = _encode_attr(value)

    def _attrs_changed(self) -> bool:
        return self._attrs_changed_in(self.path)

    def _attrs_changed_in(self, path: Path) -> bool:
        if not self.attrs:
            return False
        with h5py.File(path, "r") as fh:
            for key, value in self.attrs.items():
                if key not in fh.attrs or fh.attrs[key] != _encode_attr(value):
                    return True
        return False


def _describe(producer: Any) -> str:
    if isinstance(producer, dict):
        short = {k: producer[k] for k in ("stage", "model", "extractor", "matcher", "name") if k in producer}
        digest = hashlib.sha1(json.dumps(producer, sort_keys=True, default=str).encode()).hexdigest()[:8]
        return ", ".join(f"{k} {v}" for k, v in short.items()) + (" " if short else "") + f"#{digest}"
    return str(producer)


def _put_npz(fh: h5py.File, key: str, staged: Path) -> None:
    with np.load(staged, allow_pickle=False) as data:
        if key in fh:
            del fh[key]
        grp = fh.require_group(key)
        for name in data.files:
            if name.startswith("__"):
                continue
            arr = data[name]
            if arr.ndim >= 1 and arr.size > 64:
                grp.create_dataset(name, data=arr, compression="gzip", compression_opts=3)
            else:
                grp.create_dataset(name, data=arr)
        for akey, aval in json.loads(str(data["__attrs__"])).items():
            grp.attrs[akey] = _encode_attr(aval)


def _copy_group(src: h5py.File, dst: h5py.File, key: str) -> None:
    """Copy one entry (raw chunks, no recompression); parents of nested names are created."""
    parent = key.rsplit("/", 1)[0] if "/" in key else ""
    if parent:
        dst.require_group(parent)
    if key in dst:
        del dst[key]
    src.copy(src[key], dst[parent] if parent else dst, name=key.rsplit("/", 1)[-1])


def read_entry(path: str | Path, key: str) -> dict[str, np.ndarray]:
    with h5py.File(path, "r") as fh:
        if key not in fh:
            raise MissingEntryError(f"{key!r} not found in {path}")
        grp = fh[key]
        return {name: grp[name][()] for name in grp.keys() if isinstance(grp[name], h5py.Dataset)}


def read_attrs(path: str | Path) -> dict[str, Any]:
    """Root attributes of a store, JSON values decoded."""
    out: dict[str, Any] = {}
    with h5py.File(path, "r") as fh:
        for key, value in fh.attrs.items():
            if isinstance(value, bytes):
                value = value.decode()
            if isinstance(value, str):
                try:
                    value = json.loads(value)
                except json.JSONDecodeError:
                    pass
            out[key] = value
    return out


class EntryReader:
    """Many reads from one entry store (one group per image or pair, its arrays inside: the layout
    of features, matches, masks and global-descriptor files) through one open handle, the reading
    side of :class:`H5Store`. ``what`` names the file in errors (e.g. ``"features file"``), ``hint``
    is appended to the message of a missing file (e.g. the command that makes it)::

        with EntryReader(path, "masks file") as masks:
            human = masks.array("img.png", "human")
    """

    def __init__(self, path: str | Path, what: str = "store", hint: str = ""):
        self.path, self.what = Path(path), what
        if not self.path.is_file():
            raise FileNotFoundError(f"{what} not found: {self.path}{hint}")
        self._fh: h5py.File | None = None

    def _file(self) -> h5py.File:
        if self._fh is None:
            self._fh = h5py.File(self.path, "r")
        return self._fh

    def __enter__(self) -> Self:
        self._file()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def __contains__(self, key: str) -> bool:
        fh = self._file()
        return key in fh and isinstance(fh[key], h5py.Group)

    def _group(self, key: str) -> h5py.Group:
        if key not in self:
            raise MissingEntryError(f"{key!r} not found in {self.what} {self.path}")
        return self._file()[key]

    def array_names(self, key: str) -> list[str]:
        """The arrays of entry ``key``, sorted."""
        return sorted(k for k, v in self._group(key).items() if isinstance(v, h5py.Dataset))

    def has(self, key: str, array: str) -> bool:
        """Whether entry ``key`` exists and holds ``array``."""
        return key in self and isinstance(self._file()[key].get(array), h5py.Dataset)

    def _dataset(self, key: str, array: str) -> h5py.Dataset:
        data = self._group(key).get(array)
        if not isinstance(data, h5py.Dataset):
            raise MissingEntryError(f"{key!r} has no {array!r} in {self.what} {self.path}")
        return data

    def array(self, key: str, array: str) -> np.ndarray:
        return self._dataset(key, array)[()]

    def shape(self, key: str, array: str) -> tuple[int, ...]:
        """The shape of an array, without reading it."""
        return tuple(self._dataset(key, array).shape)

    def arrays(self, key: str) -> dict[str, np.ndarray]:
        """Every array of entry ``key``."""
        grp = self._group(key)
        return {name: v[()] for name, v in grp.items() if isinstance(v, h5py.Dataset)}

    def attrs(self, key: str) -> dict[str, Any]:
        """The attributes of entry ``key`` (as stored)."""
        return dict(self._group(key).attrs)


def iter_entries(path: str | Path) -> Iterator[tuple[str, dict[str, np.ndarray]]]:
    for key in list_entries(path):
        yield key, read_entry(path, key)


def remove_store(path: str | Path) -> None:
    """Delete a store, its staging folder and lock."""
    path = Path(path)
    path.unlink(missing_ok=True)
    staging = path.with_name(path.name + ".staging")
    if staging.exists():
        shutil.rmtree(staging)
    path.with_name(path.name + ".lock").unlink(missing_ok=True)
    os.sync()


def matches_file_reader(path: str | Path) -> Callable[[str, str], np.ndarray]:
    """A match function ``(name0, name1) -> (M, 2)`` reading a matches file; a pair that is not in
    it has no matches."""

    def read(name0: str, name1: str) -> np.ndarray:
        try:
            return read_matches(path, name0, name1)[0]
        except MissingEntryError:
            return np.zeros((0, 2), np.int64)

    return read


def read_matches(path: str | Path, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
    """(matches (M×2 int: idx0, idx1), scores (M,)) for a pair, whichever order it was stored in."""
    key = names_to_pair(name0, name1)
    rev = names_to_pair(name1, name0)
    with h5py.File(path, "r") as fh:
        if key in fh:
            grp, reverse = fh[key], False
        elif rev in fh:
            grp, reverse = fh[rev], True
        else:
            raise MissingEntryError(f"pair ({name0}, {name1}) not found in {path}")
        m0 = grp["matches0"][()].astype(np.int64)
        s0 = grp["matching_scores0"][()].astype(np.float32)
    matches = matches0_to_pairs(m0)
    scores = s0[matches[:, 0]]
    if reverse:
        matches = matches[:, ::-1]
    return matches, scores


# -- integrity check (docs/reliability.md, case 6) ------------------------------------------------


def check_store(path: str | Path) -> None:
    """Raise :class:`StoreError` naming ``path`` unless it is a complete, readable HDF5 store.

    Opens the file, walks every group and reads every dataset in full (so a truncated file, a
    damaged superblock or a compressed chunk that no longer decompresses are all found). Cost: one
    read of the file. Random bytes inside an uncompressed dataset carry no checksum in HDF5 and are
    not found here; the stage runner compares the file's recorded digest for that.
    """
    path = Path(path)
    if not path.is_file():
        raise StoreError(f"{path}: store file is missing")
    try:
        with h5py.File(path, "r") as fh:

            def visit(name: str, obj: Any) -> None:
                if isinstance(obj, h5py.Dataset):
                    obj[()]
                for value in obj.attrs.values():
                    del value

            fh.visititems(visit)
            for value in fh.attrs.values():
                del value
    except StoreError:
        raise
    except Exception as err:  # h5py reports damage as OSError, KeyError, RuntimeError or ValueError
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise StoreError(f"{path} is corrupt ({type(err).__name__}: {reason})") from err
