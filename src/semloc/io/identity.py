"""What a stage function's output folder was made from, so a rerun into the same folder resumes only
work made from the same inputs.

A long stage function (``localize``, ``triangulate``, ``reconstruct``) writes ``inputs.json`` into
its output folder before it starts: its config, seed and a stamp (path, size, modification time) of
every input file. A later call with the same identity resumes or reuses the finished result; a call
with another identity (another config, an edited or recomputed input, or a folder of semloc 0.1.0
that recorded none) discards what the folder holds, with a warning naming it, and starts over. The
pipeline's stage table keys folders by content already; this protects direct API calls and
interrupted stage runs alike.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from semloc.io.atomic import atomic_write_text

logger = logging.getLogger(__name__)

IDENTITY_FILE = "inputs.json"


def file_sha256(path: str | Path) -> str:
    """The SHA-256 of a file's bytes (hex): a content identity for files small enough to read at once."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def file_stamp(path: str | Path | None) -> Any:
    """``[size, mtime_ns]`` of a file (a cheap content identity); a folder's files by name; None for no
    path or a missing one."""
    if not path:
        return None
    p = Path(path)
    if p.is_dir():
        return {c.name: file_stamp(c) for c in sorted(p.iterdir()) if c.is_file() and not c.name.startswith(".")}
    try:
        st = p.stat()
    except OSError:
        return None
    return [st.st_size, st.st_mtime_ns]


def make_identity(config: Mapping[str, Any], inputs: Mapping[str, str | Path | None]) -> dict[str, Any]:
    """The identity of a call: its config (JSON-able) and a stamp of each named input file."""
    return {
        "config": json.loads(json.dumps(config, sort_keys=True, default=str)),
        "inputs": {k: {"path": None if v is None else str(v), "stamp": file_stamp(v)} for k, v in inputs.items()},
    }


def claim_folder(folder: str | Path, identity: Mapping[str, Any], results: Iterable[str], what: str) -> bool:
    """Make ``folder`` hold results of ``identity``. True when it already did (resume / reuse);
    False when it held nothing or results of other inputs, which are then removed (``results``: the
    names of the files and folders the function writes) and the new identity recorded."""
    folder = Path(folder)
    path = folder / IDENTITY_FILE
    stored = None
    if path.exists():
        try:
            stored = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            stored = None
    if stored == json.loads(json.dumps(identity)):
        return True
    present = [name for name in results if (folder / name).exists()]
    if present:
        why = "no inputs recorded" if stored is None else "made from other inputs"
        logger.warning("%s: %s holds results %s (%s); recomputing", what, folder, ", ".join(present), why)
        for name in present:
            target = folder / name
            shutil.rmtree(target) if target.is_dir() else target.unlink()
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(identity, indent=1, sort_keys=True) + "\n")
    return False
