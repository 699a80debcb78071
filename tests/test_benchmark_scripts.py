"""The benchmark scripts are not run by the suite (they take minutes to hours), so their imports
of semloc are checked here: every ``from semloc... import name`` in ``benchmarks/`` must resolve
against today's package, and every script must parse and build its ``--help``."""

from __future__ import annotations

import ast
import importlib
import importlib.util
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


def _load_script(name: str):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCHMARKS / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow  # the tiny pipeline run
def test_bf16_finds_a_runs_stage_outputs(tiny_pipeline_run, tmp_path) -> None:
    """``bf16.py --run`` reads features, model and query pairs from a finished run: the retrieval
    stage writes ``pairs-query-<method><n>.txt``, not ``pairs-query.txt`` (the lookup used to fail)."""
    from semloc.errors import SemlocError

    bf16 = _load_script("bf16")
    run = tiny_pipeline_run["result"].output_dir
    pairs = bf16.stage_output(run, "query_pairs", "pairs")
    assert pairs.is_file() and pairs.name.startswith("pairs-query-") and pairs.name != "pairs-query.txt"
    queries = {line.split()[0] for line in pairs.read_text().splitlines()}
    assert queries == {q.name for q in tiny_pipeline_run["dataset"].queries}
    assert bf16.stage_output(run, "features", "features").suffix == ".h5"
    assert any(bf16.stage_output(run, "mapping", "model").iterdir())
    with pytest.raises(SemlocError, match="no output 'nope'"):
        bf16.stage_output(run, "features", "nope")
    with pytest.raises(SemlocError, match="no finished features stage"):
        bf16.stage_output(tmp_path, "features", "features")
