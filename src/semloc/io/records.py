"""Results as dataclasses that read like the JSON files they are saved as.

A :class:`JsonRecord` is a dataclass whose fields are the keys of its JSON file. It also answers
``record["key"]`` (read-only :class:`~collections.abc.Mapping`), so code and files written as nested
dicts by semloc 0.1.0 read the same; ``to_dict`` / ``from_dict`` / ``load`` / ``save`` round-trip it.
A field declared with ``omit_none()`` is left out of the file (and of the mapping) while it is None.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, TypeVar

from semloc.io.atomic import atomic_write_text

R = TypeVar("R", bound="JsonRecord")

_OMIT = "semloc_omit_none"


def omit_none(default: Any = None) -> Any:
    """A field that is absent from the JSON (and the mapping) while it is None."""
    return dataclasses.field(default=default, metadata={_OMIT: True})


def _json_default(value: Any) -> Any:
    if hasattr(value, "tolist"):  # numpy scalars and arrays
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


class JsonRecord(Mapping[str, Any]):
    """Base of result dataclasses (subclasses are ``@dataclass``)."""

    def _keys(self) -> list[str]:
        return [
            f.name
            for f in dataclasses.fields(self)  # type: ignore[arg-type]
            if not (f.metadata.get(_OMIT) and getattr(self, f.name) is None)
        ]

    def __getitem__(self, key: str) -> Any:
        if key not in self._keys():
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self) -> Iterator[str]:
        return iter(self._keys())

    def __len__(self) -> int:
        return len(self._keys())

    def to_dict(self) -> dict[str, Any]:
        """A plain dict of the fields (their values as stored: dicts, lists, numbers)."""
        return {k: getattr(self, k) for k in self._keys()}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, default=_json_default) + "\n"

    @classmethod
    def from_dict(cls: type[R], data: Mapping[str, Any], source: str = "") -> R:
        """The record of a dict read from JSON; keys it does not know are ignored (newer files),
        a missing required key is a one-line error naming ``source``."""
        names = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        missing = [
            n
            for n, f in names.items()
            if n not in data and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        ]
        if missing:
            where = f"{source}: " if source else ""
            raise ValueError(f"{where}not a {cls.__name__} record: missing {', '.join(missing)}")
        return cls(**{k: v for k, v in data.items() if k in names})

    @classmethod
    def load(cls: type[R], path: str | Path) -> R:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not valid JSON (line {err.lineno}): {err.msg}") from None
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a JSON object")
        return cls.from_dict(data, source=str(path))

    def save(self, path: str | Path) -> Path:
        """Write the record atomically (a crash leaves the old file or the new one)."""
        return atomic_write_text(Path(path), self.to_json())
