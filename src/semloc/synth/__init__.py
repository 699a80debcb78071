"""The built-in rendered benchmark: a procedural city across seasons, day and night, with dynamic
objects, exact poses, depth and Cityscapes labels (``semloc synth``; layout in docs/benchmark.md).

    from semloc.synth import generate_benchmark
    generate_benchmark("tiny", "data/synth-tiny")          # resumable; same config + seed → same bytes
    from semloc.datasets.synth import load_synth_dataset
    ds = load_synth_dataset("data/synth-tiny")
"""

from __future__ import annotations

from pathlib import Path

from semloc.datasets.base import LocalizationDataset
from semloc.datasets.synth import load_synth_dataset


def generate_benchmark(
    preset: str, root: str | Path, seed: int = 0, overrides: list[str] | None = None, overwrite: bool = False
):
    """Generate preset ``tiny`` / ``small`` / ``full`` into ``root`` (skips frames already rendered).

    Returns the :class:`semloc.synth.generate.GenerationReport` (frames rendered, seconds per frame).
    """
    from semloc.config import load_config
    from semloc.synth.config import SynthConfig, preset_dict
    from semloc.synth.generate import generate

    conf = load_config(SynthConfig, preset_dict(preset), [f"seed={seed}"] + list(overrides or []))
    return generate(conf, root, overwrite=overwrite)


def demo_dataset(preset: str, root: str | Path) -> LocalizationDataset:
    """The benchmark ``preset`` in ``root``: generated unless a complete one is there, then read."""
    import torchvision  # noqa: F401  -- first imported after an EGL context exists, it segfaults

    generate_benchmark(preset, root)  # resumable: skips what is already rendered
    return load_synth_dataset(root)


__all__ = ["demo_dataset", "generate_benchmark"]
