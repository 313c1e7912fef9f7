"""Module layout of the skills package: imports at module level only, a semantics-free solver."""

import ast
from pathlib import Path

import pytest

import asap_jax.skills

SKILLS_DIR = Path(asap_jax.skills.__file__).parent
MODULES = sorted(SKILLS_DIR.glob("*.py"))


def _imported_modules(tree: ast.AST) -> set[str]:
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
        elif isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
    return names


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.name)
def test_no_module_imports_inside_a_function(path):
    tree = ast.parse(path.read_text())
    for func in ast.walk(tree):
        if isinstance(func, ast.FunctionDef | ast.AsyncFunctionDef):
            inner = [n for n in ast.walk(func) if isinstance(n, ast.Import | ast.ImportFrom)]
            assert not inner, f"{path.name}:{inner[0].lineno} imports inside {func.name}()"


@pytest.mark.parametrize("name", ["solver.py", "numerics.py"])
def test_shared_modules_know_nothing_of_either_semantics(name):
    imported = _imported_modules(ast.parse((SKILLS_DIR / name).read_text()))
    for semantics in ("paper", "reference", "recovery"):
        assert not any(m.endswith(semantics) for m in imported), (name, imported)
