"""Typed configuration: dataclasses loadable from YAML with dotted ``--set`` overrides.

Every stage of semloc takes a dataclass config. This module turns nested dicts (from YAML files or
``key=value`` strings) into those dataclasses, checking every key and coercing every value to the
annotated type, so a typo such as ``--set features.max_keypoint=10`` fails loudly with the full key.

    conf = load_config(PipelineConfig, "exp.yaml", ["features.max_keypoints=2048"])
    to_dict(conf)        # plain nested dict, YAML-safe
    config_hash(conf)    # stable content hash (used as a cache key)
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import types
import typing
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar, Union, cast, get_args, get_origin, get_type_hints

import yaml

from semloc.errors import SemlocError

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

T = TypeVar("T")


class ConfigError(SemlocError, ValueError):
    """A configuration key or value is invalid; the message names the offending key."""


class FieldValueError(ConfigError):
    """A field of a config dataclass holds a meaningless value. Raised by ``__post_init__`` checks
    (see :func:`check_number`) with the field's own name; :func:`from_dict` prefixes the dotted path
    of the section, so the message names the full key (``localization.ransac_max_error: ...``)."""

    def __init__(self, key: str, message: str):
        self.key = key
        self.message = message
        super().__init__(f"{key}: {message}")


def check_number(
    value: float,
    key: str,
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    exclusive_minimum: bool = False,
    exclusive_maximum: bool = False,
    allowed: tuple[float, ...] = (),
) -> None:
    """Raise :class:`FieldValueError` unless ``value`` is finite and within the bounds (or one of
    ``allowed``, e.g. ``-1`` meaning "all"). For ``__post_init__`` checks of config dataclasses."""
    if value in allowed:
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise FieldValueError(key, f"expected a number, got {value!r}")
    if not math.isfinite(value):
        raise FieldValueError(key, f"must be a finite number, got {value!r}")
    special = f" (or {', '.join(repr(a) for a in allowed)})" if allowed else ""
    if minimum is not None and (value < minimum or (exclusive_minimum and value == minimum)):
        raise FieldValueError(key, f"must be {'>' if exclusive_minimum else '>='} {minimum}{special}, got {value!r}")
    if maximum is not None and (value > maximum or (exclusive_maximum and value == maximum)):
        raise FieldValueError(key, f"must be {'<' if exclusive_maximum else '<='} {maximum}{special}, got {value!r}")


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _coerce_union(value: Any, tp: Any, key: str) -> Any:
    args = get_args(tp)
    if value is None and type(None) in args:
        return None
    errors = []
    for arg in args:
        if arg is type(None):
            continue
        try:
            return _coerce(value, arg, key)
        except ConfigError as err:  # try the next member of the union
            errors.append(str(err))
    raise ConfigError(f"{key}: value {value!r} matches none of {tp}: {'; '.join(errors)}")


def _coerce_sequence(value: Any, tp: Any, key: str) -> Any:
    origin = get_origin(tp)
    if isinstance(value, str) and value.strip() == "":
        value = []
    if not isinstance(value, (list, tuple)):
        value = [value]
    args = get_args(tp)
    if origin is tuple and args and args[-1] is not Ellipsis:
        if len(args) != len(value):
            raise ConfigError(f"{key}: expected {len(args)} values, got {value!r}")
        return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    inner = args[0] if args else Any
    items = [_coerce(v, inner, f"{key}[{i}]") for i, v in enumerate(value)]
    return tuple(items) if origin is tuple else items


def _coerce_mapping(value: Any, tp: Any, key: str) -> Any:
    if not isinstance(value, dict):
        raise ConfigError(f"{key}: expected a mapping, got {value!r}")
    kt, vt = (get_args(tp) + (Any, Any))[:2]
    return {_coerce(k, kt, key): _coerce(v, vt, f"{key}.{k}") for k, v in value.items()}


def _coerce_bool(value: Any, key: str) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.lower() in ("true", "yes", "on", "1"):
        return True
    if isinstance(value, str) and value.lower() in ("false", "no", "off", "0"):
        return False
    if isinstance(value, int) and value in (0, 1):
        return bool(value)
    raise ConfigError(f"{key}: expected a boolean, got {value!r}")


def _coerce_int(value: Any, key: str) -> int:
    if isinstance(value, bool):
        raise ConfigError(f"{key}: expected an integer, got {value!r}")
    if isinstance(value, int):
        return value
    if isinstance(value, float) and value.is_integer():
        return int(value)
    if isinstance(value, str):
        try:
            return int(value)
        except ValueError:
            pass
    raise ConfigError(f"{key}: expected an integer, got {value!r}")


def _coerce_float(value: Any, key: str) -> float:
    if isinstance(value, bool):
        raise ConfigError(f"{key}: expected a number, got {value!r}")
    number: float | None = None
    if isinstance(value, (int, float)):
        number = float(value)
    elif isinstance(value, str):
        try:
            number = float(value)
        except ValueError:
            pass
    if number is None:
        raise ConfigError(f"{key}: expected a number, got {value!r}")
    if not math.isfinite(number):  # no config number means anything as nan or inf
        raise ConfigError(f"{key}: expected a finite number, got {value!r}")
    return number


def _coerce_str(value: Any, key: str) -> str:
    if isinstance(value, (str, int, float)) and not isinstance(value, bool):
        return str(value)
    raise ConfigError(f"{key}: expected a string, got {value!r}")


def _coerce_path(value: Any, key: str) -> Path:
    if isinstance(value, (str, Path)):
        return Path(value)
    raise ConfigError(f"{key}: expected a path, got {value!r}")


#: the coercion of each plain annotated type
_SCALARS: dict[Any, Any] = {
    bool: _coerce_bool,
    int: _coerce_int,
    float: _coerce_float,
    str: _coerce_str,
    Path: _coerce_path,
}


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Coerce ``value`` to the annotated type ``tp``; ``key`` names the field in errors."""
    if tp is Any:
        return value
    origin = get_origin(tp)
    if origin in (Union, types.UnionType):
        return _coerce_union(value, tp, key)
    if origin is typing.Literal:
        if value not in get_args(tp):
            raise ConfigError(f"{key}: {value!r} is not one of {list(get_args(tp))}")
        return value
    if _is_dataclass_type(tp):
        if isinstance(tp, type) and isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping for {tp.__name__}, got {value!r}")
        return from_dict(tp, value, prefix=key + ".")
    if origin in (list, tuple):
        return _coerce_sequence(value, tp, key)
    if origin is dict:
        return _coerce_mapping(value, tp, key)
    if tp in _SCALARS:
        return _SCALARS[tp](value, key)
    return value


#: named presets per config class: ``{"preset": NAME, ...}`` in a dict for that class expands to
#: the preset's values, the other keys of the dict overriding them (one preset system for the
#: CLI's ``--preset`` and the pipeline YAMLs)
PRESET_TABLES: dict[type, dict[str, dict[str, Any]]] = {}


def register_presets(cls: type, table: dict[str, dict[str, Any]]) -> None:
    """Make ``table`` the named presets of config class ``cls`` (see :data:`PRESET_TABLES`)."""
    PRESET_TABLES[cls] = table


def from_dict(cls: type[T], data: dict | None, prefix: str = "") -> T:
    """Build dataclass ``cls`` from a (possibly partial) nested dict; unknown keys are errors.

    A ``preset`` key names one of the class's registered presets (:func:`register_presets`)."""
    data = dict(data or {})
    if "preset" in data and cls in PRESET_TABLES:
        name, table = data.pop("preset"), PRESET_TABLES[cls]
        if name not in table:
            raise ConfigError(f"{prefix}preset: unknown preset {name!r}; available: {', '.join(sorted(table))}")
        data = deep_merge(table[name], data)
    hints = get_type_hints(cls)
    # ``cls`` is a dataclass by contract; ``dataclasses.fields`` rejects anything else at run time
    fields = {f.name: f for f in dataclasses.fields(cast("type[DataclassInstance]", cls)) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"unknown config key(s) {', '.join(prefix + k for k in unknown)}; "
            f"valid keys under '{prefix.rstrip('.') or cls.__name__}': {', '.join(sorted(fields))}"
        )
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _coerce(value, hints[name], prefix + name)
    try:
        return cls(**kwargs)
    except FieldValueError as err:  # a __post_init__ check: name the full dotted key
        raise ConfigError(f"{prefix}{err.key}: {err.message}") from err
    except ConfigError:
        raise
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{prefix.rstrip('.') or cls.__name__}: {err}") from err


def to_dict(conf: Any) -> Any:
    """Nested plain-python (YAML/JSON-safe) representation of a config."""
    if dataclasses.is_dataclass(conf) and not isinstance(conf, type):
        return {f.name: to_dict(getattr(conf, f.name)) for f in dataclasses.fields(conf)}
    if isinstance(conf, (list, tuple)):
        return [to_dict(v) for v in conf]
    if isinstance(conf, dict):
        return {str(k): to_dict(v) for k, v in conf.items()}
    if isinstance(conf, Path):
        return str(conf)
    return conf


def config_hash(conf: Any, length: int = 12) -> str:
    """Stable hash of a config's content (key order independent)."""
    blob = json.dumps(to_dict(conf), sort_keys=True, default=str)
    return hashlib.sha1(blob.encode()).hexdigest()[:length]


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parse ``a.b.c=value``; the value is read as YAML (``5``, ``true``, ``[h, v]``, ``null``)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like key.sub=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"override {text!r} has an empty key")
    try:
        value = yaml.safe_load(raw) if raw.strip() != "" else ""
    except yaml.YAMLError as err:
        raise ConfigError(f"override {text!r}: cannot parse value: {err}") from err
    return key.split("."), value


def apply_overrides(data: dict, overrides: list[str] | None) -> dict:
    """Return a deep copy of ``data`` with dotted overrides merged in (deep, not shallow)."""
    data = json.loads(json.dumps(data, default=str)) if data else {}
    for text in overrides or []:
        parts, value = parse_override(text)
        node = data
        for part in parts[:-1]:
            child = node.get(part)
            if not isinstance(child, dict):
                child = {}
                node[part] = child
            node = child
        node[parts[-1]] = value
    return data


def deep_merge(base: dict, update: dict) -> dict:
    """Recursively merge ``update`` into a copy of ``base``."""
    out = dict(base)
    for key, value in (update or {}).items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def read_yaml(path: str | Path) -> dict:
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: invalid YAML: {err}") from err
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping, got {type(data).__name__}")
    return data


def load_config(
    cls: type[T],
    source: str | Path | dict | T | None = None,
    overrides: list[str] | None = None,
) -> T:
    """Load ``cls`` from a YAML path, a dict or an instance, then apply ``key=value`` overrides."""
    if source is None:
        data: dict = {}
    elif isinstance(source, (str, Path)):
        data = read_yaml(source)
    elif isinstance(source, dict):
        data = source
    elif isinstance(source, cls):
        data = to_dict(source)
    else:
        raise ConfigError(f"cannot load {cls.__name__} from {type(source).__name__}")
    data = apply_overrides(data, overrides)
    return from_dict(cls, data)


def replace(conf: T, overrides: list[str] | dict) -> T:
    """Copy of ``conf`` with overrides (``["a.b=1"]`` or a nested dict) applied."""
    data = to_dict(conf)
    if isinstance(overrides, dict):
        data = deep_merge(data, overrides)
        return from_dict(type(conf), data)
    return load_config(type(conf), data, list(overrides))


def save_yaml(conf: Any, path: str | Path) -> Path:
    from semloc.io.atomic import atomic_write_text

    return atomic_write_text(path, yaml.safe_dump(to_dict(conf), sort_keys=False))


def describe(cls: type, prefix: str = "") -> list[tuple[str, str, str, str]]:
    """(key, type, default, help) for every leaf field of a config class, for ``--help`` output.

    A field's help text is its ``metadata["help"]`` (use :func:`field`).
    """
    rows = []
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        key = prefix + f.name
        if _is_dataclass_type(tp):
            rows.extend(describe(tp, key + "."))
            continue
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = "(required)"
        tname = getattr(tp, "__name__", None) or str(tp).replace("typing.", "")
        rows.append((key, tname, repr(to_dict(default)), f.metadata.get("help", "")))
    return rows


def field(default: Any = dataclasses.MISSING, *, help: str = "", **kwargs: Any) -> Any:
    """``dataclasses.field`` with a help string shown by ``semloc ... --help-config``."""
    if isinstance(default, (list, dict, set)) or dataclasses.is_dataclass(default):
        value = default
        return dataclasses.field(
            default_factory=lambda: (
                json.loads(json.dumps(to_dict(value)))
                if not dataclasses.is_dataclass(value)
                else dataclasses.replace(cast("DataclassInstance", value))
            ),
            metadata={"help": help},
            **kwargs,
        )
    return dataclasses.field(default=default, metadata={"help": help}, **kwargs)


def config_help(cls: type, title: str = "config keys") -> str:
    rows = describe(cls)
    width = max((len(r[0]) for r in rows), default=10)
    lines = [f"{title} (--set KEY=VALUE):"]
    for key, tname, default, help_ in rows:
        lines.append(f"  {key:<{width}}  {tname:<10} default {default:<14} {help_}")
    return "\n".join(lines)


def plugin_options(options_cls: type[T], data: dict | None, prefix: str) -> T:
    """A plug-in's own options (its ``Options`` dataclass) from the ``options`` dict of its config:
    unknown keys and bad values are one-line :class:`ConfigError` s naming ``prefix + key``
    (e.g. ``matching.options.min_similarity``); missing keys take the plug-in's defaults."""
    return from_dict(options_cls, dict(data or {}), prefix)


def plugin_options_help(name: str, options_cls: type, prefix: str) -> str:
    """The ``--help`` lines of one plug-in's options."""
    rows = describe(options_cls, prefix)
    width = max((len(r[0]) for r in rows), default=10)
    lines = [f"  {name}:"]
    for key, tname, default, help_ in rows:
        lines.append(f"    {key:<{width}}  {tname:<8} default {default:<10} {help_}")
    return "\n".join(lines)


class ConfigView:
    """Read-only view of a config dataclass that allows only the named fields.

    A plug-in gets its config through one, so a field it reads but did not declare (and that would
    then be missing from its cache key) fails at once instead of silently serving stale results.
    """

    __slots__ = ("_conf", "_allowed")

    def __init__(self, conf: Any, allowed: tuple[str, ...] | set[str]):
        if isinstance(conf, ConfigView):
            conf = conf.unwrap()
        object.__setattr__(self, "_conf", conf)
        object.__setattr__(self, "_allowed", frozenset(allowed))

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__"):
            raise AttributeError(name)
        if name not in self._allowed and any(f.name == name for f in dataclasses.fields(self._conf)):
            raise AttributeError(
                f"config field {name!r} is read but not declared by this plug-in (add it to its `uses`)"
            )
        return getattr(self._conf, name)

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError("a plug-in's config is read-only")

    def unwrap(self) -> Any:
        return self._conf

    def __repr__(self) -> str:
        return f"ConfigView({self._conf!r})"
