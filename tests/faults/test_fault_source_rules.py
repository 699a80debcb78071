"""No code from files: no unsafe ``torch.load``, ``pickle``, ``eval(``, ``exec(`` or ``shell=True`` in src/."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

pytestmark = pytest.mark.faults

SRC = Path(__file__).resolve().parents[2] / "src"

RULES = {
    "pickle": re.compile(r"\bpickle\b|\bcPickle\b|\bdill\b|\bcloudpickle\b"),
    "eval(": re.compile(r"(?<![\w.])eval\("),
    "exec(": re.compile(r"(?<![\w.])exec\("),
    "shell=True": re.compile(r"shell\s*=\s*True"),
    "allow_pickle=True": re.compile(r"allow_pickle\s*=\s*True"),
}


def _calls(text: str, name: str) -> list[str]:
    """Full text of every ``name(...)`` call (balanced parentheses, across lines)."""
    out = []
    for m in re.finditer(re.escape(name) + r"\(", text):
        depth, i = 1, m.end()
        while depth and i < len(text):
            depth += {"(": 1, ")": -1}.get(text[i], 0)
            i += 1
        out.append(text[m.start() : i])
    return out


def _code(path: Path) -> str:
    """The file with comments and docstrings blanked out (a rule's word in prose is fine)."""
    import ast
    import io
    import tokenize

    text = path.read_text(encoding="utf-8")
    docstrings = set()
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and ast.get_docstring(
            node
        ):
            docstrings.add(node.body[0].lineno)
    lines = text.splitlines(keepends=True)
    offsets = [0]
    for line in lines:
        offsets.append(offsets[-1] + len(line))
    chars = list(text)
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        if tok.type == tokenize.COMMENT or (tok.type == tokenize.STRING and tok.start[0] in docstrings):
            a = offsets[tok.start[0] - 1] + tok.start[1]
            b = offsets[tok.end[0] - 1] + tok.end[1]
            for i in range(a, b):
                if chars[i] != "\n":
                    chars[i] = " "
    return "".join(chars)


def test_no_unsafe_loading_or_code_execution_in_src():
    files = sorted(SRC.rglob("*.py"))
    assert len(files) > 50
    found = []
    for path in files:
        code = _code(path)
        for rule, pattern in RULES.items():
            if pattern.search(code):
                found.append(f"{path.relative_to(SRC)}: {rule}")
        for call in _calls(code, "torch.load"):
            if not re.search(r"weights_only\s*=\s*True", call):
                found.append(f"{path.relative_to(SRC)}: torch.load without weights_only=True: {call[:80]}")
    assert not found, "\n".join(found)


def test_the_grep_finds_what_it_looks_for(tmp_path):
    """The rules would catch each pattern (so the test above cannot pass by looking at nothing)."""
    bad = tmp_path / "bad.py"
    bad.write_text(
        "import pickle\nimport torch\nx = torch.load(p,\n    map_location='cpu')\ny = eval('1')\n"
        "subprocess.run('ls', shell=True)\nexec(code)\n"
    )
    code = _code(bad)
    hits = [rule for rule, pattern in RULES.items() if pattern.search(code)]
    assert hits == ["pickle", "eval(", "exec(", "shell=True"]
    assert [c for c in _calls(code, "torch.load") if "weights_only=True" not in c]
    assert not RULES["eval("].search(_code(_write(tmp_path / "ok.py", "net.eval()\n# eval( in a comment\n")))


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path
