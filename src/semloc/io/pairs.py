"""Pairs files: one pair of image names per line (hloc/COLMAP style); the one place that reads and
writes them.

The rule (docs/reliability.md, case 7):

* A line holds exactly two names. When a line contains a tab, the tab separates them and each name
  is taken as is (it may contain spaces and non-ASCII letters: ``with space ü.png``). Otherwise the
  line is split at whitespace (the hloc/COLMAP format) and must give exactly two fields.
* :func:`write_pairs` writes ``name0 name1`` when neither name contains whitespace (files stay
  hloc-compatible) and ``name0<TAB>name1`` otherwise, so what it writes always reads back the same.
* A line that gives one field, or more than two without a tab, is an error naming ``file:line``:
  a name with spaces is never silently split. Names that leave their folder (``..``, absolute) or
  cannot be kept in a line (tabs, line breaks, outer whitespace) are refused (:mod:`semloc.io.names`).
* Blank lines and lines starting with ``#`` are skipped.
"""

from __future__ import annotations

from pathlib import Path

from semloc.errors import SemlocError
from semloc.io.atomic import atomic_write_bytes
from semloc.io.names import check_name


class PairsFileError(SemlocError, ValueError):
    """A pairs file line is malformed; the message names the file and line."""


def parse_pairs_line(line: str, where: str) -> tuple[str, str]:
    """The two names of one (non-blank, non-comment) line; ``where`` is ``file:line`` for errors."""
    line = line.rstrip("\r\n")
    if "\t" in line:
        parts = line.split("\t")
        if len(parts) != 2 or not parts[0].strip() or not parts[1].strip():
            raise PairsFileError(f"{where}: expected 'name0<TAB>name1', got {len(parts)} tab-separated fields")
        parts = [p.strip(" ") for p in parts]
    else:
        parts = line.split()
        if len(parts) != 2:
            hint = " (names with spaces must be separated by a tab)" if len(parts) > 2 else ""
            raise PairsFileError(f"{where}: expected 'name0 name1', got {len(parts)} field(s): {line.strip()!r}{hint}")
    return check_name(parts[0], where), check_name(parts[1], where)


def read_pairs(path: str | Path) -> list[tuple[str, str]]:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"pairs file not found: {path}")
    pairs = []
    for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        pairs.append(parse_pairs_line(line, f"{path}:{lineno}"))
    return pairs


def format_pairs_line(name0: str, name1: str, where: str = "") -> str:
    check_name(name0, where)
    check_name(name1, where)
    sep = "\t" if any(c.isspace() for c in name0 + name1) else " "
    return f"{name0}{sep}{name1}"


def write_pairs(path: str | Path, pairs: list[tuple[str, str]]) -> Path:
    text = "".join(format_pairs_line(a, b, str(path)) + "\n" for a, b in pairs)
    return atomic_write_bytes(path, text.encode("utf-8"))  # names are UTF-8 whatever the locale
