"""Image names: paths relative to their folder that must stay inside it.

Every name semloc reads (``--names`` lists, dataset lists, pairs files) is a posix path relative to
an image folder. :func:`check_name` refuses names that could leave that folder — absolute names
(``/etc/hostname``), ``..`` components, backslashes, NUL bytes — and :func:`join_inside` builds the
path under the folder. The check is on the name itself, so a folder that is (or holds) a symlink to
another disk keeps working.

Names may contain spaces and non-ASCII letters; leading or trailing whitespace and line breaks are
refused because the line-based list files could not keep them (see :mod:`semloc.io.pairs`).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path, PurePosixPath

from semloc.errors import SemlocError


class UnsafeNameError(SemlocError, ValueError):
    """A name would leave its folder or cannot be stored; the message names where it came from."""


def name_problem(name: str) -> str | None:
    """Why ``name`` is not a safe relative image name, or None when it is."""
    if not name:
        return "empty name"
    if "\0" in name or "\n" in name or "\r" in name or "\t" in name:
        return "contains a control character"
    if name != name.strip():
        return "starts or ends with whitespace"
    if "\\" in name:
        return "contains a backslash (names use '/')"
    path = PurePosixPath(name)
    if path.is_absolute() or name.startswith("~"):
        return "is absolute (names are relative to their folder)"
    if any(part == ".." for part in path.parts):
        return "contains '..' (names must stay inside their folder)"
    return None


def check_name(name: str, where: str = "") -> str:
    """``name`` unchanged if safe, else :class:`UnsafeNameError` naming ``where`` (file:line, dataset)."""
    problem = name_problem(name)
    if problem is not None:
        prefix = f"{where}: " if where else ""
        raise UnsafeNameError(f"{prefix}image name {name!r} {problem}")
    return name


def check_names(names: Iterable[str], where: str = "") -> list[str]:
    return [check_name(n, where) for n in names]


def join_inside(root: str | Path, name: str, where: str = "") -> Path:
    """``root / name`` after :func:`check_name`."""
    return Path(root) / check_name(name, where)


def read_name_list(path: str | Path) -> list[str]:
    """A text file with one image name per line (blank lines and ``#`` comments skipped); every
    name is checked, errors name ``file:line``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"name list not found: {path}")
    names = []
    for lineno, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not raw.strip() or raw.lstrip().startswith("#"):
            continue
        names.append(check_name(raw, f"{path}:{lineno}"))
    return names
