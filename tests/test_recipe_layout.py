"""The recipes are entry points: none imports another recipe module (only ``utils``, the
config glue); what two recipes share lives in the package."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
#: the one recipe-directory module a recipe may import
SHARED = {"utils"}


def _imported_modules(tree: ast.AST) -> list[tuple[int, str]]:
    """(line, top-level module name) of every import statement, also inside functions."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name.split(".")[0]) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module.split(".")[0]))
        elif isinstance(node, ast.ImportFrom):  # a relative import: the recipes are no package
            found.append((node.lineno, "." * node.level + (node.module or "")))
    return found


def _recipe_modules() -> set[str]:
    return {p.stem for p in RECIPES.glob("*.py")}


def test_the_recipes_directory_is_found():
    # guards the test below against passing on an empty glob
    assert {"train", "eval", "utils"} <= _recipe_modules()


@pytest.mark.parametrize("path", sorted(RECIPES.glob("*.py")), ids=lambda p: p.name)
def test_a_recipe_imports_no_other_recipe(path):
    modules = _recipe_modules()
    tree = ast.parse(path.read_text(), filename=str(path))
    bad = [(line, name) for line, name in _imported_modules(tree)
           if name.startswith(".") or (name in modules and name not in SHARED)]
    assert not bad, (f"{path.name} imports recipe modules {bad} (line, module): move what "
                     "recipes share into the package (or recipes/utils.py)")


def test_the_layout_check_sees_imports_inside_functions():
    tree = ast.parse("def f():\n    import train as t\n    from run_records import x\n")
    assert [name for _, name in _imported_modules(tree)] == ["train", "run_records"]


def test_the_recipes_config_error_is_the_packages(monkeypatch):
    monkeypatch.syspath_prepend(str(RECIPES))
    import utils

    from sureflow_rl.training import ConfigError

    assert utils.ConfigError is ConfigError
