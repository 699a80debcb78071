"""The benchmark scripts are not run by the suite (they take minutes to hours), so their imports
of semloc are checked here: every ``from semloc... import name`` in ``benchmarks/`` must resolve
against today's package, and every script must parse and build its ``--help``."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
SCRIPTS = sorted(BENCHMARKS.glob("*.py"))


def _semloc_imports(path: Path) -> list[tuple[int, str, str | None]]:
    """(line, module, name) of every semloc import in a script (name None for ``import semloc.x``)."""
    found: list[tuple[int, str, str | None]] = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "semloc":
            found.extend((node.lineno, node.module, alias.name) for alias in node.names)
        elif isinstance(node, ast.Import):
            found.extend((node.lineno, a.name, None) for a in node.names if a.name.split(".")[0] == "semloc")
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "import_module":
            arg = node.args[0] if node.args else None
            if isinstance(arg, ast.Constant) and str(arg.value).startswith("semloc"):
                found.append((node.lineno, str(arg.value), None))
    return found


@pytest.mark.parametrize("script", SCRIPTS, ids=[p.name for p in SCRIPTS])
def test_benchmark_imports_resolve(script: Path) -> None:
    imports = _semloc_imports(script)
    missing = []
    for line, module, name in imports:
        try:
            mod = importlib.import_module(module)
        except ImportError as err:
            missing.append(f"{script.name}:{line}: {module}: {err}")
            continue
        if name is not None and not hasattr(mod, name):
            try:
                importlib.import_module(f"{module}.{name}")
            except ImportError:
                missing.append(f"{script.name}:{line}: {module} has no {name}")
    assert not missing, "\n".join(missing)


@pytest.mark.slow  # every script starts an interpreter and imports semloc (~8 s)
def test_benchmark_scripts_build_their_help() -> None:
    failed = []
    for script in SCRIPTS:
        proc = subprocess.run([sys.executable, str(script), "--help"], capture_output=True, text=True, timeout=120)
        if proc.returncode != 0:
            failed.append(f"{script.name}: exit {proc.returncode}: {proc.stderr.strip().splitlines()[-1:]}")
    assert not failed, "\n".join(failed)
