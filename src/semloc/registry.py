"""A name → class registry that finds its plug-ins itself, so a new extractor, matcher, segmenter
or dataset reader is one file.

    @EXTRACTORS.register("sift")
    class SIFT(Extractor): ...

    EXTRACTORS.get("sift")      # -> SIFT
    EXTRACTORS.names()          # -> ["aliked", "disk", ...]

Registration happens when the defining module is imported. A registry knows the package its
plug-ins live in (``package=``) and discovers them: ``get(name)`` first imports the module named
like the plug-in (``semloc.features.sift`` for ``sift``: only what is needed, e.g. no torch for
SIFT), then, if that does not define it, every module of the package, then the modules that
installed distributions declare under the entry-point group ``semloc.<kind>s`` (third-party
plug-ins). No list of plug-ins is kept by hand. A module outside these places (a test file, a
user's script) registers by being imported.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import logging
import pkgutil
from collections.abc import Callable
from typing import Any, Generic, TypeVar

from semloc.errors import SemlocError

T = TypeVar("T")

logger = logging.getLogger(__name__)


class RegistryError(SemlocError, KeyError):
    def __str__(self) -> str:  # KeyError quotes its message; show it plainly
        return str(self.args[0]) if self.args else ""


class Registry(Generic[T]):
    def __init__(
        self,
        kind: str,
        package: str | None = None,
        entry_points: str | None = None,
        skip: tuple[str, ...] = (),
    ):
        self.kind = kind
        self.package = package
        self.entry_points = entry_points
        #: modules of ``package`` that never define plug-ins (interfaces, drivers): not imported by the scan
        self._skip = set(skip)
        self._items: dict[str, T] = {}
        self._meta: dict[str, dict[str, Any]] = {}
        self._loaded = False

    def _module_names(self) -> list[str]:
        if self.package is None:
            return []
        pkg = importlib.import_module(self.package)
        return [
            f"{self.package}.{info.name}"
            for info in pkgutil.iter_modules(getattr(pkg, "__path__", []))
            if not info.name.startswith("_") and info.name not in self._skip
        ]

    def _load(self) -> None:
        if self._loaded:
            return
        self._loaded = True
        for mod in self._module_names():
            importlib.import_module(mod)
        if self.entry_points:
            for ep in importlib.metadata.entry_points(group=self.entry_points):
                try:
                    ep.load()
                except Exception as err:  # a broken third-party plug-in must not hide the others
                    logger.warning("%s plug-in %s could not be loaded: %s", self.kind, ep.name, err)

    def register(self, name: str, **meta: Any) -> Callable[[T], T]:
        """Decorator registering ``obj`` under ``name``; ``meta`` is kept for :meth:`meta`."""

        def deco(obj: T) -> T:
            if name in self._items and self._items[name] is not obj:
                raise RegistryError(f"{self.kind} '{name}' is registered twice")
            self._items[name] = obj
            self._meta[name] = dict(meta)
            return obj

        return deco

    def _try_module(self, name: str) -> None:
        if self.package is None:
            return
        module = f"{self.package}.{name.replace('-', '_')}"
        if module.rsplit(".", 1)[1] in self._skip:
            return
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as err:
            if err.name != module:  # the module exists but needs something missing: say so
                raise

    def get(self, name: str) -> T:
        if name not in self._items:
            self._try_module(name)
        if name not in self._items:
            self._load()
        if name not in self._items:
            raise RegistryError(f"unknown {self.kind} '{name}'; available: {', '.join(sorted(self._items))}")
        return self._items[name]

    def meta(self, name: str) -> dict[str, Any]:
        self.get(name)
        return dict(self._meta.get(name, {}))

    def known(self, name: str) -> bool:
        """Whether ``name`` is registered or can be found by the registry. A built-in plug-in's module
        (or an entry point of that name) is found without importing it, so checking a config loads no
        model code (no torch); any other name falls back to importing every plug-in."""
        if name in self._items:
            return True
        if self.package is not None:
            module = f"{self.package}.{name.replace('-', '_')}"
            if module.rsplit(".", 1)[1] not in self._skip and importlib.util.find_spec(module) is not None:
                return True
        if self.entry_points and any(
            ep.name == name for ep in importlib.metadata.entry_points(group=self.entry_points)
        ):
            return True
        return name in self

    def names(self) -> list[str]:
        self._load()
        return sorted(self._items)

    def __contains__(self, name: str) -> bool:
        try:
            self.get(name)
        except RegistryError:
            return False
        return True
