"""Incremental, crash-safe HDF5 stores (hloc-compatible layouts).

Layouts (see docs/formats.md):

* features file: one group per image name (slashes nest groups), datasets ``keypoints`` (N×2 float32,
  original-image pixels, pixel centres at integer coordinates), ``descriptors`` (D×N, descriptor-major
  as in hloc), ``scores`` (N), ``image_size`` (w, h).
* matches file: one group per pair ``name0.replace('/', '-')`` / ``name1.replace('/', '-')`` with
  ``matches0`` (int32, index into image 1 or -1) and ``matching_scores0`` (float32).

Crash safety: the ``.h5`` file itself is only ever replaced by an atomic rename of a complete copy,
so it always opens and never holds a half-written entry. New entries are first written one file
each into ``<name>.h5.staging/`` (temp file + rename), and merged into the ``.h5`` by
:meth:`H5Store.commit` (every ``commit_every`` entries and when the store closes). A run killed with
``kill -9`` loses at most the entry in flight; the next run sees the staged entries, skips them and
merges them. The root attributes of the run that staged entries are kept beside them
(``attrs.json``, see :func:`read_staged_attrs`) so a rerun can tell whether they were made with
the same settings.
"""

from __future__ import annotations

import fcntl
import hashlib
import io
import json
import logging
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from semloc.errors import MissingEntryError, SemlocError
from semloc.io.atomic import _fsync_dir, atomic_path, atomic_write_text

logger = logging.getLogger(__name__)


class StoreError(SemlocError, RuntimeError):
    pass


#: file in the staging folder holding the root attributes of the run that staged its entries
STAGED_ATTRS = "attrs.json"


def read_staged_attrs(path: str | Path) -> dict[str, Any] | None:
    """Root attributes of the (interrupted) run whose entries wait in ``path``'s staging folder.

    None when nothing is staged or the run did not record them.
    """
    staging = Path(path).with_name(Path(path).name + ".staging")
    attrs_file = staging / STAGED_ATTRS
    if not attrs_file.exists() or not any(staging.glob("*.npz")):
        return None
    try:
        return json.loads(attrs_file.read_text())
    except (OSError, json.JSONDecodeError):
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
        return json.dumps(value)
    return value


class H5Store:
    """A store of named entries, each a dict of numpy arrays plus scalar attributes.

    Use as a context manager; entries already present (in the file or staged) are reported by
    ``key in store`` so callers can skip finished work.
    """

    def __init__(
        self,
        path: str | Path,
        overwrite: bool = False,
        attrs: dict[str, Any] | None = None,
        commit_every: int = 500,
    ):
        self.path = Path(path)
        self.staging = self.path.with_name(self.path.name + ".staging")
        self.overwrite = overwrite
        self.attrs = dict(attrs or {})
        self.commit_every = commit_every
        self._lock_fh = None
        self._existing: set[str] = set()
        self._staged: dict[str, Path] = {}
        self._written: set[str] = set()
        self._since_commit = 0

    # -- lifecycle ---------------------------------------------------------------------------
    def open(self) -> H5Store:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        lock_path = self.path.with_name(self.path.name + ".lock")
        self._lock_fh = open(lock_path, "w")
        try:
            fcntl.flock(self._lock_fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as err:
            self._lock_fh.close()
            self._lock_fh = None
            raise StoreError(f"{self.path} is being written by another process") from err
        if self.path.exists():
            try:
                self._existing = set(list_entries(self.path))
            except OSError as err:
                raise StoreError(
                    f"{self.path} exists but is not a readable HDF5 file ({err}); move it away or choose another output"
                ) from err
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
        for f in self.staging.glob(".*.tmp"):
            f.unlink()  # leftovers of a write that was killed
        for f in self.path.parent.glob(f".{self.path.name}.*.tmp"):
            f.unlink()  # a commit that was killed (we hold the lock: no commit is running)
        if self._staged:
            logger.info("%s: %d staged entries from an interrupted run", self.path.name, len(self._staged))
        else:
            (self.staging / STAGED_ATTRS).unlink(missing_ok=True)
        return self

    def close(self) -> None:
        try:
            if self._lock_fh is not None:
                self.commit()
        finally:
            if self._lock_fh is not None:
                if not self._staged and self.staging.exists() and not any(self.staging.iterdir()):
                    self.staging.rmdir()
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
        return key in self._existing or key in self._staged

    def keys(self) -> set[str]:
        return self._existing | set(self._staged)

    def discard_staged(self) -> None:
        """Delete the staged (not yet committed) entries, e.g. ones made with other settings."""
        for f in self._staged.values():
            f.unlink(missing_ok=True)
        (self.staging / STAGED_ATTRS).unlink(missing_ok=True)
        self._written -= set(self._staged)
        self._staged.clear()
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
        if not self._staged:  # first entry of a new batch: record the settings it is made with
            atomic_write_text(self.staging / STAGED_ATTRS, json.dumps(self.attrs, default=str))
        buf = io.BytesIO()
        np.savez(buf, **payload)
        with atomic_path(dest) as tmp:
            tmp.write_bytes(buf.getvalue())
        self._staged[key] = dest
        self._written.add(key)
        self._since_commit += 1
        if self._since_commit >= self.commit_every:
            self.commit()

    def commit(self) -> None:
        """Merge staged entries into the HDF5 file (copy + append + atomic rename)."""
        if not self._staged and self.path.exists() and not self._attrs_changed():
            return
        with atomic_path(self.path, suffix=".h5.tmp") as tmp:
            if self.path.exists():
                shutil.copyfile(self.path, tmp)
                mode = "a"
            else:
                mode = "w"
            with h5py.File(tmp, mode) as fh:
                for key, value in self.attrs.items():
                    fh.attrs[key] = _encode_attr(value)
                for key in sorted(self._staged):
                    with np.load(self._staged[key], allow_pickle=False) as data:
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
        for f in self._staged.values():
            f.unlink(missing_ok=True)
        (self.staging / STAGED_ATTRS).unlink(missing_ok=True)
        _fsync_dir(self.staging)
        self._existing |= set(self._staged)
        self._staged.clear()
        self._since_commit = 0

    def _attrs_changed(self) -> bool:
        if not self.attrs:
            return False
        with h5py.File(self.path, "r") as fh:
            for key, value in self.attrs.items():
                if key not in fh.attrs or fh.attrs[key] != _encode_attr(value):
                    return True
        return False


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
    idx0 = np.flatnonzero(m0 >= 0)
    matches = np.stack([idx0, m0[idx0]], -1)
    scores = s0[idx0]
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
