"""A small name → class registry, so a new extractor, matcher or segmenter is one file.

    @EXTRACTORS.register("sift")
    class SIFT(Extractor): ...

    EXTRACTORS.get("sift")      # -> SIFT
    EXTRACTORS.names()          # -> ["aliked", "disk", ...]

Registration happens when the defining module is imported; each registry knows which modules to
import (``modules=``) so that ``get`` and ``names`` work without the caller importing them first.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Generic, TypeVar

from semloc.errors import SemlocError

T = TypeVar("T")


class RegistryError(SemlocError, KeyError):
    def __str__(self) -> str:  # KeyError quotes its message; show it plainly
        return str(self.args[0]) if self.args else ""


class Registry(Generic[T]):
    def __init__(self, kind: str, modules: list[str] | None = None, hints: dict[str, str] | None = None):
        self.kind = kind
        self._modules = list(modules or [])
        #: name -> module that defines it, so ``get`` imports only what it needs (e.g. no torch for SIFT)
        self._hints = dict(hints or {})
        self._items: dict[str, T] = {}
        self._loaded = False

    def _load(self) -> None:
        if self._loaded:
            return
        self._loaded = True
        for mod in self._modules:
            importlib.import_module(mod)

    def register(self, name: str) -> Callable[[T], T]:
        def deco(obj: T) -> T:
            if name in self._items and self._items[name] is not obj:
                raise RegistryError(f"{self.kind} '{name}' is registered twice")
            self._items[name] = obj
            return obj

        return deco

    def get(self, name: str) -> T:
        if name not in self._items and name in self._hints:
            importlib.import_module(self._hints[name])
        if name in self._items:
            return self._items[name]
        self._load()
        if name not in self._items:
            raise RegistryError(f"unknown {self.kind} '{name}'; available: {', '.join(sorted(self._items))}")
        return self._items[name]

    def known(self, name: str) -> bool:
        """Whether ``name`` is registered or will be by its module (no import when the name is hinted)."""
        if name in self._items or name in self._hints:
            return True
        self._load()
        return name in self._items

    def names(self) -> list[str]:
        self._load()
        return sorted(self._items)

    def __contains__(self, name: str) -> bool:
        self._load()
        return name in self._items
