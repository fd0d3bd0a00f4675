"""The floor plan (docs/DESIGN.md): imports run downward, no circles, small modules, no hidden imports.

These read the source only (no package is imported), so they run in about a second.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import grimp
import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("pipeline", "store", "models", "flows")
#: The most lines a module may have (issue 19: "no module over ~500 lines"); exceptions name why.
MAX_LINES = 520
OVERSIZED: dict[str, str] = {}


def modules() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py"))


def test_the_layer_contract_holds():
    """`lint-imports` with the contract in pyproject.toml (the layers of docs/DESIGN.md)."""
    out = subprocess.run([sys.executable, "-c", "import sys; from importlinter.cli import lint_imports; "
                          "sys.exit(lint_imports(no_cache=True))"],
                         cwd=REPO, capture_output=True, text=True, env={"PYTHONPATH": str(REPO), "PATH": ""})
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]


def test_no_module_imports_form_a_circle():
    graph = grimp.build_graph(*PACKAGES, include_external_packages=False)
    circles = []
    for module in sorted(graph.modules):
        for other in graph.find_modules_directly_imported_by(module):
            if graph.chain_exists(importer=other, imported=module):
                circles.append(" -> ".join(graph.find_shortest_chain(importer=other, imported=module) or ()) + f" -> {other}")
    # A package's __init__ that imports its own submodules is not a circle of behaviour, but a
    # submodule importing its package's __init__ back would be one: both show up here.
    assert not circles, "import circles:\n" + "\n".join(sorted(set(circles))[:20])


@pytest.mark.parametrize("path", modules(), ids=lambda p: p.relative_to(REPO).as_posix())
def test_a_module_stays_small(path):
    rel = path.relative_to(REPO).as_posix()
    lines = len(path.read_text().splitlines())
    assert lines <= MAX_LINES or rel in OVERSIZED, f"{rel} has {lines} lines (> {MAX_LINES}); split it"


def function_local_imports(path: Path) -> list[tuple[int, str]]:
    """(line, statement) of every import inside a function or method without a reason comment.

    The reason is a comment on the import line or the line above (e.g. ``# heavy: 2 s import, only
    for the optional LM paraphraser``).
    """
    source = path.read_text()
    lines = source.splitlines()
    tree = ast.parse(source)
    found = []
    for func in ast.walk(tree):
        if not isinstance(func, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        for node in ast.walk(func):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                here, above = lines[node.lineno - 1], lines[node.lineno - 2] if node.lineno > 1 else ""
                if "#" not in here and not above.strip().startswith("#"):
                    found.append((node.lineno, here.strip()))
    return found


@pytest.mark.parametrize("path", modules(), ids=lambda p: p.relative_to(REPO).as_posix())
def test_function_local_imports_say_why(path):
    """Function-local imports hide ties between modules; only heavy optional dependencies may be
    imported late, each with a one-line reason."""
    bare = function_local_imports(path)
    assert not bare, f"{path.relative_to(REPO)}: function-local imports without a reason: {bare}"


def test_function_local_imports_are_never_of_this_project():
    """A late import of our own modules is how circles hide: none may remain."""
    own = []
    for path in modules():
        tree = ast.parse(path.read_text())
        for func in ast.walk(tree):
            if isinstance(func, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for node in ast.walk(func):
                    names = ([node.module or ""] if isinstance(node, ast.ImportFrom)
                             else [a.name for a in node.names] if isinstance(node, ast.Import) else [])
                    if any(n.split(".")[0] in PACKAGES for n in names):
                        own.append(f"{path.relative_to(REPO)}:{node.lineno}")
    assert not own, "function-local imports of project modules: " + ", ".join(own)


def test_the_checker_sees_a_bare_local_import(tmp_path):
    sample = tmp_path / "m.py"
    sample.write_text("def f():\n    import json\n    return json\n\ndef g():\n    # heavy: optional\n    import lancedb\n")
    assert function_local_imports(sample) == [(2, "import json")]
