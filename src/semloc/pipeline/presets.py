"""Packaged pipeline presets (``src/semloc/presets/*.yaml``): ``default``, ``aachen``,
``aachen-superpoint``, ``4seasons``, ``synth-tiny``, ``synth-small``."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from semloc.config import ConfigError, deep_merge, from_dict, load_config, read_yaml
from semloc.pipeline.config import PipelineConfig


def _preset_dir() -> Path:
    return Path(str(resources.files("semloc") / "presets"))


def preset_names() -> list[str]:
    return sorted(p.stem for p in _preset_dir().glob("*.yaml"))


def preset_path(name: str) -> Path:
    path = _preset_dir() / f"{name}.yaml"
    if not path.exists():
        raise ConfigError(f"unknown pipeline preset {name!r}; available: {', '.join(preset_names())}")
    return path


def preset_dict(name: str) -> dict:
    return read_yaml(preset_path(name))


def resolve_config_source(source: str | Path | None) -> dict:
    """A ``--config`` value as a dict: a YAML file, or the name of a packaged preset."""
    if source is None:
        return {}
    path = Path(source)
    if path.exists():
        return read_yaml(path)
    if path.suffix in (".yaml", ".yml") or "/" in str(source):
        raise ConfigError(f"config file not found: {source}")
    return preset_dict(str(source))


def pipeline_preset(name: str = "default", overrides: dict | None = None) -> PipelineConfig:
    """The :class:`PipelineConfig` of a preset, optionally with a nested dict of overrides."""
    return from_dict(PipelineConfig, deep_merge(preset_dict(name), overrides or {}))


def build_pipeline_config(source: str | Path | None, overrides: list[str], base: str = "default") -> PipelineConfig:
    """The preset ``base`` ← ``source`` (YAML file or preset name) ← ``--set`` overrides."""
    data = deep_merge(preset_dict(base), resolve_config_source(source))
    return load_config(PipelineConfig, data, overrides)
